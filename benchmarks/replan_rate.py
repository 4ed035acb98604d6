"""Replanning-rate benchmark: RA-DP's queue tick vs DP's H-step replan, on one machine, same network.

Measures (median and p95 over many calls after warm-up, batch 1, interleaved in rounds):

- ``net_fwd``: one network forward (the clean-action prediction) without autograd;
- ``net_fwd_bwd``: one forward + backward of a scalar of the output w.r.t. the noisy input (weights frozen),
  the bare cost of a guidance gradient;
- ``radp_tick`` / ``radp_guided_tick``: one ``QueueSampler.step`` without / with a guide
  (``Repel + SpeedLimit`` with the obstacle next to the path, so the correction is really applied);
- ``dp_replan`` / ``guided_dp_replan``: one DP plan of H DDIM steps without / with guidance at every step;
- ``env_step`` (``da``): one step of ``radp/ReachObstacle-v0``.

Replanning frequencies (paper Sec. III-C): RA-DP ``1 / (dp + da)``, DP ``1 / (H dp + Ha da)`` with ``dp`` the
measured policy compute (RA-DP tick; DP replan / H) and ``Ha`` the action horizon.

With ``--task`` another task's environment (e.g. a MetaWorld checkpoint, ``--task mw-button-press-v3``) gives the
observation and ``env_step``; the guided measurements need the reach task's obstacle and are skipped there.

Usage::

    python benchmarks/replan_rate.py --json out.json [--checkpoint checkpoints/reach-v3-radp] [--threads 2]
    python benchmarks/replan_rate.py --checkpoint runs/metaworld/button-press-v3/radp/policy --task mw-button-press-v3
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from _timing import median_p95, timer

from radp_core import DiffusionPolicySampler, Policy, PolicyConfig, QueueSampler, ScheduleConfig, UNetConfig
from radp_guide import Repel, SpeedLimit, Spheres


def _policy(checkpoint: str | None) -> Policy:
    if checkpoint and Path(checkpoint, "config.json").exists():
        return Policy.from_pretrained(checkpoint)
    torch.manual_seed(0)  # untrained weights cost the same time
    p = Policy(PolicyConfig(obs_dim=6, action_dim=3, horizon=16, n_obs_steps=2), UNetConfig(), ScheduleConfig())
    p.obs_normalizer.fit(torch.rand(100, 6))
    p.action_normalizer.fit(torch.rand(100, 3))
    return p.eval()



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="checkpoints/reach-v3-radp")
    ap.add_argument("--ticks", type=int, default=300, help="timed calls per measurement and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--action-horizon", type=int, default=8)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--json", default=None, help="write the figures to this file")
    ap.add_argument("--task", default="reach-v3", help="the task whose environment gives obs and env_step")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    policy = _policy(args.checkpoint)
    policy.requires_grad_(False)
    cfg = policy.config
    H, D, Ha = cfg.horizon, cfg.action_dim, args.action_horizon
    from radp_bench.envs import ReachObstacleEnv
    from radp_bench.task import get_task

    guided = args.task == "reach-v3"
    env = ReachObstacleEnv("static") if guided else get_task(args.task).make_env("none")
    obs_np, info = env.reset(seed=0)
    obs = torch.tensor(obs_np, dtype=torch.float32).unsqueeze(0)
    ob = info.get("obstacle")

    def make_guide():
        g = Repel(Spheres(torch.tensor(ob["center"]).view(1, 3).float(), torch.tensor([ob["radius"]]).float()),
                  margin=0.3) + 0.5 * SpeedLimit(v_max=0.5, dt=env.dt, current=obs[0, :3])
        return g

    x = torch.randn(1, H, D)
    levels = policy.tau * torch.arange(1, H + 1).view(1, H)
    # a new observation at every call, as on a robot: a network with a point-cloud encoder reuses the encodings of
    # an unchanged history (radp_core.network.ConditionalUnet1D.encode), which a repeated input would turn into a
    # cache hit; the state network has no such reuse, and the figures are the same either way there
    pool = [obs + 1e-4 * torch.randn(obs.shape, generator=torch.Generator().manual_seed(i)) for i in range(64)]
    turn = [0]

    def fresh() -> torch.Tensor:
        turn[0] += 1
        return pool[turn[0] % len(pool)]

    def net_fwd():  # one full forward: every observation of the history encoded (a new history each call)
        hist = policy.obs_normalizer.normalize(fresh()).unsqueeze(1).expand(1, cfg.n_obs_steps, -1)
        with torch.inference_mode():
            policy.model(x, levels, hist)

    def net_fwd_bwd():
        hist = policy.obs_normalizer.normalize(fresh()).unsqueeze(1).expand(1, cfg.n_obs_steps, -1)
        xg = x.clone().requires_grad_(True)
        out = policy.model(xg, levels, hist)
        torch.autograd.grad(out.sum(), xg)

    def replan(sampler):  # a replan after Ha ticks: the history holds the last N observations, all new
        for _ in range(cfg.n_obs_steps):
            sampler.history.push(fresh())
        sampler.plan()

    radp = QueueSampler(policy, seed=0)
    radp.reset(obs)
    radp_g = QueueSampler(policy, guide=make_guide() if guided else None, seed=0)
    radp_g.reset(obs)
    dp = DiffusionPolicySampler(policy, action_horizon=Ha, seed=0)
    dp.reset(obs)
    dp_g = DiffusionPolicySampler(policy, guide=make_guide() if guided else None, action_horizon=Ha, seed=0)
    dp_g.reset(obs)
    env_action = env.tcp if guided else np.zeros(env.action_space.shape, np.float32)

    def env_step():
        nonlocal obs_np
        obs_np, _, term, trunc, _ = env.step(env_action)
        if term or trunc:
            env.reset(seed=0)

    measures = {
        "net_fwd_ms": net_fwd,
        "net_fwd_bwd_ms": net_fwd_bwd,
        "radp_tick_ms": lambda: radp.step(fresh()),
        "radp_guided_tick_ms": lambda: radp_g.step(fresh()),
        "dp_replan_ms": lambda: replan(dp),
        "guided_dp_replan_ms": lambda: replan(dp_g),
        "env_step_ms": env_step,
    }
    if not guided:
        for k in ("radp_guided_tick_ms", "guided_dp_replan_ms"):
            del measures[k]
    samples: dict[str, list[float]] = {k: [] for k in measures}
    for fn in measures.values():
        timer(fn, args.warmup)
    for _ in range(args.rounds):
        for k, fn in measures.items():
            n = max(args.ticks // H, 10) if "replan" in k else args.ticks
            samples[k] += timer(fn, n)

    res = median_p95(samples)
    da = res["env_step_ms"]
    res["rf_radp_hz"] = 1e3 / (res["radp_tick_ms"] + da)
    res["rf_dp_hz"] = 1e3 / (res["dp_replan_ms"] + Ha * da)
    res["rf_ratio"] = res["rf_radp_hz"] / res["rf_dp_hz"]
    if guided:
        res["rf_radp_guided_hz"] = 1e3 / (res["radp_guided_tick_ms"] + da)
        res["rf_guided_dp_hz"] = 1e3 / (res["guided_dp_replan_ms"] + Ha * da)
        res["rf_guided_ratio"] = res["rf_radp_guided_hz"] / res["rf_guided_dp_hz"]
        res["guided_correction_applied"] = radp_g.stats.guided > 0
    res.update(H=H, Ha=Ha, threads=torch.get_num_threads(), checkpoint=str(args.checkpoint), task=args.task,
               params=sum(p.numel() for p in policy.model.parameters()))

    targets = {
        "rf_ratio >= 0.9*H": res["rf_ratio"] >= 0.9 * H,
        "radp_tick <= 1.05*net_fwd": res["radp_tick_ms"] <= 1.05 * res["net_fwd_ms"],
    }
    if guided:
        targets["radp_guided_tick <= 1.10*net_fwd_bwd"] = res["radp_guided_tick_ms"] <= 1.10 * res["net_fwd_bwd_ms"]
    res["targets_met"] = targets
    print(f"{'measure':<22}{'median ms':>11}{'p95 ms':>10}")
    for k in measures:
        print(f"{k[:-3]:<22}{res[k]:>11.3f}{res[k.replace('_ms', '_p95_ms')]:>10.3f}")
    print(f"RA-DP RF {res['rf_radp_hz']:.1f} Hz, DP RF {res['rf_dp_hz']:.1f} Hz, ratio {res['rf_ratio']:.2f} "
          f"(target >= {0.9 * H:.1f}); tick/fwd {res['radp_tick_ms'] / res['net_fwd_ms']:.3f} (target <= 1.05)")
    if guided:
        print(f"guided: {res['rf_radp_guided_hz']:.1f} vs {res['rf_guided_dp_hz']:.1f} Hz (ratio "
              f"{res['rf_guided_ratio']:.2f}); guided tick/fwd+bwd "
              f"{res['radp_guided_tick_ms'] / res['net_fwd_bwd_ms']:.3f} (target <= 1.10)")
    for name, ok in targets.items():
        print(f"  {'PASS' if ok else 'MISS'} {name}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
