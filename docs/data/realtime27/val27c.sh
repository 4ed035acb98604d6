#!/bin/bash
cd /tmp; export MUJOCO_GL=osmesa
R=/work/main/.venv/bin/radp; O=/work/main/docs/data/realtime27
V="eval --preset scene-v2 --obstacles moving-v2 --episodes 50 --seed 0 --threads 1 --methods radp --radp.realtime.predict-state --radp.realtime.loop-slew"
d=$1; shift
$R $V --run.latency $d $@ --out $O/val_radp_predict_slew_d$d.json > $O/val_radp_predict_slew_d$d.log 2>&1
