#!/bin/bash
# issue #27's test runs again, after the safety filter's projection was damped: fresh seeds 90000-, each run once,
# each method at the delay measured on 2026-12-20 evening (measured_latency*.json here). RA-DP runs its real-time
# setting (radp_bench.presets.radp_scene_realtime: x0 gradients + the state-predicting queue, no substeps), chosen on
# validation seeds 0-99 / 0-49: its measured delay is d = 2 (19-22 ms; the network gradient's 31-35 ms, d = 3).
# Guided-DP and RTC: d = 34-35 and 29-33 (every d >= 16 gives a chunked method the same episode).
# Usage: bash test27b.sh A (RA-DP) and bash test27b.sh B (the baselines), side by side.
SEED=90000 O=/work/main/docs/data/realtime27b D_RADP=2 RADP_EXTRA="--radp.sampler.gradient x0" SUBSTEPS="" \
    D_GDP_SCENE=35 D_GDP_MOVING=35 D_RTC_SCENE=29 D_RTC_MOVING=30 exec bash /work/main/docs/data/realtime27/test27.sh "$@"
