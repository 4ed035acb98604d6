"""Expert demonstrations of a task, stored as a zarr group (the layout of diffusion_policy's replay buffer).

Layout of ``PATH.zarr``::

    data/obs       (T, Do) float32  the task's observations (reach-v3: [tcp xyz, goal xyz], metres)
    data/action    (T, D) float32   the expert's actions (reach-v3: absolute tcp target, metres)
    meta/episode_ends (E,) int64    exclusive end of each episode in data/*
    attrs: format ("radp-demos"), task, n_episodes, episode_len, seed, expert, sha256 (per array)

The reach-v3 expert is MetaWorld's scripted ``SawyerReachV3Policy`` applied to the tcp (its observation's hand
slot holds the tcp), its delta converted to an absolute target ``tcp + delta * action_scale``
(:func:`radp_bench.envs.reach_obstacle.expert_target`).

The same demonstrations can be a LeRobotDataset v3 folder (:mod:`radp_bench.lerobot_data`): ``collect_demos(...,
format="lerobot")`` writes one, :func:`convert_dataset` turns either format into the other, and
:func:`load_demos` reads both (a LeRobot dataset's features mapped by name to the task's observation parts).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import zarr
from tqdm.auto import tqdm

from radp_bench import lerobot_data
from radp_bench.envs.reach_obstacle import expert_target
from radp_bench.task import get_task
from radp_core.atomic import interrupted_replacement, locked, recover, replace_dir

__all__ = ["expert_target", "collect_demos", "load_demos", "check_output", "convert_dataset", "FORMATS"]

FORMATS = ("zarr", "lerobot")


_FORMAT = "radp-demos"
_ARRAYS = ("data/obs", "data/action", "meta/episode_ends")


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def _is_dataset(p: Path) -> bool:
    return (p / "zarr.json").is_file() or (p / ".zgroup").is_file() or lerobot_data.is_lerobot_dataset(p)


def check_output(path: str | Path, overwrite: bool = False) -> Path:
    """Where :func:`collect_demos` may write: a new path, an empty folder, or (``overwrite``) a dataset.

    A folder holding anything but a dataset is never replaced, with or without ``overwrite``.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise ValueError(f"dataset path {str(p)!r} exists and is not a folder")
        if any(p.iterdir()):
            if not _is_dataset(p):
                raise ValueError(f"dataset path {str(p)!r} is a folder of other files; it is never replaced "
                                 "(choose a new path for --out)")
            if not overwrite:
                raise ValueError(f"dataset {str(p)!r} exists; pass overwrite=True (--overwrite) to replace it")
    return p


def collect_demos(path: str | Path, n_episodes: int = 4000, episode_len: int = 64, seed: int = 0,
                  progress: bool = True, task: str = "reach-v3", overwrite: bool = False,
                  format: str = "zarr") -> Path:
    """Roll out the task's expert obstacle-free for ``n_episodes`` seeds ``seed .. seed+n-1``; write ``path``.

    ``format``: ``"zarr"`` (radp's layout, above) or ``"lerobot"`` (a LeRobotDataset v3 folder).

    The dataset is written into a folder beside ``path`` that then takes its place (atomic: a crash leaves the
    old dataset or none); see :func:`check_output` for what may be replaced. Each array's sha256 goes into the
    attributes and :func:`load_demos` checks it.
    """
    if n_episodes < 1 or episode_len < 2:
        raise ValueError(f"need n_episodes >= 1 and episode_len >= 2, got {n_episodes}, {episode_len}")
    _check_format(format)
    with locked(Path(path), "dataset"):  # one writer: a second collect into the same path is refused up front
        return _collect(Path(path), n_episodes, episode_len, seed, progress, task, overwrite, format)


def _check_format(format: str) -> None:
    if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}")


def _collect(path: Path, n_episodes: int, episode_len: int, seed: int, progress: bool, task: str,
             overwrite: bool, format: str) -> Path:
    recover(path)  # an interrupted earlier collect: its previous dataset is what check_output judges
    p = check_output(path, overwrite)
    spec = get_task(task)
    env = spec.make_env("none", **spec.demo_env_kwargs)
    Do, D = env.observation_space.shape[0], env.action_space.shape[0]
    obs_all = np.zeros((n_episodes * episode_len, Do), np.float32)
    act_all = np.zeros((n_episodes * episode_len, D), np.float32)
    for e in tqdm(range(n_episodes), desc="collect", disable=not progress, dynamic_ncols=True):
        o, _ = env.reset(seed=seed + e)
        for t in range(episode_len):
            a = spec.expert(o[None])[0]
            obs_all[e * episode_len + t], act_all[e * episode_len + t] = o, a
            o, *_ = env.step(a)
    ends = np.arange(1, n_episodes + 1, dtype=np.int64) * episode_len
    attrs = dict(format=_FORMAT, task=spec.name, n_episodes=n_episodes, episode_len=episode_len, seed=seed,
                 expert=f"{type(spec).__name__}.expert")
    _write(p, obs_all, act_all, ends, attrs, format)
    return p


