# The two commands a newcomer needs: `make demo` and `make test`. Both create (or refresh, when
# pyproject.toml changes) a local virtual environment in .venv and install the project into it.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install demo demo-tower grasp-demo test slow bench experiments experiments-full lint schemas clean

$(STAMP): pyproject.toml input_station/console/package-lock.json $(wildcard scripts/*.sh)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,ray,experiments]'
	@bash scripts/ensure-render-libs.sh
	@bash scripts/ensure-chromium.sh
	@bash scripts/ensure-three.sh
	@bash scripts/ensure-iproute2.sh
	@bash scripts/ensure-test-tools.sh
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/mmt-scenario run moon --object box --shift 0.10 0.05 --uncertainty 0.04 --seed 2 \
		--report out/moon-report.json

# The paper's tower over the same link: the base cube moved 10 cm and every body seen 2 cm off; the avatar
# learns the places the evidence of a failed one shows it would miss, and builds the tower step by step.
demo-tower: $(STAMP)
	$(VENV)/bin/mmt-scenario run moon --task tower --shift 0.10 0.0 --uncertainty 0.02 --seed 2 \
		--report out/moon-tower-report.json

grasp-demo: $(STAMP)
	MUJOCO_GL=egl $(PY) -m avatar_station.demo --object box --shift 0.08 0.05 --render out/demo.png

# The suite ends with a skip summary (tests/conftest.py); under CI=true every skip outside its allow-list fails.
# Two workers, one test file each at a time: many tests wait on delayed links rather than compute, so on two
# cores this is shorter than one process (measured here under a shared load average of 8-12: 21 min, one process 25).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(PY) -m pytest -n 2 --dist loadfile

slow: $(STAMP)
	$(PY) -m pytest -m slow

bench: $(STAMP)
	$(PY) -m pip install -q -e '.[test,bench]'
	$(PY) bench/dmp.py
	$(PY) bench/sim.py
	$(PY) bench/adapt.py
	$(PY) bench/farm.py
	$(PY) bench/netem.py
	$(PY) bench/haptics.py
	$(PY) bench/upload.py

# A reduced sweep of the paper's experiments (under 20 minutes on 2 cores); experiments-full runs the whole one.
experiments: $(STAMP)
	MUJOCO_GL=egl $(VENV)/bin/mmt-experiment all --reduced --render --out docs/results

experiments-full: $(STAMP)
	MUJOCO_GL=egl $(VENV)/bin/mmt-experiment all --render --out out/experiments-full

# The wire contract's machine-readable files (docs/wire.md#schemas), generated from common.messages;
# tests/test_wire_schema.py fails when the committed ones are stale.
schemas: $(STAMP)
	$(PY) -m common.wire_schema schemas

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
