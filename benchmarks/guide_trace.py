"""Trace what the guide and the safety filter do, tick by tick, in one evaluated episode (a diagnostic, not a test).

    python benchmarks/guide_trace.py --preset scene-v2 --obstacle static-v2 --seed 40 --every 20 [--json OUT]

Runs episode ``--seed`` (with ``--batch N --batch-start S``: in the batch of seeds S .. S+N-1, as ``radp eval``
batches them, since an episode's noise depends on its batch) through the very code of ``radp eval`` for RA-DP with
the preset's setting, and records per control tick:

- the end-effector (m) and its clearance to the nearest sphere's surface (m);
- every leaf term of the guide (by name): its cost on the plan the guide last saw (and per slot, before the level
  weight), and the norm and sum over the horizon of its gradient w.r.t. that plan (m^-1): which term the
  normalised guidance step follows;
- the plan the guide last saw (H, 3) m (in ``--json`` only);
- the safety filter's displacement asked for and let through (m) and its binding rows (0: the end-effector,
  k >= 1: arm sphere k of the guide's arm map).

This is how the static-sphere stall of issue #30 was found (docs/notebook.md, "Why the static sphere stalls
RA-DP"): the plan through the sphere and the arm term's cost. It prints every ``--every``-th tick.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from radp_bench.evaluate import preset
from radp_bench.methods import Method, RunConfig, run_method, shipped_checkpoint
from radp_bench.task import get_task
from radp_core import Policy
from radp_guide.algebra import Sum
from radp_guide.shield import SafetyFilter


class _Tracer:
    """Wraps the guide's top-level sum and the filter to keep, per tick, each leaf's cost and gradient and the
    filter's binding rows (of environment ``i`` of the batch)."""

    def __init__(self, i: int):
        self.i = i
        self.ticks: list[dict] = []
        self._plan: dict = {}
        self._plan_m: list = []
        self._sum, self._filter = Sum.per_step, SafetyFilter._filter

    def install(self) -> None:
        tracer = self

        def per_step(term, traj, levels=None):
            out = tracer._sum(term, traj, levels)
            if len(term.terms) > 1 and traj.shape[0] > tracer.i:
                tracer._plan = tracer._terms(term, traj, levels, tracer.i)
                tracer._plan_m = traj[tracer.i].detach().double().tolist()
            return out

        def _filter(shield, command):
            command64 = np.asarray(command, dtype=np.float64)
            A, b, d_cmd = shield._barriers(command64)
            out = tracer._filter(shield, command)  # None where no command changed
            x0 = shield._now(command64.shape[0], np.float64)
            d = (command64 if out is None else np.asarray(out, dtype=np.float64)) - x0
            slack = (A @ d[..., None])[..., 0] - b
            M = shield.spheres.centers.shape[-2]
            i = tracer.i
            rows = sorted({int(k // M) for k in np.flatnonzero(slack[i] < 1e-6)})
            tracer.ticks.append({"asked_m": d_cmd[i].tolist(), "let_through_m": d[i].tolist(), "binding": rows,
                                 "terms": tracer._plan, "plan_m": tracer._plan_m})
            return out

        Sum.per_step, SafetyFilter._filter = per_step, _filter

    def remove(self) -> None:
        Sum.per_step, SafetyFilter._filter = self._sum, self._filter

    @staticmethod
    def _terms(term, traj, levels, b: int) -> dict:
        rows = {}
        with torch.enable_grad():
            for i, leaf in enumerate(term.terms):
                x = traj.detach().clone().requires_grad_(True)
                per_slot = leaf.per_step(x, levels)[b]
                cost = per_slot.sum()
                (g,) = torch.autograd.grad(cost, x, allow_unused=True)
                g = torch.zeros_like(x) if g is None else g
                rows[f"{i}:{leaf.name}"] = {"cost": float(cost.detach()), "grad_norm": float(g[b].norm()),
                                            "grad_sum": g[b].sum(0).tolist(), "per_slot": per_slot.tolist()}
        return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="scene-v2")
    ap.add_argument("--obstacle", default="static-v2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=1, help="environments in the batch (1: the episode alone)")
    ap.add_argument("--batch-start", type=int, default=None, help="the batch's first seed (default: --seed)")
    ap.add_argument("--latency", type=int, default=None, help="control periods per policy call (None: it waits)")
    ap.add_argument("--every", type=int, default=20, help="print every N-th tick")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg = preset(a.preset)
    task = get_task(cfg.task)
    setting = cfg.radp
    policy = Policy.from_pretrained(setting.checkpoint or shipped_checkpoint(cfg.task, "radp"))
    start = a.seed if a.batch_start is None else a.batch_start
    seeds = list(range(start, start + a.batch))
    if a.seed not in seeds:
        raise SystemExit(f"--seed {a.seed} is not in the batch {start} .. {start + a.batch - 1}")
    i = seeds.index(a.seed)
    envs = [task.make_env(a.obstacle) for _ in seeds]
    for env in envs:
        env.arm_info = True
    tracer = _Tracer(i)
    tracer.install()
    try:
        r = run_method(task, Method.RADP, policy, envs, seeds, a.obstacle, setting,
                       RunConfig(record=True, latency=a.latency))[i]
    finally:
        tracer.remove()
    traj = np.asarray(r.trajectory)
    env = envs[i]
    env.reset(seed=a.seed)
    scene = env.scene()
    goal = getattr(env, "goal", None)
    print(f"seed {a.seed}: {r.steps} steps, {r.strict_failure or 'strict success'}, path {r.path_length:.2f} m; "
          f"goal {None if goal is None else np.round(goal, 3)}, spheres {np.round(scene.centers, 3).tolist()}")
    out = []
    for k, tick in enumerate(tracer.ticks[: len(traj)]):
        ee = traj[k, :3]
        c = traj[k, 3:].reshape(-1, 3)
        clear = float((np.linalg.norm(c - ee, axis=1) - scene.radii).min()) if len(c) else float("nan")
        out.append({"tick": k, "ee_m": ee.tolist(), "clearance_m": clear, **tick})
        if k % a.every == 0:
            terms = "  ".join(f"{n.split(':', 1)[1]} {t['cost']:.3g} (|g| {t['grad_norm']:.3g})"
                              for n, t in tick["terms"].items())
            print(f"{k:4d} ee {np.round(ee, 3)} clear {clear:.3f} asked {np.round(tick['asked_m'], 4)} "
                  f"let {np.round(tick['let_through_m'], 4)} binding {tick['binding'][:6]} | {terms}")
    if a.json is not None:
        a.json.write_text(json.dumps({"seed": a.seed, "steps": r.steps, "failure": r.strict_failure,
                                      "ticks": out}, indent=1) + "\n")


if __name__ == "__main__":
    main()
