"""LeRobot loads radp's LeRobotDataset v3 export (issue #32): episode count, frame count and every frame's values.

Run in the LeRobot venv with radp installed there (``bash benchmarks/lerobot_venv.sh .venv-lerobot`` then
``.venv-lerobot/bin/pip install -e .``), from the repository root::

    MUJOCO_GL=osmesa .venv-lerobot/bin/python benchmarks/lerobot_dataset_check.py --episodes 50 \\
        --json docs/data/lerobot32/dataset_check.json

It collects ``--episodes`` reach-v3 demonstrations as zarr, exports them with ``radp export-dataset``'s function,
opens the export with ``lerobot.datasets.lerobot_dataset.LeRobotDataset(root=...)``, iterates it with a torch
DataLoader and compares with the zarr arrays: counts, the first frame, and the largest difference over all frames.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--episode-len", type=int, default=64)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()

    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from radp_bench.data import collect_demos, convert_dataset, load_demos
    from radp_bench.lerobot_data import feature_names
    from radp_bench.task import get_task

    tmp = Path(tempfile.mkdtemp(prefix="radp-lerobot-"))
    src = collect_demos(tmp / "demos.zarr", a.episodes, a.episode_len, task=a.task, progress=False)
    out = convert_dataset(src, tmp / "lerobot", "lerobot")
    obs, act, ends = load_demos(src)
    spec = get_task(a.task)
    si, _, ei, _ = feature_names(spec.obs_parts, obs.shape[1])

    ds = LeRobotDataset(f"radp/{a.task}", root=out)
    first = ds[0]
    worst = 0.0
    frames = 0
    for batch in torch.utils.data.DataLoader(ds, batch_size=256, shuffle=False):
        idx = batch["index"].numpy()
        frames += len(idx)
        for key, cols in (("observation.state", si), ("observation.environment_state", ei)):
            worst = max(worst, float(np.abs(batch[key].numpy() - obs[idx][:, cols]).max()))
        worst = max(worst, float(np.abs(batch["action"].numpy() - act[idx]).max()))
    result = {
        "lerobot": lerobot.__version__, "task": a.task,
        "ours": {"episodes": len(ends), "frames": int(ends[-1])},
        "lerobot_dataset": {"episodes": ds.num_episodes, "frames": ds.num_frames, "iterated_frames": frames,
                            "fps": ds.fps},
        "first_frame": {"state": first["observation.state"].tolist(),
                        "environment_state": first["observation.environment_state"].tolist(),
                        "action": first["action"].tolist(), "ours_obs": obs[0].tolist(),
                        "ours_action": act[0].tolist()},
        "max_abs_difference_all_frames": worst,
    }
    ok = (ds.num_episodes == len(ends) and ds.num_frames == frames == int(ends[-1]) and worst == 0.0)
    result["identical"] = ok
    print(json.dumps(result, indent=2))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
