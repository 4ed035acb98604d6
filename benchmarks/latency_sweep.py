"""The real-time experiments of docs/results.md: strict success under inference delay (issue #12).

Every point is one ``radp eval`` (:func:`radp_bench.evaluate.run_eval`) on the reach task with ``--latency d``:
each policy call takes d control periods while the world runs on (:mod:`radp_core.realtime`). A point whose JSON
already exists is skipped, so the schedule can be rerun after an interruption; ``--plot`` draws the figures from
the JSONs.

1. ``tune``: eta of RTC-Guided-DP on validation seeds 0..49 of ``moving`` scenes at d = 8 (strict success).
2. ``delay``: d in {0, 1, 2, 4, 8, 16} x {RA-DP, Guided-DP (naive asynchronous), RTC-Guided-DP} on ``moving``
   scenes (crossing, oncoming and intruding spheres), test seeds 10000..10099; plus unguided RA-DP at d = 0.
3. ``speed``: an oncoming sphere at 0.1 / 0.3 / 0.5 m/s, each method at the delay its batch-1 call measured on
   this CPU (``--measured-radp``, ``--measured-dp``: from ``benchmarks/guided_tick.py``).

Usage::

    python benchmarks/latency_sweep.py --out docs/data/realtime --threads 2 --measured-radp 2 --measured-dp 18
    python benchmarks/latency_sweep.py --out docs/data/realtime --plot
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from radp_bench.evaluate import EvalConfig, Method, MethodConfig, RunConfig, run_eval
from radp_bench.guides import GuideSpec
from radp_bench.tuning import TuneConfig
from radp_core import SamplerConfig
from radp_guide import ArmConfig, AvoidConfig, GuidanceStepConfig

DELAYS = (0, 1, 2, 4, 8, 16)
SPEEDS = (0.1, 0.3, 0.5)
#: the guide of these runs (docs/results.md "Real time": the older guide, point + sight + arm, no filter or lanes)
GUIDE = GuideSpec(avoid=AvoidConfig(arm=ArmConfig(weight=3.0)))


def _setting(eta: float, max_action_change: float | None = None) -> MethodConfig:
    return MethodConfig(guide=GUIDE, sampler=SamplerConfig(step=GuidanceStepConfig(eta=eta),
                                                           max_action_change=max_action_change))


#: each method's documented settings (issue #10 test protocol); the DP setting also for RTC unless tuned
SETTINGS = {Method.RADP: dict(radp=_setting(0.5, 0.02)), Method.GUIDED_DP: dict(dp=_setting(1.0)),
            Method.GUIDED_DP_RTC: dict(dp=_setting(1.0)), Method.RADP_UNGUIDED: dict()}


def _meta(d: dict) -> tuple[str, float]:
    """(latency, obstacle speed) of a result JSON (the nested config, or the flat keys of older files)."""
    run = d.get("config", {}).get("run", {})
    return str(run.get("latency", d.get("latency"))), float(run.get("obstacle_speed", d.get("obstacle_speed", 0.3)))


def _run(out: Path, name: str, latency: int, obstacle_speed: float = 0.3, **kw) -> dict:
    path = out / f"{name}.json"
    if path.exists():
        print(f"[skip] {path} exists", flush=True)
        return json.loads(path.read_text())
    print(f"[run] {name}", flush=True)
    run_eval(EvalConfig(out=path, run=RunConfig(latency=latency, obstacle_speed=obstacle_speed), **kw),
             progress=False)
    return json.loads(path.read_text())


def schedule(out: Path, measured: dict[Method, int], parts: tuple[str, ...] = ("tune", "delay", "speed")) -> None:
    tuned = _run(out, "tune_rtc_d8", 8, methods=(Method.GUIDED_DP_RTC,), obstacles=("moving",), episodes=1,
                 seed=10000, tune=TuneConfig(etas=(0.5, 1.0, 2.0), obstacles=("moving",), val_episodes=50),
                 **SETTINGS[Method.GUIDED_DP_RTC])
    chosen = tuned["settings"]["guided-dp-rtc"]
    rtc_eta = chosen["eta"] if "eta" in chosen else chosen["sampler"]["step"]["eta"]
    rtc = SETTINGS[Method.GUIDED_DP_RTC]["dp"]
    SETTINGS[Method.GUIDED_DP_RTC] = dict(dp=replace(rtc, sampler=replace(rtc.sampler, step=GuidanceStepConfig(
        eta=rtc_eta))))
    if "delay" in parts:
        _delays(out)
    if "speed" in parts:
        _speeds(out, measured)


def _delays(out: Path) -> None:
    _run(out, "unguided_d0", 0, methods=(Method.RADP_UNGUIDED,), obstacles=("moving",), episodes=100, seed=10000)
    for d in DELAYS:
        for m in (Method.RADP, Method.GUIDED_DP, Method.GUIDED_DP_RTC):
            _run(out, f"delay_{m.value}_d{d}", d, methods=(m,), obstacles=("moving",), episodes=100, seed=10000,
                 **SETTINGS[m])


def _speeds(out: Path, measured: dict[Method, int]) -> None:
    for v in SPEEDS:
        for m in (Method.RADP, Method.GUIDED_DP, Method.GUIDED_DP_RTC):
            _run(out, f"speed_{m.value}_v{v}", measured[m], v, methods=(m,), obstacles=("oncoming",), episodes=100,
                 seed=10000, **SETTINGS[m])


def _points(out: Path, prefix: str, kind: str) -> dict[tuple[str, str], list[tuple[float, ...]]]:
    """{(method, latency): [(x, strict, lo, hi), ...]} from the JSONs named ``prefix_*`` (x: d or speed)."""
    series: dict[tuple[str, str], list[tuple[float, ...]]] = {}
    for p in sorted(out.glob(f"{prefix}_*.json")):
        d = json.loads(p.read_text())
        for key, r in d["results"].items():
            m, k = key.split("/")
            if k != kind:
                continue
            latency, speed = _meta(d)
            x = float(latency) if prefix == "delay" else speed
            lat = "" if prefix == "delay" else latency
            series.setdefault((m, lat), []).append((x, r["strict_success"], *r["strict_success_ci95"]))
    return {k: sorted(v) for k, v in series.items()}


def plot(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"radp": "RA-DP", "guided-dp": "Guided-DP (naive async)", "guided-dp-rtc": "Guided-DP + RTC"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for prefix, kind, ax, xlabel in (
            ("delay", "moving", axes[0], "inference delay d (control steps of 12.5 ms)"),
            ("speed", "oncoming", axes[1], "oncoming sphere speed (m/s)")):
        for (m, lat), pts in _points(out, prefix, kind).items():
            x, y, lo, hi = zip(*pts, strict=True)
            label = labels.get(m, m) + (f", d = {lat}" if lat else "")
            ax.errorbar(x, [100 * v for v in y], yerr=[[100 * (a - b) for a, b in zip(y, lo, strict=True)],
                                                      [100 * (b - a) for a, b in zip(y, hi, strict=True)]],
                        marker="o", capsize=3, label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("strict success (%), 95 % Wilson")
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_xscale("symlog", linthresh=1)
    axes[0].set_xticks(DELAYS, [str(d) for d in DELAYS])
    axes[0].set_title("moving scenes, fixed delay (100 test seeds per point)")
    axes[1].set_title("one oncoming sphere, latencies measured on this CPU")
    fig.tight_layout()
    Path("docs/img").mkdir(parents=True, exist_ok=True)
    fig.savefig("docs/img/latency_sweep.png", dpi=110)
    print("wrote docs/img/latency_sweep.png")


def table(out: Path) -> None:
    """Print the markdown tables of docs/results.md from the JSONs."""
    labels = {"radp": "RA-DP", "guided-dp": "Guided-DP (naive)", "guided-dp-rtc": "Guided-DP + RTC",
              "radp-unguided": "RA-DP unguided"}
    print("| method | obstacle | d (steps) | speed (m/s) | strict success | 95 % CI | tcp coll. | arm coll. | missed | "
          "success (tcp) | max jump at plan switch (m) | reaction (steps) | jerk x expert |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    for p in sorted(out.glob("*.json")):
        if not p.stem.startswith(("delay_", "speed_", "unguided_")):
            continue
        d = json.loads(p.read_text())
        for key, r in d["results"].items():
            latency, speed = _meta(d)
            rows.append((p.stem.split("_")[0], key, float(latency), speed, latency, r))
    order = ["radp", "guided-dp", "guided-dp-rtc", "radp-unguided"]
    rows.sort(key=lambda x: (x[0] != "unguided", x[0], order.index(x[1].split("/")[0]), x[2], x[3]))
    for _, key, _, speed, latency, r in rows:
        m, kind = key.split("/")
        lo, hi = r["strict_success_ci95"]
        jump, react = r.get("max_boundary_jump_m", float("nan")), r.get("reaction_steps_mean", float("nan"))
        speed = speed if kind != "moving" else "0.2-0.6"
        print(f"| {labels.get(m, m)} | {kind} | {latency} | {speed} "
              f"| {100 * r['strict_success']:.0f} % | {100 * lo:.0f}-{100 * hi:.0f} | "
              f"{100 * r['strict_tcp_collision']:.0f} % | {100 * r['strict_arm_collision']:.0f} % | "
              f"{100 * r['strict_goal_missed']:.0f} % | {100 * r['success']:.0f} % | {jump:.3f} | {react:.1f} | "
              f"{r['jerk_ratio_to_expert']:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/data/realtime"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--measured-radp", type=int, default=2, help="control steps of RA-DP's batch-1 guided tick")
    ap.add_argument("--measured-dp", type=int, default=18, help="control steps of Guided-DP's batch-1 replan")
    ap.add_argument("--plot", action="store_true", help="only draw docs/img/latency_sweep.png from the JSONs")
    ap.add_argument("--table", action="store_true", help="only print the markdown table of the JSONs")
    ap.add_argument("--parts", nargs="+", default=["tune", "delay", "speed"], choices=["tune", "delay", "speed"],
                    help="which parts to run (the tuning always runs first or is read from its JSON)")
    a = ap.parse_args()
    if a.table:
        table(a.out)
        return
    if a.plot:
        plot(a.out)
        return
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    schedule(a.out, {Method.RADP: a.measured_radp, Method.GUIDED_DP: a.measured_dp,
                     Method.GUIDED_DP_RTC: a.measured_dp}, tuple(a.parts))
    plot(a.out)


if __name__ == "__main__":
    main()
