"""Evaluation throughput: episodes per minute of ``radp eval`` at batch 50 on the scene distribution, this tree
against an earlier commit, side by side in one run (the same machine, the same seeds, one after the other).

    python benchmarks/eval_throughput.py --baseline-rev 3724a9d --episodes 50 --threads 1 [--json OUT]

The baseline runs from a git worktree of ``--baseline-rev`` (made under /tmp if missing) with its own flags for the
same setting (RA-DP's published scene-v2 setting); both write their episodes, and the script checks they are the
same episodes (``compare_episodes``) before printing the rates. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the flat flags of the commits before the nested configs, for RA-DP's published scene-v2 setting
OLD_FLAGS = ["--methods", "radp", "--eta-radp", "0.25", "--max-norm", "0.3", "--lane", "0.3", "--arm-guide",
             "--arm-weight", "3", "--arm-margin", "0.015", "--arm-spheres", "fitted", "--arm-min-gain", "0.5",
             "--max-action-change", "0.02", "--shield", "--shield-gamma", "0.15", "--shield-smoothing", "0.92"]


def _timed(cmd: list[str], cwd: Path) -> float:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline-rev", default="3724a9d")
    ap.add_argument("--worktree", type=Path, default=Path("/tmp/radp-baseline"))
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=70000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--this-first", action="store_true",
                    help="time this tree before the baseline (run both orders: the machine's speed drifts)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    if not (a.worktree / "radp_bench").is_dir():
        subprocess.run(["git", "worktree", "add", "-f", str(a.worktree), a.baseline_rev], cwd=ROOT, check=True)
    out = Path("/tmp") / f"radp-throughput-{os.getpid()}"
    out.mkdir(exist_ok=True)
    common = ["--obstacles", "scene-v2", "--episodes", str(a.episodes), "--seed", str(a.seed), "--threads",
              str(a.threads)]
    py = [sys.executable, "-m", "radp_bench.cli", "eval"]
    runs = {"baseline": lambda: _timed([*py, *OLD_FLAGS, *common, "--batch", "50", "--out", str(out / "baseline.json")],
                                       a.worktree),
            "this": lambda: _timed([*py, "--preset", "scene-v2", "--methods", "radp", *common, "--run.batch", "50",
                                    "--out", str(out / "this.json")], ROOT)}
    order = ["this", "baseline"] if a.this_first else ["baseline", "this"]
    times = {name: runs[name]() for name in order}
    old, new = times["baseline"], times["this"]
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from compare_episodes import main as compare

    same = compare(str(out / "baseline.json"), str(out / "this.json")) == 0
    res = {"episodes": a.episodes, "batch": 50, "threads": a.threads, "baseline_rev": a.baseline_rev,
           "baseline_s": old, "this_s": new, "baseline_episodes_per_min": 60 * a.episodes / old,
           "this_episodes_per_min": 60 * a.episodes / new, "speedup": old / new, "same_episodes": same,
           "order": order}
    print(json.dumps(res, indent=1))
    if a.json is not None:
        a.json.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
