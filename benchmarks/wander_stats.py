"""Where a guided reach episode's extra path comes from (issue #10): how far the hand strays, and which guide term
dominated the cost on the steps that did not move it towards the goal.

    python benchmarks/wander_stats.py --seeds 0 49 [--obstacle scene] [--arm-spheres fitted] [--arm-min-gain 0.5]
        [--max-norm 0.3]

RA-DP with the third and fourth test runs' settings otherwise (eta 0.25, arm term weight 3 margin 1.5 cm, 2 cm
slew limit, safety filter gamma 0.15 smoothing 0.92), one batch of all seeds, one thread. Prints JSON:

- ``far_from_goal``: episodes whose tcp was more than ``--far`` metres from the goal at some step;
- ``at_box_edge``: episodes whose tcp came within 1 cm of the policy's action box (its training range);
- ``guided_step_share``: steps on which the guide's cost was positive; ``term_step_share``: the same per term;
  ``first_tick_share``: per term, the share of episodes in which it had a cost at the first tick;
- ``off_goal_motion_m``: summed over episodes and steps, a step's length plus the change of the goal distance
  (0 for a step straight at the goal, twice its length straight away), in total and split by the guide term that
  made up at least half of the cost on that step (``none``: no term did, or no cost).

The per-term costs are ``Term.breakdown`` of the plan each tick's guidance step charges (the guide's ``term`` is
wrapped for this script only). Run it alone: it is a measurement, not a test.
"""

from __future__ import annotations

import argparse
import json
import warnings
from dataclasses import replace

import numpy as np
import torch

from radp_bench.evaluate import Method, RunConfig, run_episodes
from radp_bench.presets import radp_scene
from radp_bench.task import get_task
from radp_core import Policy


class _Logged:
    """A guide term that records ``breakdown`` of every plan it is asked to charge."""

    def __init__(self, term, log):
        self._term, self._log = term, log

    def __call__(self, traj, levels=None):
        with torch.no_grad():
            self._log.append({k: v.numpy().copy() for k, v in self._term.breakdown(traj.detach(), levels).items()})
        return self._term(traj, levels=levels)

    def __getattr__(self, name):
        return getattr(self._term, name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=[0, 49], help="first and last seed (one batch)")
    ap.add_argument("--obstacle", default="scene")
    ap.add_argument("--arm-spheres", choices=["enclosing", "fitted"], default="enclosing")
    ap.add_argument("--arm-min-gain", type=float, default=0.0)
    ap.add_argument("--max-norm", type=float, default=1.0, help="the guidance step's cap (GuidanceStepConfig)")
    ap.add_argument("--far", type=float, default=0.45, help="metres from the goal counted as far")
    ap.add_argument("--checkpoint", default="checkpoints/reach-v3-radp")
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    seeds = list(range(args.seeds[0], args.seeds[1] + 1))
    base = radp_scene()  # the headline setting, with this script's arm spheres, min gain and cap
    avoid = base.guide.avoid
    avoid = replace(avoid, arm=replace(avoid.arm, spheres=args.arm_spheres, min_gain=args.arm_min_gain),
                    shield=replace(avoid.shield, min_gain=args.arm_min_gain))
    setting = replace(base, guide=replace(base.guide, avoid=avoid),
                      sampler=replace(base.sampler, step=replace(base.sampler.step, max_norm=args.max_norm)))
    log: list[dict] = []
    task = get_task("reach-v3")
    build = task.guide

    def logged_build(*a, **k):
        guide = build(*a, **k)
        guide.term = _Logged(guide.term, log)
        return guide

    task.guide = logged_build  # this instance only
    policy = Policy.from_pretrained(args.checkpoint)
    rs = run_episodes(Method.RADP, policy, seeds, args.obstacle, setting,
                      RunConfig(batch=len(seeds), record=True, reference=False), task)
    lo, hi = (b.numpy() for b in policy.action_bounds())
    env = get_task("reach-v3").make_env(args.obstacle)
    keys = list(log[0]) if log else []
    cost = {k: np.array([entry[k] for entry in log]) for k in keys}  # (ticks, B)
    far = edge = guided = steps = 0
    off = {k: 0.0 for k in [*keys, "none"]}
    for i, r in enumerate(rs):
        obs, _ = env.reset(seed=r.seed)
        goal, start = obs[3:6], obs[:3]
        ee = np.array(r.trajectory)[:, :3]
        n = len(ee)
        d = np.linalg.norm(ee - goal, axis=1)
        far += bool((d > args.far).any())
        edge += bool(((ee <= lo + 0.01) | (ee >= hi - 0.01)).any())
        path = np.concatenate([start[None], ee])
        wasted = np.linalg.norm(np.diff(path, axis=0), axis=1) + np.diff(np.linalg.norm(path - goal, axis=1))
        total = sum(cost[k][:n, i] for k in keys) if keys else np.zeros(n)
        guided += int((total > 0).sum())
        steps += n
        dominant = np.full(n, "none", dtype=object)
        for k in keys:
            dominant[(cost[k][:n, i] >= 0.5 * total) & (total > 0)] = k
        for k in off:
            off[k] += float(wasted[dominant == k].sum())
    out = {"seeds": args.seeds, "obstacle": args.obstacle, "arm_spheres": args.arm_spheres,
           "arm_min_gain": args.arm_min_gain, "max_norm": args.max_norm, "episodes": len(rs),
           "strict_success": float(np.mean([r.strict_success for r in rs])),
           "far_from_goal": far, "far_m": args.far, "at_box_edge": edge,
           "guided_step_share": guided / max(steps, 1),
           "term_step_share": {k: float(np.mean([(cost[k][:r.steps, i] > 0).mean() for i, r in enumerate(rs)]))
                               for k in keys},
           "first_tick_share": {k: float((cost[k][0] > 0).mean()) for k in keys},
           "off_goal_motion_m": {"total": sum(off.values()), **{k: round(v, 2) for k, v in off.items()}}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
