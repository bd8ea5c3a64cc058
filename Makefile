# One-command set-up: every target creates .venv and installs on first use.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
DEMO_OUT ?= demo_out

.PHONY: demo test lint format bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[train,dev]"
	touch $(STAMP)

demo: $(STAMP)  ## everything end to end on the embedded procedural world
	$(VENV)/bin/geonav demo --out $(DEMO_OUT)

test: $(STAMP)  ## the test suite (CPU only; one worker per core, a module per worker)
	$(PY) -m pytest -q -n auto --dist loadscope

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(STAMP)  ## benchmarks; each prints JSON
	$(PY) bench/render.py
	$(PY) bench/flight_io.py
	$(PY) bench/sim_imu.py
	$(PY) bench/localizer.py
	$(PY) bench/backend.py
	$(PY) bench/kitti.py
	$(PY) bench/nav.py
	$(PY) bench/long_run.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .ruff_cache .mypy_cache
