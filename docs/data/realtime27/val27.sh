#!/bin/bash
# validation of the delay candidates (issue #27): moving-v2, seeds 0-49, the published settings
cd /tmp
export MUJOCO_GL=osmesa
R=/work/main/.venv/bin/radp
O=/work/main/docs/data/realtime27
V="eval --preset scene-v2 --obstacles moving-v2 --episodes 50 --seed 0 --threads 1"
case "$1" in
A) for d in 1 2 4 8; do
     $R $V --methods radp --run.latency $d --out $O/val_radp_d$d.json > $O/val_radp_d$d.log 2>&1
     $R $V --methods radp --run.latency $d --radp.realtime.predict-state --out $O/val_radp_predict_d$d.json > $O/val_radp_predict_d$d.log 2>&1
   done ;;
B) for d in 1 2 4 8; do
     $R $V --methods radp --run.latency $d --radp.realtime.predict-state --radp.realtime.scene-lead --out $O/val_radp_predict_lead_d$d.json > $O/val_radp_predict_lead_d$d.log 2>&1
     $R $V --methods guided-dp --run.latency $d --out $O/val_gdp_d$d.json > $O/val_gdp_d$d.log 2>&1
   done ;;
esac
