"""Demonstrations as a LeRobotDataset v3 folder: export, import, and the mapping of features to a task's observation.

A LeRobotDataset v3 (LeRobot >= 0.4, ``codebase_version`` ``"v3.0"``) is a folder::

    meta/info.json                          fps, features (dtype, shape, names), totals, path templates
    meta/stats.json                         per feature: min, max, mean, std, count, q01 ... q99
    meta/tasks.parquet                      the task strings (index) and their task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, its frame range, its data file
    data/chunk-000/file-000.parquet         one row per frame: the features, timestamp, frame/episode/task index
    meta/radp.json                          (ours) the zarr dataset's attributes, so an export round-trips

The features written for a task with observation parts ``obs_parts`` (:class:`radp_bench.task.Task`):

- ``observation.state`` (float32): the robot's own parts (``q``, ``command``, ``ee``), what LeRobot's policies
  call proprioception;
- ``observation.environment_state`` (float32): every other value of the observation (the goal, MetaWorld's
  object poses, ...);
- ``action`` (float32): the expert's actions, environment units (reach: the absolute tcp target, metres).

Each element is named (``ee.x``, ``goal.z``, ``q.3``, ``obs.17`` for a value of no named part), and the import
rebuilds the observation vector by those names, so a dataset whose features do not fit the task fails with the
names that are missing. Parquet is written and read by pyarrow (pandas for the tasks table, as LeRobot does).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["is_lerobot_dataset", "write_lerobot", "read_lerobot", "feature_names", "lerobot_policy", "CODEBASE_VERSION"]

CODEBASE_VERSION = "v3.0"
STATE, ENV_STATE, ACTION = "observation.state", "observation.environment_state", "action"
_ROBOT_PARTS = ("q", "command", "ee")  # parts that are the robot's own state; the rest is environment state
_AXES = "xyz"
_DATA = "data/chunk-000/file-000.parquet"
_EPISODES = "meta/episodes/chunk-000/file-000.parquet"
_DEFAULT = {"timestamp": ("float32", (1,)), "frame_index": ("int64", (1,)), "episode_index": ("int64", (1,)),
            "index": ("int64", (1,)), "task_index": ("int64", (1,))}
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def is_lerobot_dataset(path: str | Path) -> bool:
    """True when ``path`` is a LeRobotDataset folder (it has ``meta/info.json``)."""
    return (Path(path) / "meta" / "info.json").is_file()


def feature_names(obs_parts: dict[str, slice], obs_dim: int) -> tuple[list[int], list[str], list[int], list[str]]:
    """How an observation of ``obs_dim`` values splits into the two LeRobot features.

    Returns (state indices, state names, environment-state indices, their names): ``ee.x`` for element 0 of a
    3-vector part ``ee``, ``q.3`` for element 3 of a longer one, ``obs.17`` for a value of no part.
    """
    names: list[str | None] = [None] * obs_dim
    robot = [False] * obs_dim
    for part, sl in obs_parts.items():
        idx = range(obs_dim)[sl]
        for j, i in enumerate(idx):
            names[i] = f"{part}.{_AXES[j]}" if len(idx) == 3 else f"{part}.{j}"
            robot[i] = part in _ROBOT_PARTS
    names = [n if n is not None else f"obs.{i}" for i, n in enumerate(names)]
    si = [i for i in range(obs_dim) if robot[i]]
    ei = [i for i in range(obs_dim) if not robot[i]]
    return si, [names[i] for i in si], ei, [names[i] for i in ei]


def _stats(x: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics of x (N, d): min, max, mean, std, count, q01 ... q99."""
    x64 = x.astype(np.float64)
    out = {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x64.mean(0).tolist(),
           "std": x64.std(0).tolist(), "count": [len(x)]}
    for q in _QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x64, q, axis=0).tolist()
    return out


