"""Ablations for docs/notebook.md: guidance step size (paper Fig. 5), obstacle speed (Fig. 6), one rendered rollout.

    python benchmarks/ablations.py --what eta   --out docs/img     # trajectories for several eta, one moving obstacle
    python benchmarks/ablations.py --what speed --out docs/img     # success / collision steps vs obstacle speed
    MUJOCO_GL=osmesa python benchmarks/ablations.py --what gif --out docs/img  # one RA-DP rollout, rendered

Each writes PNG/GIF files and a JSON of the numbers next to them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from radp_bench.envs import ReachObstacleEnv
from radp_bench.evaluate import Method, MethodConfig, RunConfig, run_episodes, run_method, summarize
from radp_bench.guides import GuideSpec
from radp_core import Policy, SamplerConfig
from radp_guide import AvoidConfig, GuidanceStepConfig, RepelConfig

#: the obstacle expressions compared here (--guide)
GUIDE_KINDS = ("point", "point+sight", "path", "point+swept")


def setting(kind: str, form: str, eta: float, cap: float = 1.0) -> MethodConfig:
    """The guide of ``kind`` with the repulsion ``form``, a Polyak step ``eta`` capped at ``cap``."""
    repel = RepelConfig(form=form, along="path" if kind == "path" else "points")
    avoid = AvoidConfig(repel=repel, sight=AvoidConfig().sight if kind == "point+sight" else None,
                        fan=kind == "point+swept")
    return MethodConfig(guide=GuideSpec(avoid=avoid),
                        sampler=SamplerConfig(step=GuidanceStepConfig(eta=eta, max_norm=cap)))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def eta_ablation(policy, out: Path, seed: int, speed: float, etas, form: str, caps=(1.0,),
                 guide_kind: str = "point+sight") -> dict:
    """One RA-DP rollout per (eta, step cap) against the same moving obstacle."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 5))
    numbers = {}
    settings = [(0.0, caps[0])] if 0.0 in etas else []  # the unguided run once
    settings += [(eta, cap) for cap in caps for eta in etas if eta > 0]
    for i, (eta, cap) in enumerate(settings):
        method = "radp" if eta > 0 else "radp-unguided"
        r = run_episodes(method, policy, [seed], "dynamic", setting(guide_kind, form, eta, cap),
                         RunConfig(obstacle_speed=speed, batch=1, record=True))[0]
        tr = np.array(r.trajectory)
        label = "unguided" if eta == 0 else f"eta={eta}" + (f", cap={cap}" if len(caps) > 1 else "")
        ax.plot(tr[:, 0], tr[:, 1], color=f"C{i}", label=f"{label}: {'success' if r.success else r.failure}")
        if i == 0:
            ax.plot(tr[:, 3], tr[:, 4], "k:", label="obstacle centre")
            hit = int(np.argmin(np.linalg.norm(tr[:, :3] - tr[:, 3:6], axis=1)))
            ax.add_patch(plt.Circle((tr[hit, 3], tr[hit, 4]), 0.05, color="k", alpha=0.15))
        numbers[label] = {"success": r.success, "failure": r.failure, "collision_steps": r.collision_steps,
                             "min_clearance_m": r.min_clearance, "steps": r.steps}
    env = ReachObstacleEnv("dynamic", obstacle_speed=speed)
    obs, _ = env.reset(seed=seed)
    ax.plot(*obs[3:5], "r*", ms=14, label="goal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"RA-DP, moving obstacle {speed} m/s (seed {seed}): guidance step size", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "eta_ablation.png", dpi=120)
    return numbers


def speed_ablation(policies, out: Path, speeds, episodes: int, seed: int, settings: dict,
                   kind: str = "dynamic") -> dict:
    plt = _plt()
    numbers = {}
    seeds = list(range(seed, seed + episodes))
    max_speed = ReachObstacleEnv().max_speed
    for m, pol in policies.items():
        numbers[m] = []
        for v in speeds:
            s = summarize(run_episodes(m, pol, seeds, kind, setting(settings[m]["guide"], settings[m]["form"],
                                                                    settings[m]["eta"]),
                                       RunConfig(obstacle_speed=v, batch=episodes, arm_check=False)))
            s["speed"], s["normalized_speed"] = v, v / max_speed
            numbers[m].append(s)
            print(f"[speed] {kind} {m} {v} m/s: success {s['success']:.2f} "
                  f"collision steps {s['mean_collision_steps']:.2f}", flush=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for m, rows in numbers.items():
        x = [r["normalized_speed"] for r in rows]
        style = dict(ls="--", alpha=0.6) if m in ("expert", "radp-unguided") else {}
        axes[0].errorbar(x, [r["success"] for r in rows],
                         yerr=np.array([[r["success"] - r["success_ci95"][0], r["success_ci95"][1] - r["success"]]
                                        for r in rows]).T, marker="o", capsize=3, label=m, **style)
        axes[1].plot(x, [r["mean_collision_steps"] for r in rows], marker="o", label=m, **style)
    axes[0].set_ylabel("success rate (95% Wilson)")
    axes[1].set_ylabel("mean collision steps per episode")
    for ax in axes:
        ax.set_xlabel("obstacle speed / end-effector max speed (0.8 m/s)")
        ax.legend()
    fig.suptitle(f"{'Crossing' if kind == 'dynamic' else 'Oncoming'} obstacle, {episodes} episodes per point "
                 f"(seeds {seed}..{seed + episodes - 1})")
    fig.tight_layout()
    fig.savefig(out / f"speed_ablation{'' if kind == 'dynamic' else '_' + kind}.png", dpi=120)
    return numbers


def gif(policy, out: Path, seed: int, speed: float, eta: float, form: str,
        guide_kind: str = "point+sight") -> dict:
    """One guided RA-DP episode through the shared rollout loop, rendered every other step."""
    import imageio.v2 as imageio

    from radp_bench.task import get_task

    task = get_task("reach-v3")
    env = task.make_env("dynamic", obstacle_speed=speed, render_mode="rgb_array", render_size=(240, 240))
    frames: list = []

    def render(i, env, obs, info):
        if info["steps"] % 2 == 1:  # steps 1, 3, ...: every other frame after the first
            frames.append(env.render())

    run = RunConfig(obstacle_speed=speed, batch=1)
    env.reset(seed=seed)
    frames.append(env.render())  # the start (rollout resets to the same seed again)
    (r,) = run_method(task, Method.RADP, policy, [env], [seed], "dynamic", setting(guide_kind, form, eta), run,
                      on_step=render)
    frames.append(env.render())
    env.close()
    imageio.mimsave(out / "rollout.gif", frames, duration=0.05, loop=0)
    return {"seed": seed, "speed": speed, "steps": r.steps, "success": r.success,
            "collision_steps": r.collision_steps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--what", choices=["eta", "speed", "gif"], required=True)
    ap.add_argument("--radp-checkpoint", default="checkpoints/reach-v3-radp")
    ap.add_argument("--dp-checkpoint", default="checkpoints/reach-v3-dp")
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--speed", type=float, default=0.3)
    ap.add_argument("--etas", type=float, nargs="+", default=[0.0, 0.25, 0.5, 1.0, 2.0])
    ap.add_argument("--caps", type=float, nargs="+", default=[1.0], help="guidance step caps (max_norm) to vary")
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3, 0.5, 0.8])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--eta-radp", type=float, default=1.0)
    ap.add_argument("--eta-dp", type=float, default=1.0)
    ap.add_argument("--form", default="metric")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (the docs' figures used 1)")
    ap.add_argument("--kind", default="dynamic", choices=["dynamic", "oncoming"], help="moving obstacle (speed)")
    ap.add_argument("--guide", default="point+sight", choices=GUIDE_KINDS,
                    help="obstacle guide (see radp_bench.evaluate.make_obstacle_guide)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    radp = Policy.from_pretrained(args.radp_checkpoint)
    if args.what == "eta":
        res = eta_ablation(radp, out, args.seed, args.speed, args.etas, args.form, args.caps, args.guide)
    elif args.what == "speed":
        dp = Policy.from_pretrained(args.dp_checkpoint)
        settings = {"radp": {"eta": args.eta_radp, "form": args.form, "guide": args.guide},
                    "guided-dp": {"eta": args.eta_dp, "form": args.form, "guide": args.guide}}
        settings["expert"] = settings["radp-unguided"] = settings["radp"]  # (no guide is used)
        policies = {Method.RADP: radp, Method.GUIDED_DP: dp, Method.RADP_UNGUIDED: radp, Method.EXPERT: None}
        res = speed_ablation(policies, out, args.speeds, args.episodes, args.seed, settings, args.kind)
    else:
        res = gif(radp, out, args.seed, args.speed, args.eta_radp, args.form, args.guide)
    name = args.what if args.what != "speed" or args.kind == "dynamic" else f"speed_{args.kind}"
    (out / f"{name}_ablation.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
    print(json.dumps(res, indent=1, default=float)[:2000])


if __name__ == "__main__":
    main()
