#!/usr/bin/env bash
# Install LeRobot 0.4.4 (the newest release served here) in its own virtual environment, for
# benchmarks/vs_lerobot.py. Not a project dependency: radp never imports it.
#
#   bash benchmarks/lerobot_venv.sh [VENV]        # default .venv-lerobot
#
# lerobot 0.4.4 pins torch < 2.11, so this venv gets torch 2.9.1 and torchvision 0.24.1 from PyPI (a CUDA build of
# several GB that runs on the CPU here); radp's own venv keeps its torch. Expect ~7 GB on disk.
set -euo pipefail
VENV="${1:-.venv-lerobot}"
PY="${PYTHON:-python3}"
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
"$VENV/bin/pip" install -q "torch==2.9.1" "torchvision==0.24.1"
"$VENV/bin/pip" install -q "lerobot==0.4.4" "torch==2.9.1" "torchvision==0.24.1"
"$VENV/bin/python" -c "import lerobot, torch; from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy; print('lerobot', lerobot.__version__, 'torch', torch.__version__)"