def _write(p: Path, obs: np.ndarray, act: np.ndarray, ends: np.ndarray, attrs: dict, format: str) -> None:
    """Write a dataset atomically (a sibling folder renamed into place); ``sha256`` of the arrays in its attrs."""
    attrs = dict(attrs, sha256={k: _digest(v) for k, v in zip(_ARRAYS, (obs, act, ends), strict=True)})
    with replace_dir(p) as tmp:
        if format == "lerobot":
            spec = get_task(attrs["task"])
            env = spec.make_env("none")
            lerobot_data.write_lerobot(tmp, obs, act, ends, obs_parts=spec.obs_parts, fps=round(1.0 / env.dt),
                                       task=spec.name, attrs=attrs, robot_type=type(env).__name__)
            return
        root = zarr.open_group(str(tmp), mode="w")
        chunk = min(len(obs), 8192)
        root.create_array("data/obs", data=obs, chunks=(chunk, obs.shape[1]))
        root.create_array("data/action", data=act, chunks=(chunk, act.shape[1]))
        root.create_array("meta/episode_ends", data=ends)
        root.attrs.update(attrs)


def convert_dataset(src: str | Path, out: str | Path, format: str = "lerobot", task: str | None = None,
                    overwrite: bool = False) -> Path:
    """Write the demonstrations at ``src`` (zarr or LeRobot) to ``out`` in ``format`` (``"lerobot"`` or ``"zarr"``).

    Arrays and attributes are kept exactly, so zarr -> LeRobot -> zarr gives the same arrays and attributes.
    ``task``: the registered task of a LeRobot dataset not written by radp (whose ``meta/radp.json`` names it).
    """
    _check_format(format)
    if Path(out).resolve() == Path(src).resolve():
        raise ValueError(f"--out {str(out)!r} is the source dataset itself; write to another folder")
    obs, act, ends, attrs = _load(Path(src), task)
    if task is not None:
        attrs["task"] = get_task(task).name
    if "task" not in attrs:
        raise ValueError(f"dataset {str(src)!r} does not name its task; pass task= (--task)")
    attrs.pop("sha256", None)
    with locked(Path(out), "dataset"):
        recover(Path(out))
        p = check_output(out, overwrite)
        _write(p, obs, act, ends, attrs, format)
    return p


def load_demos(path: str | Path, task: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a dataset written by :func:`collect_demos`: obs (T, Do), actions (T, D), episode_ends (E,).

    ``path`` is a zarr dataset or a LeRobotDataset v3 folder. A LeRobot dataset's features are mapped by name to
    ``task``'s observation parts (None: the task its ``meta/radp.json`` names; a dataset from elsewhere needs it).

    Raises ``ValueError`` for a path that is not a dataset, arrays of the wrong shapes, features that do not fit the
    task, or arrays that do not match their recorded sha256 (a missing or corrupt chunk file, e.g. an interrupted
    copy: zarr would fill it with zeros). Datasets written before checksums were recorded load with a warning.
    """
    return _load(Path(path), task)[:3]


def _load(p: Path, task: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    if not p.exists():
        recover(p)  # a collect killed between its two renames: the complete previous dataset back in place
    if not p.exists():
        old = interrupted_replacement(p)
        hint = f" (an interrupted collect left the previous dataset at {str(old)!r})" if old else ""
        raise ValueError(f"dataset path {str(p)!r} does not exist (run `radp collect --out {p}` first){hint}")
    if lerobot_data.is_lerobot_dataset(p):
        arrays, attrs = _load_lerobot(p, task)
    else:
        try:
            root = zarr.open_group(str(p), mode="r")
            arrays = [np.asarray(root[k]) for k in _ARRAYS]
            attrs = dict(root.attrs)
        except Exception as e:  # noqa: BLE001 - any zarr failure is a bad dataset path for the user
            raise ValueError(f"{str(p)!r} is not a radp demonstration dataset: {e}") from None
    sums = attrs.get("sha256")
    if sums is None:
        warnings.warn(f"dataset {str(p)!r} has no checksums (written by an older radp): missing chunks cannot be "
                      "detected; collect it again to add them", UserWarning, stacklevel=2)
    else:
        for k, a in zip(_ARRAYS, arrays, strict=True):
            if not isinstance(sums, dict) or sums.get(k) != _digest(a):
                raise ValueError(f"dataset {str(p)!r}: {k} does not match its recorded sha256 (a chunk file is "
                                 "missing or corrupt, e.g. an interrupted copy); copy or collect it again")
    obs, act, ends = arrays
    if obs.ndim != 2 or act.ndim != 2 or ends.ndim != 1 or len(obs) != len(act):
        raise ValueError(f"dataset {str(p)!r}: expected data/obs (T, Do), data/action (T, D), meta/episode_ends "
                         f"(E,); got {obs.shape}, {act.shape}, {ends.shape}")
    return obs, act, ends, attrs


def _load_lerobot(p: Path, task: str | None) -> tuple[list[np.ndarray], dict]:
    """A LeRobotDataset's arrays in the task's observation layout, and its radp attributes (if radp wrote it)."""
    extra = p / "meta" / "radp.json"
    named = None
    if extra.is_file():
        try:
            named = json.loads(extra.read_text()).get("task")
        except (json.JSONDecodeError, AttributeError):
            raise ValueError(f"{str(extra)!r} is not valid JSON") from None
    name = task or named
    if name is None:
        raise ValueError(f"LeRobot dataset {str(p)!r} was not written by radp: name its task (--task) so its "
                         "features can be mapped to the task's observation")
    spec = get_task(name)
    Do = spec.make_env("none").observation_space.shape[0]
    obs, act, ends, attrs = lerobot_data.read_lerobot(p, spec.obs_parts, Do)
    if task is not None and named is not None and get_task(named).name != spec.name:
        attrs.pop("sha256", None)  # read as another task: the recorded checksums are of the other layout
    return [obs, act, ends], attrs
