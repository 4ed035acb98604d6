"""A Franka Panda grasps a cube and lifts it to a goal: the RA-DP policy of ``checkpoints/franka-pick-radp``.

The policy was trained on 1,000 scripted demonstrations of ``radp/FrankaPick-v0`` (7 joint targets and a gripper
command at 50 Hz; docs/results.md has the commands). It runs here as RA-DP's queue sampler: one denoising step and
one executed action per control tick, unguided and without obstacles (docs/results.md, "The Franka's grasp-and-lift",
has the guided runs among obstacles seen by depth).

Run: ``python examples/franka_pick.py [--seed 30000] [--out-dir runs/franka_pick]``. Prints the outcome and writes
``franka_pick.gif`` (every third frame) and ``franka_pick.png`` (the cube's height, its distance to the goal and
the fingers' opening over the episode).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from radp_bench.envs.franka_pick import PICK_OBS_PARTS
from radp_bench.methods import shipped_checkpoint
from radp_bench.rollout import SamplerController, rollout
from radp_bench.task import get_task
from radp_core import Policy, make_sampler


def main(seed: int = 30000, out_dir: str | None = "runs/franka_pick", checkpoint: str | None = None):
    """One episode; returns (strict success, steps). ``out_dir=None`` writes nothing."""
    task = get_task("franka-pick")
    policy = Policy.from_pretrained(checkpoint or shipped_checkpoint("franka-pick", "radp"))
    env = task.make_env(render_mode="rgb_array" if out_dir else None, render_size=(240, 240))
    frames, trace = [], []

    def on_step(i, e, obs, info):
        trace.append((obs[PICK_OBS_PARTS["cube"]][2], info["goal_distance"], obs[PICK_OBS_PARTS["opening"]][0]))
        if out_dir and len(trace) % 3 == 1:
            frames.append(e.render())

    sampler = make_sampler("radp", policy)
    (res,) = rollout(task, [env], [seed], SamplerController(sampler), method="radp-unguided", obstacle="none",
                     on_step=on_step)
    print(f"seed {seed}: strict success {res.strict_success} ({res.strict_failure or 'ok'}) in {res.steps} steps, "
          f"median tick {res.tick_ms:.1f} ms")
    if out_dir:
        import imageio.v2 as imageio
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        imageio.mimsave(out / "franka_pick.gif", frames, duration=0.06, loop=0)
        t = np.arange(1, len(trace) + 1) * env.dt
        z, dist, opening = (np.array(c) * 100 for c in zip(*trace, strict=True))
        fig, ax = plt.subplots(figsize=(7, 3.2))
        ax.plot(t, z, label="cube height (cm)")
        ax.plot(t, dist, label="cube to goal (cm)")
        ax.plot(t, opening, label="finger opening (cm)")
        ax.axhline(5, color="k", lw=0.6, ls="--", label="success radius (5 cm)")
        ax.set_xlabel("time (s)")
        ax.legend(fontsize=8)
        ax.set_title(f"franka-pick, seed {seed}, RA-DP")
        fig.tight_layout()
        fig.savefig(out / "franka_pick.png", dpi=110)
        print(f"wrote {out / 'franka_pick.gif'} ({len(frames)} frames) and {out / 'franka_pick.png'}")
    return res.strict_success, res.steps


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=30000)
    ap.add_argument("--checkpoint", default=None, help="default: the shipped checkpoints/franka-pick-radp")
    ap.add_argument("--out-dir", default="runs/franka_pick")
    args = ap.parse_args()
    torch.set_num_threads(2)
    main(args.seed, args.out_dir, args.checkpoint)
