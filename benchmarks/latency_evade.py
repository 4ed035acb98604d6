"""Rerun a subset of the delay sweep with the ``evade_steps`` metric (docs/notebook.md, issue #12).

The same points as ``latency_sweep.py --parts delay`` (moving scenes, test seeds 10000-10099, each method's
documented settings), for d in {0, 2, 8}; JSONs in ``docs/data/realtime/evade`` (skipped when present). ``--half``
0 / 1 runs every other point, for two processes side by side with one thread each.

Usage::

    python benchmarks/latency_evade.py --half 0 & python benchmarks/latency_evade.py --half 1
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from latency_sweep import COMMON, SETTINGS, _run

from radp_bench.evaluate import Method

POINTS = [(m, d) for d in (0, 2, 8) for m in (Method.RADP, Method.GUIDED_DP, Method.GUIDED_DP_RTC)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/data/realtime/evade"))
    ap.add_argument("--half", type=int, choices=[0, 1], default=None)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    SETTINGS[Method.GUIDED_DP_RTC] = dict(eta_dp=1.0)  # tuned on validation (docs/data/realtime/tune_rtc_d8.json)
    for i, (m, d) in enumerate(POINTS):
        if a.half is None or i % 2 == a.half:
            _run(a.out, f"delay_{m.value}_d{d}", methods=(m,), obstacles=("moving",), episodes=100, seed=10000,
                 latency=str(d), **COMMON, **SETTINGS[m])


if __name__ == "__main__":
    main()
