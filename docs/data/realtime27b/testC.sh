#!/bin/bash
# (run on 2026-12-20: C2 waited for the Guided-DP scene-v2 run of test27b.sh B, pid 8040, then B was stopped)
# the rest of test27b.sh B, reordered to fit the session: the fixed-delay sweep of naive Guided-DP first (job C1),
# then (job C2, after the Guided-DP scene-v2 run at its measured delay) the other measured-delay baselines
cd /tmp
export MUJOCO_GL=osmesa
R=/work/main/.venv/bin/radp
O=/work/main/docs/data/realtime27b
T="eval --preset scene-v2 --seed 90000 --threads 1"
case "$1" in
C1) for d in 0 1 2 4 8; do $R $T --methods guided-dp --obstacles moving-v2 --episodes 100 --run.latency $d --out $O/test_sweep_gdp_d$d.json > $O/test_sweep_gdp_d$d.log 2>&1; done ;;
C2) while kill -0 8040 2>/dev/null; do sleep 10; done
    $R $T --methods guided-dp --obstacles moving-v2 --episodes 200 --run.latency 35 --out $O/test_measured_gdp_moving.json > $O/test_measured_gdp_moving.log 2>&1
    $R $T --methods guided-dp-rtc --obstacles moving-v2 --episodes 200 --run.latency 30 --out $O/test_measured_rtc_moving.json > $O/test_measured_rtc_moving.log 2>&1
    $R $T --methods guided-dp-rtc --obstacles scene-v2 --episodes 200 --run.latency 29 --out $O/test_measured_rtc_scene.json > $O/test_measured_rtc_scene.log 2>&1 ;;
esac
