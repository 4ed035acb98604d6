"""A Franka Panda, trained only on obstacle-free joint-space reaches, swings its arm around spheres it never saw.

The RA-DP policy in ``checkpoints/franka-reach-radp`` commands 7 joint targets; the whole-arm guide is one line
of the DSL, forward kinematics of every planned configuration included::

    servo = ServoModel(FRANKA_SERVO_A, FRANKA_SERVO_B)   # where the lagging arm goes, given the commands
    guide = (JointCollision(obstacles, fk, link_spheres=spheres, margin=0.03, swept=6, measured=q)
             + JointCollision(obstacles, fk, link_spheres=spheres, margin=0.03).through(servo)
             + SpeedLimit(FRANKA_VMAX, dt, dim=7, per_axis=True) + JointLimits(low, high))

(the first term charges the planned commands, ``swept=6`` also the segments from the measured configuration ``q``
to the first 6 of them; the second charges the configurations the arm will pass on its way, predicted by a model
of its position servo from the measured positions now and one step ago; moving spheres are handed to the guide
``--lead`` steps ahead, the arm's lag behind its command; the settings of ``radp eval --joint-servo add`` in
docs/notebook.md).

Run: ``python examples/franka_avoid.py [--seed 20007] [--obstacle static] [--out-dir runs/franka_avoid]``.
Runs the same episode unguided and guided, prints both outcomes, and writes ``franka_avoid.gif`` (the guided
episode) and ``franka_clearance.png`` (exact clearance of each part of the arm to the spheres over time, python-fcl
on the collision meshes, both runs).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from radp_bench.envs.franka_reach import (
    FRANKA_SERVO_A,
    FRANKA_SERVO_B,
    FRANKA_VMAX,
    franka_chain,
    franka_link_spheres,
    joint_ranges,
)
from radp_bench.envs.mujoco_shapes import BodyShapes
from radp_bench.rollout import SamplerController, rollout
from radp_bench.task import get_task
from radp_core import Policy, QueueSampler
from radp_guide import (
    ForwardKinematics,
    GuidanceStepConfig,
    JointCollision,
    JointLimits,
    ServoModel,
    SpeedLimit,
    Spheres,
)
from radp_guide.collision import RigidShapes

#: parts of the arm whose clearance is plotted: label -> bodies
PARTS = {"upper arm (link 1-3)": ("panda0_link1", "panda0_link2", "panda0_link3"),
         "elbow + forearm (link 4-5)": ("panda0_link4", "panda0_link5"),
         "wrist + hand (link 6-7)": ("panda0_link6", "panda0_link7"),
         "fingers": ("panda0_leftfinger", "panda0_rightfinger")}


class PartClearance:
    """Exact clearance (m) of each of :data:`PARTS` to the env's spheres now."""

    def __init__(self, env):
        shapes = BodyShapes(env.model, "panda0_link0", collision_only=True)
        self.groups = {}
        for label, bodies in PARTS.items():
            idx = [i for i, n in enumerate(shapes.names) if n.split("/")[0] in bodies]
            self.groups[label] = (shapes.geom_ids[idx], RigidShapes([shapes.shapes.shapes[i] for i in idx]))

    def __call__(self, env) -> dict[str, float]:
        scene, d = env.scene(), env.data
        return {label: rs.clearance(d.geom_xpos[g], d.geom_xmat[g].reshape(-1, 3, 3), scene.centers, scene.radii,
                                    cutoff=0.3).distance for label, (g, rs) in self.groups.items()}


