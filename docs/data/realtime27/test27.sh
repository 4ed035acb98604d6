#!/bin/bash
# test runs of issue #27 (fresh seeds, each run once), the settings fixed on validation.
# The first run: seeds 80000-, RA-DP d = 2, Guided-DP 63 / 40, RTC 27 / 26 (the defaults below); the rerun after
# the damped filter projection: docs/data/realtime27b/test27b.sh (seeds 90000-, each method's delay measured then).
cd /tmp
export MUJOCO_GL=osmesa
R=/work/main/.venv/bin/radp
O=${O:-/work/main/docs/data/realtime27}
T="eval --preset scene-v2 --seed ${SEED:-80000} --threads 1"
P="--radp.realtime.predict-state ${RADP_EXTRA:-}"  # RADP_EXTRA: more RA-DP flags (the rerun: the x0 gradient)
case "$1" in
A) $R $T --methods radp --obstacles scene-v2 --episodes 200 --run.latency ${D_RADP:-2} $P --out $O/test_measured_radp_scene.json > $O/test_measured_radp_scene.log 2>&1
   $R $T --methods radp --obstacles moving-v2 --episodes 200 --run.latency ${D_RADP:-2} $P --out $O/test_measured_radp_moving.json > $O/test_measured_radp_moving.log 2>&1
   for d in 0 1 2; do $R $T --methods radp --obstacles moving-v2 --episodes 100 --run.latency $d $P --out $O/test_sweep_radp_d$d.json > $O/test_sweep_radp_d$d.log 2>&1; done
   for d in 4 8; do $R $T --methods radp --obstacles moving-v2 --episodes 100 --run.latency $d $P ${SUBSTEPS---radp.realtime.substeps} --out $O/test_sweep_radp_d$d.json > $O/test_sweep_radp_d$d.log 2>&1; done ;;
B) $R $T --methods guided-dp --obstacles scene-v2 --episodes 200 --run.latency ${D_GDP_SCENE:-63} --out $O/test_measured_gdp_scene.json > $O/test_measured_gdp_scene.log 2>&1
   $R $T --methods guided-dp --obstacles moving-v2 --episodes 200 --run.latency ${D_GDP_MOVING:-40} --out $O/test_measured_gdp_moving.json > $O/test_measured_gdp_moving.log 2>&1
   $R $T --methods guided-dp-rtc --obstacles scene-v2 --episodes 200 --run.latency ${D_RTC_SCENE:-27} --out $O/test_measured_rtc_scene.json > $O/test_measured_rtc_scene.log 2>&1
   $R $T --methods guided-dp-rtc --obstacles moving-v2 --episodes 200 --run.latency ${D_RTC_MOVING:-26} --out $O/test_measured_rtc_moving.json > $O/test_measured_rtc_moving.log 2>&1
   for d in 0 1 2 4 8; do $R $T --methods guided-dp --obstacles moving-v2 --episodes 100 --run.latency $d --out $O/test_sweep_gdp_d$d.json > $O/test_sweep_gdp_d$d.log 2>&1; done ;;
esac
