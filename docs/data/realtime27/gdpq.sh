#!/bin/bash
cd /tmp; export MUJOCO_GL=osmesa
R=/work/main/.venv/bin/radp; O=/work/main/docs/data/realtime27
T="eval --preset scene-v2 --seed 80000 --threads 1"
[ -n "$WAITPID" ] && while kill -0 $WAITPID 2>/dev/null; do sleep 2; done
for d in $@; do $R $T --methods guided-dp --obstacles moving-v2 --episodes 100 --run.latency $d --out $O/test_sweep_gdp_d$d.json > $O/test_sweep_gdp_d$d.log 2>&1; done
