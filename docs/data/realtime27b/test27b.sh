#!/bin/bash
# issue #27's test runs again, after the safety filter's projection was damped: fresh seeds 90000-, each run once,
# each method at the delay measured on 2026-12-20 (measured_latency.json here: RA-DP 22-33 ms, d = 3 in most
# rounds; Guided-DP d = 34-35; RTC d = 29-30). Usage: bash test27b.sh A (RA-DP) and bash test27b.sh B (baselines).
SEED=90000 O=/work/main/docs/data/realtime27b D_RADP=3 D_GDP_SCENE=35 D_GDP_MOVING=35 D_RTC_SCENE=29 D_RTC_MOVING=30 \
    exec bash /work/main/docs/data/realtime27/test27.sh "$@"
