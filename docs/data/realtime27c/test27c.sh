#!/bin/bash
# issue #27's third test run (fresh seeds 100000-, each run once), after the exact filter projection and the
# real-time preset's min_delay = 2 (radp_bench.presets.radp_scene_realtime: x0 gradients, the state-predicting
# queue, plans held until 2 periods after their call; chosen on validation seeds 0-99).
# Usage, side by side: bash test27c.sh A D   (RA-DP: the fixed-delay sweep, then the headline at its measured d = D)
#                      bash test27c.sh B     (naive Guided-DP: the fixed-delay sweep)
#                      bash test27c.sh C D   (naive Guided-DP under its measured d = D, moving-v2 then scene-v2; every
#                                             d >= H = 16 gives a chunked method the same episode, RTC's included)
cd /tmp
export MUJOCO_GL=osmesa
R=/work/main/.venv/bin/radp
O=/work/main/docs/data/realtime27c
T="eval --preset scene-v2-realtime --seed 100000 --threads 1"
case "$1" in
A) for d in 0 1 2 4 8; do $R $T --methods radp --obstacles moving-v2 --episodes 100 --run.latency $d --out $O/test_sweep_radp_d$d.json > $O/test_sweep_radp_d$d.log 2>&1; done
   for o in moving-v2 scene-v2; do $R $T --methods radp --obstacles $o --episodes 200 --run.latency $2 --out $O/test_measured_radp_${o%-v2}.json > $O/test_measured_radp_${o%-v2}.log 2>&1; done ;;
B) for d in 0 1 2 4 8; do $R $T --methods guided-dp --obstacles moving-v2 --episodes 100 --run.latency $d --out $O/test_sweep_gdp_d$d.json > $O/test_sweep_gdp_d$d.log 2>&1; done ;;
C) for o in moving-v2 scene-v2; do $R $T --methods guided-dp --obstacles $o --episodes 200 --run.latency $2 --out $O/test_measured_gdp_${o%-v2}.json > $O/test_measured_gdp_${o%-v2}.log 2>&1; done ;;
esac
