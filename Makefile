# simdrive: `make eval` and `make test` each do all set-up on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test eval bench lint clean

setup: $(STAMP)

# torch first, pinned: it takes the CPU wheel on these machines (an unpinned torch pulls a CUDA build).
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,ray]'
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile

# Until the EPDMS runner lands: closed-loop drives of navtest-mini by the reference agents (CSV in runs/eval).
eval: setup
	$(VENV)/bin/simdrive sim --split navtest-mini --agent human --out runs/eval
	$(VENV)/bin/simdrive sim --split navtest-mini --agent constant_velocity --out runs/eval

bench: setup
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_metrics.py

lint: setup
	$(VENV)/bin/ruff check simdrive agents metrics scenarios tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