def write_lerobot(path: Path, obs: np.ndarray, act: np.ndarray, ends: np.ndarray, *, obs_parts: dict[str, slice],
                  fps: int, task: str, attrs: dict, robot_type: str | None = None) -> None:
    """Write demonstrations as a LeRobotDataset v3 into the (new, empty) folder ``path``.

    Args:
        obs: (T, Do) observations, environment units; act: (T, D) actions, environment units;
        ends: (E,) exclusive end of each episode in the frames; obs_parts: the task's named observation slices;
        fps: control rate, Hz (1 / env.dt); task: the task string LeRobot stores per episode (the task name);
        attrs: the radp dataset attributes, kept in ``meta/radp.json``; robot_type: ``info.json``'s robot type.
    """
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    T, Do = obs.shape
    D = act.shape[1]
    si, sn, ei, en = feature_names(obs_parts, Do)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    lengths = (ends - starts).astype(np.int64)
    episode = np.repeat(np.arange(len(ends), dtype=np.int64), lengths)
    frame = np.arange(T, dtype=np.int64) - np.repeat(starts, lengths)
    cols = {STATE: obs[:, si].astype(np.float32), ENV_STATE: obs[:, ei].astype(np.float32),
            ACTION: act.astype(np.float32)}
    scalars = {"timestamp": (frame / fps).astype(np.float32), "frame_index": frame, "episode_index": episode,
               "index": np.arange(T, dtype=np.int64), "task_index": np.zeros(T, np.int64)}
    features = {STATE: {"dtype": "float32", "shape": [len(si)], "names": sn},
                ENV_STATE: {"dtype": "float32", "shape": [len(ei)], "names": en},
                ACTION: {"dtype": "float32", "shape": [D], "names": [f"action.{j}" for j in range(D)]},
                **{k: {"dtype": dt, "shape": list(sh), "names": None} for k, (dt, sh) in _DEFAULT.items()}}
    for k in (STATE, ENV_STATE):
        if cols[k].shape[1] == 0:  # a task whose observation is all robot state, or all environment
            del cols[k], features[k]

    def fixed(a: np.ndarray) -> pa.FixedSizeListArray:
        return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])

    arrays = {k: fixed(v) for k, v in cols.items()} | {k: pa.array(v) for k, v in scalars.items()}
    table = pa.table(arrays)
    # the schema LeRobot reads back with `datasets` (its "huggingface" metadata: List of Value, or Value)
    hf = {k: ({"feature": {"dtype": "float32", "_type": "Value"}, "length": int(v.shape[1]), "_type": "List"})
          for k, v in cols.items()} | {k: {"dtype": dt, "_type": "Value"} for k, (dt, _) in _DEFAULT.items()}
    table = table.replace_schema_metadata({"huggingface": json.dumps({"info": {"features": hf}})})
    (path / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(table, path / _DATA)

    per_frame = {**cols, **{k: v[:, None] for k, v in scalars.items()}}
    ep = {"episode_index": np.arange(len(ends), dtype=np.int64), "tasks": [[task]] * len(ends), "length": lengths,
          "data/chunk_index": np.zeros(len(ends), np.int64), "data/file_index": np.zeros(len(ends), np.int64),
          "dataset_from_index": starts, "dataset_to_index": ends.astype(np.int64),
          "meta/episodes/chunk_index": np.zeros(len(ends), np.int64),
          "meta/episodes/file_index": np.zeros(len(ends), np.int64)}
    ep_stats = [{k: _stats(v[s:e]) for k, v in per_frame.items()} for s, e in zip(starts, ends, strict=True)]
    for k in per_frame:
        for stat in ep_stats[0][k]:
            ep[f"stats/{k}/{stat}"] = [s[k][stat] for s in ep_stats]
    (path / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(ep), path / _EPISODES)
    pd.DataFrame({"task_index": [0]}, index=[task]).to_parquet(path / "meta" / "tasks.parquet")
    (path / "meta" / "stats.json").write_text(json.dumps({k: _stats(v) for k, v in per_frame.items()}, indent=2))
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(ends),
            "total_frames": int(T), "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": int(fps), "splits": {"train": f"0:{len(ends)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
            "features": features}
    (path / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (path / "meta" / "radp.json").write_text(json.dumps(attrs, indent=2, sort_keys=True))


def _column(table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if hasattr(col, "flatten") and hasattr(col.type, "list_size"):  # fixed_size_list
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
    if hasattr(col.type, "value_type"):  # variable-size list (a dataset written by another tool)
        return np.asarray(col.to_pylist(), dtype=np.float32)
    return col.to_numpy(zero_copy_only=False)


def read_lerobot(path: str | Path, obs_parts: dict[str, slice], obs_dim: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Read a LeRobotDataset v3 folder: obs (T, Do), actions (T, D), episode_ends (E,), attributes.

    The observation is rebuilt by element names (``observation.state`` and ``observation.environment_state``'s
    ``names``, see :func:`feature_names`) to the task's layout. Raises ``ValueError`` naming the feature or the
    missing names when the dataset does not fit the task, or when its files are not a LeRobotDataset v3.
    """
    import pyarrow.parquet as pq

    p = Path(path)
    try:
        info = json.loads((p / "meta" / "info.json").read_text())
        version = info["codebase_version"]
        features = info["features"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{str(p)!r}: meta/info.json is not a LeRobotDataset's ({type(e).__name__}: {e})") from None
    if version != CODEBASE_VERSION:
        raise ValueError(f"{str(p)!r} is a LeRobotDataset {version!r}; radp reads {CODEBASE_VERSION!r} (convert it "
                         "with LeRobot's lerobot.datasets.v30.convert_dataset_v21_to_v30)")
    if ACTION not in features:
        raise ValueError(f"{str(p)!r} has no 'action' feature (features: {sorted(features)})")
    files = sorted((p / "data").glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{str(p)!r} has no data/chunk-*/file-*.parquet")
    try:
        import pyarrow as pa

        table = pa.concat_tables([pq.read_table(f) for f in files])
    except Exception as e:  # noqa: BLE001 - any parquet failure is a bad dataset for the user
        raise ValueError(f"{str(p)!r}: cannot read its parquet data: {e}") from None
    available: dict[str, tuple[str, int]] = {}
    for key in (STATE, ENV_STATE):
        if key in features:
            names = features[key].get("names")
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise ValueError(f"{str(p)!r}: feature {key!r} has no element names (info.json 'names'), so it "
                                 "cannot be mapped to the task's observation parts")
            available.update({n: (key, j) for j, n in enumerate(names)})
    si, sn, ei, en = feature_names(obs_parts, obs_dim)
    want = [None] * obs_dim
    for i, n in zip(si + ei, sn + en, strict=True):
        want[i] = n
    missing = [n for n in want if n not in available]
    if missing:
        raise ValueError(f"{str(p)!r}: its features {sorted(k for k in (STATE, ENV_STATE) if k in features)} do not "
                         f"fit the task's observation ({obs_dim} values, parts {sorted(obs_parts)}): missing "
                         f"{missing[:6]}{' ...' if len(missing) > 6 else ''}; it has {sorted(available)[:6]} ...")
    data = {k: _column(table, k) for k in {key for key, _ in available.values()}}
    obs = np.stack([data[available[n][0]][:, available[n][1]] for n in want], axis=1).astype(np.float32)
    act = _column(table, ACTION).astype(np.float32)
    episode = _column(table, "episode_index").astype(np.int64)
    frame = _column(table, "frame_index").astype(np.int64)
    order = np.lexsort((frame, episode))  # frames in episode order, whatever the file order
    obs, act, episode = obs[order], act[order], episode[order]
    if np.any(np.diff(episode) < 0) or len(obs) != info.get("total_frames", len(obs)):
        raise ValueError(f"{str(p)!r}: the data holds {len(obs)} frames; info.json says {info.get('total_frames')}")
    ends = np.flatnonzero(np.diff(episode)) + 1
    ends = np.concatenate([ends, [len(episode)]]).astype(np.int64)
    extra = p / "meta" / "radp.json"
    attrs = json.loads(extra.read_text()) if extra.is_file() else {}
    return obs, act, ends, attrs


def lerobot_policy(pretrained: str | Path, task: str = "reach-v3", device: str = "cpu"):
    """A LeRobot ``DiffusionPolicy`` trained on ``task``'s demonstrations in this module's features (``radp collect
    --format lerobot`` or ``radp export-dataset``) as a radp policy (:class:`radp_core.lerobot.LeRobotDiffusion`):
    its observation split by :func:`feature_names`, its action bounds the task environment's. Runs under the DP
    and Guided-DP samplers, the real-time protocol and ``radp_bench.methods.run_episodes`` (needs lerobot)."""
    from radp_bench.task import get_task
    from radp_core.lerobot import LeRobotDiffusion

    spec = get_task(task)
    env = spec.make_env("none")
    Do = env.observation_space.shape[0]
    si, _, ei, _ = feature_names(spec.obs_parts, Do)
    return LeRobotDiffusion.from_lerobot(pretrained, obs_dim=Do, state_index=si, env_index=ei,
                                         action_low=env.action_space.low.tolist(),
                                         action_high=env.action_space.high.tolist(), task=spec.name, device=device)
