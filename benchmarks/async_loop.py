"""The asynchronous control loop driving the simulated robot in real time (issue #12): rate, jitter, overruns.

:class:`radp_core.realtime.AsyncControlLoop` ticks at ``--hz`` on its control thread, sending each command to the
reach environment (``radp/ReachObstacle-v0``, ``moving`` scenes: crossing, oncoming and intruding spheres) and
reading its observation; the guided RA-DP policy (the shipped checkpoint, the whole-arm guide of docs/notebook.md,
eta 0.5) is computed on the main thread, its guide refreshed from the scene and arm snapshots taken after each
step. Episodes run back to back (a new one when the env terminates or after 500 ticks) until ``--ticks`` ticks in
all. Printed and written (``--json``): ticks, p50/p99/max tick jitter (actual minus scheduled start), overruns
(ticks whose work ended after the deadline), late plans, holds, invalid commands (always 0), policy call time,
episode outcomes.

Between two calls the policy thread waits for the next request; torch's OpenMP threads then go to sleep, and
waking them costs every parallel region of the next call (measured: a 15 ms call took 24 ms in the loop with 2
threads). ``OMP_WAIT_POLICY=ACTIVE`` keeps them spinning (the call stays at 15 ms; the price is a busy core).

``--lerobot PATH``: a LeRobot DiffusionPolicy (its ``pretrained_model`` folder, trained on radp's exported reach
demonstrations) instead, as Guided-DP (DDIM over its horizon, 8 actions per plan, the same guide) through
:mod:`radp_core.lerobot`; run it in the LeRobot venv (issue #32).

Usage::

    OMP_WAIT_POLICY=ACTIVE python benchmarks/async_loop.py --ticks 10000 --hz 80 --delay 2 --threads 2 \
        --json docs/data/realtime/async_loop.json
    .venv-lerobot/bin/python benchmarks/async_loop.py \
        --lerobot runs/lerobot-dp-reach/checkpoints/last/pretrained_model --ticks 2000 --hz 20 --delay 2 \
        --json docs/data/lerobot32/async_loop.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from _timing import report

from radp_bench.guides import GuideSpec, SceneGuide
from radp_bench.task import get_task
from radp_core import DiffusionPolicySampler, Policy, QueueSampler
from radp_core.realtime import AsyncControlLoop, Chunker, LoopStats
from radp_guide import ArmConfig, AvoidConfig, GuidanceStepConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=10_000)
    ap.add_argument("--hz", type=float, default=80.0, help="control rate (the env's is 80 Hz)")
    ap.add_argument("--delay", type=int, default=2, help="expected control periods per policy call")
    ap.add_argument("--overrun", default="continue", choices=["continue", "hold"])
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--lerobot", type=Path, default=None, help="a LeRobot DiffusionPolicy folder, run as Guided-DP")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    task = get_task("reach-v3")
    if a.lerobot is not None:
        from radp_bench.lerobot_data import lerobot_policy

        policy = lerobot_policy(a.lerobot, "reach-v3")
    else:
        policy = Policy.from_pretrained("checkpoints/reach-v3-radp")
    env = task.make_env("moving")
    lo, hi = (b.numpy() for b in policy.action_bounds())
    total = LoopStats()
    episodes, seed = [], a.seed
    while total.ticks < a.ticks:
        obs, _ = env.reset(seed=seed)
        state = {"obs": obs, "scene": env.scene(), "arm": env.arm_linearization(), "done": False, "success": False,
                 "collision_steps": 0}
        # the guide reads snapshots the loop's thread takes after each step (never the env the loop is stepping)
        spec = GuideSpec(avoid=AvoidConfig(arm=ArmConfig(weight=3.0)))
        guide = SceneGuide(spec, task, [state["scene"]], env.dt, env.max_speed, level_weight=policy.noise.signal_rate,
                           arms=lambda state=state: [state["arm"]])
        if a.lerobot is not None:
            sampler = DiffusionPolicySampler(policy, guide=guide.term, step=GuidanceStepConfig(eta=0.5), seed=0)
        else:
            sampler = QueueSampler(policy, guide=guide.term, step=GuidanceStepConfig(eta=0.5), seed=0,
                                   max_action_change=0.02)

        def prepare(window, tick, guide=guide, state=state):  # on the worker: the latest snapshot
            guide.update([state["scene"]], window[:, -1])

        def get_obs(state=state):
            return state["obs"]

        def send(action, state=state):
            o, _, term, trunc, info = env.step(action)
            state.update(obs=o, scene=env.scene(), arm=env.arm_linearization())
            state["collision_steps"] += int(info["collision"])
            if term or trunc:
                state.update(done=True, success=bool(info["success"]))
                state["loop"].stop()

        chunker = Chunker(sampler, "chunk" if a.lerobot is not None else "queue", prepare=prepare)
        loop = state["loop"] = AsyncControlLoop(chunker, get_obs, send, lo, hi, 1.0 / a.hz, delay=a.delay,
                                                overrun=a.overrun)
        st = loop.run(min(500, a.ticks - total.ticks))
        for k in ("ticks", "overruns", "late_plans", "holds", "invalid", "calls"):
            setattr(total, k, getattr(total, k) + getattr(st, k))
        total.jitter_s += st.jitter_s
        total.call_s += st.call_s
        episodes.append({"seed": seed, "ticks": st.ticks, "goal_reached": state["success"],
                         "tcp_collision_steps": state["collision_steps"]})
        seed += 1
    out = {"policy": str(a.lerobot or "checkpoints/reach-v3-radp"), "hz": a.hz, "delay": a.delay,
           "overrun": a.overrun, "threads": a.threads, **total.summary(),
           "episodes": len(episodes), "goal_reached": float(np.mean([e["goal_reached"] for e in episodes])),
           "per_episode": episodes}
    report(out, a.json, skip=("per_episode",))


if __name__ == "__main__":
    main()
