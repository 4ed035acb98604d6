"""Reach the goal through a user-given waypoint while a sphere moves across the path, with one line of guidance.

The RA-DP policy in ``checkpoints/reach-v3-radp`` was trained on obstacle-free demonstrations only; the
waypoint, the moving obstacle and the speed limit are all imposed at run time::

    guide = Repel(obstacle) + Waypoint(point) + 0.5 * SpeedLimit(v_max, dt)

Run: ``python examples/waypoint_reach.py [--seed 5] [--out runs/waypoint_reach.png]`` (``make demo``).
Prints success, closest approach to the waypoint, minimum clearance to the obstacle and tick latency, and
writes a plot of the trajectory.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from radp_bench.rollout import SamplerController, rollout
from radp_bench.task import get_task
from radp_core import Policy, QueueSampler
from radp_guide import GuidanceStepConfig, Repel, SpeedLimit, Spheres, Waypoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="checkpoints/reach-v3-radp")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--speed", type=float, default=0.2, help="obstacle speed, m/s")
    ap.add_argument("--v-max", type=float, default=0.5, help="speed limit, m/s")
    ap.add_argument("--offset", type=float, default=0.05, help="waypoint offset from the straight path, metres")
    ap.add_argument("--eta", type=float, default=1.0)
    ap.add_argument("--gradient", choices=["network", "x0"], default="network",
                    help="guidance gradient through the network (the paper) or w.r.t. the clean actions")
    ap.add_argument("--reach", type=float, default=0.03, help="the waypoint counts as passed within this, metres")
    ap.add_argument("--out", default="runs/waypoint_reach.png")
    args = ap.parse_args()

    policy = Policy.from_pretrained(args.checkpoint)
    task = get_task("reach-v3")
    env = task.make_env("dynamic", obstacle_speed=args.speed)
    obs, _ = env.reset(seed=args.seed)
    start, goal = task.part(obs, "ee").copy(), task.part(obs, "goal").copy()
    # a waypoint off the straight path: the midpoint, lifted by `offset` perpendicular to the path
    path = goal - start
    up = np.cross(path, np.cross([0.0, 0.0, 1.0], path))
    up /= np.linalg.norm(up)
    point = (start + goal) / 2 + args.offset * up

    scene = env.scene()
    obstacle = Spheres(torch.tensor(scene.centers).float(), torch.tensor(scene.radii).float(),
                       velocities=torch.tensor(scene.velocities).float(), dt=env.dt)
    waypoint = Waypoint(torch.tensor(point).view(1, 3).float(), tol=args.reach / 2)
    guide = Repel(obstacle) + waypoint + 0.5 * SpeedLimit(v_max=args.v_max, dt=env.dt)
    sampler = QueueSampler(policy, guide=guide, step=GuidanceStepConfig(eta=args.eta), seed=0,
                           gradient=args.gradient)

    class Binding:  # the guide's data, refreshed before every tick by the rollout loop
        def update(self, scenes, obs):
            (s,) = scenes
            guide.update(centers=torch.tensor(s.centers).float(), velocities=torch.tensor(s.velocities).float(),
                         current=torch.tensor(task.part(obs[0], "ee")).float())

    tcps, centers, closest = [start], [scene.centers[0].copy()], [np.inf]

    def record(i, env, o, info):
        tcps.append(task.part(o, "ee").copy())
        centers.append(env.scene().centers[0].copy())
        d_wp = float(np.linalg.norm(tcps[-1] - point))
        closest[0] = min(closest[0], d_wp)
        if d_wp < args.reach:
            waypoint.update(active=torch.tensor([False]))  # passed: stop pulling back towards it

    (r,) = rollout(task, [env], [args.seed], SamplerController(sampler), guide=Binding(), arm_check=False,
                   on_step=record)
    passed = closest[0] < args.reach
    success = r.success and passed
    print(f"success: {success} (goal reached {r.goal_reached}, collision steps {r.collision_steps}, "
          f"waypoint {'passed' if passed else 'missed'})")
    print(f"closest approach to the waypoint: {closest[0] * 100:.1f} cm")
    print(f"minimum clearance to the obstacle surface: {r.min_clearance * 100:.1f} cm")
    print(f"tick latency: median {r.tick_ms:.2f} ms, p95 {r.tick_ms_p95:.2f} ms "
          f"over {r.steps} ticks; guidance applied on {sampler.stats.guided} ticks")
    _plot(np.array(tcps), np.array(centers), point, goal, float(scene.radii[0]), Path(args.out))
    print(f"plot: {args.out}")


def _plot(tcps, centers, point, goal, radius, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, (i, j), labels in zip(axes, [(0, 1), (1, 2)], [("x (m)", "y (m)"), ("y (m)", "z (m)")], strict=True):
        ax.plot(tcps[:, i], tcps[:, j], "-", color="C0", label="end-effector")
        near = np.linalg.norm(centers - tcps, axis=1) < 0.25  # the obstacle's path while it is near the arm
        ax.plot(centers[near, i], centers[near, j], ":", color="C2", label="obstacle centre (near the arm)")
        closest = int(np.argmin(np.linalg.norm(tcps - centers, axis=1)))  # the obstacle at its closest approach
        ax.add_patch(plt.Circle((centers[closest, i], centers[closest, j]), radius, color="C2", alpha=0.3))
        ax.plot(*point[[i, j]], "k*", ms=12, label="waypoint")
        ax.plot(*goal[[i, j]], "ro", label="goal")
        ax.plot(*tcps[0, [i, j]], "bs", label="start")
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(fontsize=8)
    fig.suptitle("RA-DP: Repel(obstacle) + Waypoint(point) + 0.5 * SpeedLimit(v)")
    fig.tight_layout()
    fig.savefig(out, dpi=120)


if __name__ == "__main__":
    main()
