# simdrive: `make eval` and `make test` each do all set-up on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test eval bench lint baselines results splits study collect train clean

setup: $(STAMP)

# torch first, pinned: it takes the CPU wheel on these machines (an unpinned torch pulls a CUDA build).
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,ray]'
	cp simdrive-editable-first.pth "$$($(PY) -c 'import sysconfig; print(sysconfig.get_path("purelib"))')/"
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile

# The main job: the two-stage EPDMS of the shipped DiffVLA checkpoint on navtest-mini (runs/navtest-mini/diffvla).
eval: setup
	$(VENV)/bin/simdrive eval --agent diffvla --split navtest-mini --workers 2

bench: setup
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_metrics.py
	$(PY) benchmarks/bench_scoring.py
	$(VENV)/bin/simdrive bench traffic --vehicles 10 25 50 100 200
	$(PY) benchmarks/bench_eval.py
	$(PY) benchmarks/bench_frames.py
	$(PY) benchmarks/bench_ray.py
	$(PY) benchmarks/bench_diffvla.py
	$(PY) benchmarks/bench_sensors.py

BASELINE_AGENTS := constant_velocity human pdm_closed ego_mlp diffvla

# After an intended change of scores: re-evaluate navtest-mini and rewrite the committed baselines.
baselines: setup
	for agent in $(BASELINE_AGENTS); do \
		$(VENV)/bin/simdrive eval --agent $$agent --split navtest-mini --workers 2 --out runs/baselines/$$agent || exit 1; \
	done
	$(VENV)/bin/simdrive leaderboard $(addprefix runs/baselines/,$(BASELINE_AGENTS)) --out tests/baselines/navtest-mini

# The curated test splits (docs/scenarios.md, "Curation"): screen the recipes' pools with the stage-one protocol
# and rewrite the split files; navtest-mini is a subset of navtest. About 45 min on 2 cores.
splits: setup
	for split in navtest navhard navtest-mini navholdout; do \
		$(VENV)/bin/simdrive curate $$split --workers 2 --out scenarios/splits/$$split.toml || exit 1; \
	done

RESULT_AGENTS := $(BASELINE_AGENTS) diffvla_no_vlm diffvla_dense_only diffvla_sparse_only diffvla_no_decel diffvla_oracle

# docs/results.md's runs: every agent on navtest and navhard (runs/<split>/<agent>), then the leaderboards.
results: setup
	for split in navtest navhard; do \
		for agent in $(RESULT_AGENTS); do \
			$(VENV)/bin/simdrive eval --agent $$agent --split $$split --workers 2 --resume || exit 1; \
		done; \
		$(VENV)/bin/simdrive leaderboard $(addprefix runs/$$split/,$(RESULT_AGENTS)) --out runs/leaderboard-$$split; \
	done

# Pseudo-simulation against the closed loop (docs/evaluation.md, "The pseudo-vs-closed study"): every study agent
# under two-stage and closed-loop-long on navtest (resumable, runs/study/navtest), then the correlations.
study: setup
	$(VENV)/bin/simdrive study pseudo-vs-closed --split navtest --workers 2

# DiffVLA's training data: the human driver on navtrain every 0.5 s, and every 1.5 s a perturbed state labelled
# by PDM-Closed (git-ignored, 2.2 GB, ~24 min on 2 cores).
DATA := data/navtrain
collect: $(DATA)/meta.json
$(DATA)/meta.json: | setup
	$(VENV)/bin/simdrive collect --split navtrain --out $(DATA) --workers 2

# Rebuild the shipped checkpoints (agents/diffvla/weights/, with their metadata JSON) from scratch: about 110 min
# on 2 cores (the shipped DiffVLA was made in steps, docs/diffvla.md, "Training").
train: setup collect
	$(VENV)/bin/simdrive train ego_mlp --data $(DATA) --threads 2
	$(VENV)/bin/simdrive train diffvla --data $(DATA) --threads 2

lint: setup
	$(VENV)/bin/ruff check simdrive agents metrics scenarios tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
