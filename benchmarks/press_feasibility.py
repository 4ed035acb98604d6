"""Can button-press-wall's button be pressed, in the posture the wall-free policy learned, without touching the wall?

    python benchmarks/press_feasibility.py --seeds 11000 11099 --eval docs/data/wall30/button_press_wall_test2_radp.json

The ``button-press-v3`` policies (trained on wall-free demonstrations) press the way that task's scripted expert
does: the tcp 7 cm below the button (``PRESS_HEIGHT``), the hand pushing the button's rod along +y. In
``button-press-wall-v3`` the wall (x in [0, 0.2] m, y 0.59-0.61 m, top 0.15 m) stands 5-10 cm in front of the rod's
tip, so for a button behind the wall there may be no room for the hand in that posture.

Per seed, with the wall made passable (``MetaWorldWallEnv.set_wall_collides(False)``; contact still measured
exactly), a scripted hand takes that posture at each x offset from the button in ``--offsets`` (m), then pushes
along +y until the button counts as pressed (MetaWorld's success) or 120 steps pass. The seed's figure is the
largest clearance between the gripper and the wall over a push that pressed the button (m; negative: the gripper is
inside the wall, so the press is impossible in that posture without contact). Offsets left of the button (x < 0)
are the useful ones: the hand's disc still meets the rod's tip 6 cm to its side, but not 7 cm.

Prints JSON: per seed the button's x (m) and that clearance, the share of seeds under 0 and under 1 cm, and with
``--eval`` (``radp eval`` outputs of the same seeds) each method's strict success per clearance bin, a run under a
latency listed apart. This is a verdict on one posture, the policy's, not on every posture: MetaWorld's own wall
expert presses from above the wall instead, and touches it on many of the same seeds.
"""

from __future__ import annotations

import argparse
import json
import warnings

import numpy as np

from radp_bench.task import get_task

PRESS_HEIGHT = -0.07  # m: the tcp below the button in button-press-v3's scripted expert (and so in its demonstrations)
APPROACH_Y = 0.45  # m: in front of the wall (its front face at y = 0.59 m)
GAIN = 30.0  # the scripted hand's proportional gain (action units per metre, clipped to [-1, 1])


def _drive(env, obs, target, steps):
    for _ in range(steps):
        a = np.append(np.clip((target - obs[:3]) * GAIN, -1.0, 1.0), -1.0)
        obs, *_ = env.step(a)
    return obs


def press_clearance(env, seed: int, dx: float) -> tuple[bool, float]:
    """(pressed, min gripper-wall clearance over the push, m) of one scripted press at x offset ``dx`` (m)."""
    obs, _ = env.reset(seed=seed)
    button = obs[4:7].copy()
    x, z = button[0] + dx, button[2] + PRESS_HEIGHT
    obs = _drive(env, obs, np.array([x, APPROACH_Y, obs[2]]), 60)
    obs = _drive(env, obs, np.array([x, APPROACH_Y, z]), 60)
    clearance = np.inf
    for _ in range(120):
        a = np.array([np.clip((x - obs[0]) * GAIN, -1, 1), 0.5, np.clip((z - obs[2]) * GAIN, -1, 1), -1.0])
        obs, _, term, trunc, info = env.step(a)
        if obs[5] > button[1] + 0.002:  # the rod has moved: the push is on
            clearance = min(clearance, info["clearance"])
        if info["success"]:
            return True, float(clearance)
        if term or trunc:
            break
    return False, float(clearance)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=[11000, 11099], help="first and last seed")
    ap.add_argument("--offsets", type=float, nargs="+", default=[-0.06, -0.05, -0.04, -0.03, -0.02, -0.01, 0.0],
                    help="x offsets of the hand from the button (m)")
    ap.add_argument("--eval", nargs="+", default=[],
                    help="radp eval JSONs of the same seeds: success per clearance bin")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    env = get_task("button-press-wall-v3").make_env("wall")
    env.set_wall_collides(False)
    rows = {}
    for s in range(a.seeds[0], a.seeds[1] + 1):
        obs, _ = env.reset(seed=s)
        best = -np.inf
        for dx in a.offsets:
            pressed, c = press_clearance(env, s, dx)
            if pressed:
                best = max(best, c)
        rows[s] = {"button_x": round(float(obs[4]), 4), "clearance": round(best, 4) if np.isfinite(best) else None}
    c = np.array([r["clearance"] if r["clearance"] is not None else -1.0 for r in rows.values()])
    out = {"seeds": a.seeds, "offsets": a.offsets, "share_intersecting": float((c < 0).mean()),
           "share_under_1cm": float((c < 0.01).mean()),
           "intersecting": [s for s, v in zip(rows, c, strict=True) if v < 0]}
    if a.eval:
        episodes = [e for path in a.eval for e in json.load(open(path))["episodes"]]
        bins = {"< 0": (-np.inf, 0.0), "0-1 cm": (0.0, 0.01), ">= 1 cm": (0.01, np.inf)}
        table = {}
        for e in episodes:
            if e["seed"] not in rows:
                continue
            v = rows[e["seed"]]["clearance"]
            v = -1.0 if v is None else v
            b = next(k for k, (lo, hi) in bins.items() if lo <= v < hi)
            name = e["method"] + ("" if e.get("delay_steps_mean") is None else " (latency)")
            t = table.setdefault(name, {}).setdefault(b, [0, 0])
            t[0] += int(e["strict_success"])
            t[1] += 1
        out["strict_success_by_clearance"] = {m: {b: f"{k}/{n}" for b, (k, n) in t.items()} for m, t in table.items()}
    out["per_seed"] = rows
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