def run(policy, task, obstacle: str, seed: int, guided: bool, eta: float, lead: int, frames: list | None):
    env = task.make_env(obstacle, render_mode="rgb_array" if frames is not None else None, render_size=(360, 360))
    obs, _ = env.reset(seed=seed)
    scene = env.scene()
    obstacles = Spheres(torch.tensor(scene.centers).float(), torch.tensor(scene.radii).float(),
                        velocities=torch.tensor(scene.velocities).float(), dt=env.dt)
    fk = ForwardKinematics(franka_chain(), link="panda0_link7")
    low, high = joint_ranges()
    q = torch.tensor(task.part(obs, "q")).float()
    spheres = franka_link_spheres()
    servo = ServoModel(torch.tensor(FRANKA_SERVO_A).float(), torch.tensor(FRANKA_SERVO_B).float(), measured=q)
    guide = (JointCollision(obstacles, fk, link_spheres=spheres, margin=0.03, swept=6, measured=q)
             + JointCollision(obstacles, fk, link_spheres=spheres, margin=0.03).through(servo)
             + SpeedLimit(FRANKA_VMAX, env.dt, dim=7, per_axis=True)
             + JointLimits(low, high))
    last_q = [q.reshape(1, 7)]
    sampler = QueueSampler(policy, guide=guide if guided else None, step=GuidanceStepConfig(eta=eta), seed=0,
                           gradient="x0")

    class Binding:  # the guide's data, refreshed before every tick by the rollout loop
        def update(self, scenes, obs):
            s = scenes[0]
            ahead = s.centers + s.velocities * lead * env.dt
            q_now = torch.tensor(task.part(obs, "q")).float().reshape(1, 7)
            guide.update(centers=torch.tensor(ahead).float(), velocities=torch.tensor(s.velocities).float(),
                         current=torch.tensor(task.part(obs, "command")).float(), measured=q_now)
            servo.set_state(q_now, last_q[0])
            last_q[0] = q_now

    parts, clearances = PartClearance(env), []

    def on_step(i, e, o, info):
        clearances.append(parts(e))
        if frames is not None and len(clearances) % 2 == 1:
            frames.append(e.render())

    (res,) = rollout(task, [env], [seed], SamplerController(sampler), guide=Binding() if guided else None,
                     method="radp" if guided else "radp-unguided", obstacle=obstacle, on_step=on_step)
    return res, clearances


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="checkpoints/franka-reach-radp")
    ap.add_argument("--obstacle", default="static", choices=["static", "moving", "scene"])
    ap.add_argument("--seed", type=int, default=20007)
    ap.add_argument("--eta", type=float, default=3.0)
    ap.add_argument("--lead", type=int, default=8, help="steps ahead the guide sees moving spheres")
    ap.add_argument("--out-dir", default="runs/franka_avoid")
    args = ap.parse_args()
    torch.set_num_threads(2)
    t0 = time.perf_counter()
    policy = Policy.from_pretrained(args.checkpoint)
    task = get_task("franka-reach")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames: list = []
    results = {}
    for guided in (False, True):
        res, clear = run(policy, task, args.obstacle, args.seed, guided, args.eta, args.lead,
                         frames if guided else None)
        label = "guided RA-DP" if guided else "unguided RA-DP"
        results[label] = clear
        print(f"{label:>15}: strict success {res.strict_success} ({res.strict_failure or 'ok'}), "
              f"{res.steps} steps, arm collision steps {res.arm_collision_steps}, min arm clearance "
              f"{res.min_arm_clearance * 100:.1f} cm, joint-limit steps {res.limit_violation_steps}, "
              f"median tick {res.tick_ms:.1f} ms")

    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    imageio.mimsave(out / "franka_avoid.gif", frames, duration=0.04, loop=0)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, (label, clear) in zip(axes, results.items(), strict=True):
        t = np.arange(1, len(clear) + 1) * task.make_env().dt
        for part in PARTS:
            ax.plot(t, [c[part] * 100 for c in clear], label=part)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_title(label)
        ax.set_xlabel("time (s)")
    axes[0].set_ylabel("clearance to the nearest sphere (cm)")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"franka-reach, {args.obstacle} scene, seed {args.seed}: exact clearance of the arm's parts")
    fig.tight_layout()
    fig.savefig(out / "franka_clearance.png", dpi=110)
    print(f"wrote {out / 'franka_avoid.gif'} ({len(frames)} frames) and {out / 'franka_clearance.png'} "
          f"in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
