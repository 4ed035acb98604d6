PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test lint bench clean

$(STAMP): pyproject.toml
	# MuJoCo offscreen rendering on a CPU needs OSMesa (Debian's libosmesa6)
	ls /usr/lib/*/libOSMesa.so.8 >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq libosmesa6) \
		|| echo "warning: could not install libosmesa6; rendering tests will fail"
	# QueueSampler(compile=True) (torch.compile, inductor) builds C++ kernels: it needs a C++ compiler
	command -v g++ >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq g++) \
		|| echo "warning: could not install g++; the compiled-tick test will fail"
	test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	# torch first, pinned, so pip takes the CPU wheel on disk instead of a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-osmesa} $(BIN)/python examples/waypoint_reach.py

test: $(STAMP)
	$(BIN)/ruff check .
	MUJOCO_GL=$${MUJOCO_GL:-osmesa} $(BIN)/python -m pytest -q --durations=10

bench: $(STAMP)
	$(BIN)/python benchmarks/replan_rate.py --json out.json

clean:
	rm -rf $(VENV) build *.egg-info
