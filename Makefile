# simdrive: `make eval` and `make test` each do all set-up on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup system-deps test eval bench lint baselines results splits study collect train train-sensor clean

setup: $(STAMP)

# torch first, pinned: it takes the CPU wheel on these machines (an unpinned torch pulls a CUDA build).
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,ray]'
	cp simdrive-editable-first.pth "$$($(PY) -c 'import sysconfig; print(sysconfig.get_path("purelib"))')/"
	touch $(STAMP)

test: setup system-deps
	$(PY) -m pytest -q -n 2 --dist loadfile

# The cameras render through headless EGL on Mesa's software rasteriser (no GPU): Debian's packages where they are
# missing and apt can install them (sudo without a password, or root); otherwise a warning, and what needs the
# cameras says what to install.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q libEGL_mesa && command -v apt-get >/dev/null 2>&1; then \
		sudo=""; [ "$$(id -u)" = 0 ] || sudo="sudo -n"; \
		{ timeout 600 $$sudo apt-get update -qq && timeout 900 $$sudo apt-get install -y -qq --no-install-recommends \
			libegl1 libegl-mesa0 libgl1-mesa-dri; } || echo "EGL could not be installed: the cameras will not render"; \
	fi

# The main job: the two-stage EPDMS of the shipped DiffVLA, which drives from its cameras and LiDAR, on navtest-mini
# (runs/navtest-mini/diffvla).
eval: setup system-deps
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

BASELINE_AGENTS := constant_velocity human pdm_closed ego_mlp diffvla diffvla_gt

# After an intended change of scores: re-evaluate navtest-mini under both protocols and rewrite the committed
# baselines (a two-stage and a closed-loop-long row per agent).
baselines: setup
	for agent in $(BASELINE_AGENTS); do \
		$(VENV)/bin/simdrive eval --agent $$agent --split navtest-mini --workers 2 --out runs/baselines/$$agent || exit 1; \
		$(VENV)/bin/simdrive eval --agent $$agent --split navtest-mini --workers 2 --protocol closed-loop-long \
			--out runs/baselines/$$agent-closed-loop || exit 1; \
	done
	$(VENV)/bin/simdrive leaderboard $(foreach a,$(BASELINE_AGENTS),runs/baselines/$(a) runs/baselines/$(a)-closed-loop) \
		--allow-mixed --out tests/baselines/navtest-mini

# The curated test splits (docs/scenarios.md, "Curation"): screen the recipes' pools with the stage-one protocol
# (navlong: closed-loop-long) and rewrite the split files; navtest-mini is a subset of navtest. About an hour on 2 cores.
splits: setup
	for split in navtest navhard navtest-mini navholdout navlong navfresh navholdout-long; do \
		$(VENV)/bin/simdrive curate $$split --workers 2 --out scenarios/splits/$$split.toml || exit 1; \
	done

RESULT_AGENTS := $(BASELINE_AGENTS) diffvla_no_vlm diffvla_dense_only diffvla_sparse_only diffvla_oracle \
	diffvla_gt_no_vlm diffvla_gt_dense_only diffvla_gt_sparse_only diffvla_gt_no_decel diffvla_gt_oracle
# navtest, navhard: test splits; navlong: the closed-loop one; navfresh: fresh seeds for reporting a final model
# once (never for choosing anything). navholdout chose between DAgger rounds: a validation split, not reported here.
RESULT_SPLITS := navtest navhard navlong navfresh

# docs/results.md's runs: every agent on every result split under both protocols (runs/<split>/<agent> and
# runs/<split>-closed-loop/<agent>, resumable), the leaderboards (runs/leaderboard-<split>) and diffvla against
# pdm_closed and against diffvla_gt scene by scene under each protocol (runs/compare-<split>[-closed-loop],
# runs/compare-gt-<split>[-closed-loop]).
results: setup
	for split in $(RESULT_SPLITS); do \
		for agent in $(RESULT_AGENTS); do \
			$(VENV)/bin/simdrive eval --agent $$agent --split $$split --workers 2 --resume --out runs/$$split/$$agent \
				|| exit 1; \
			$(VENV)/bin/simdrive eval --agent $$agent --split $$split --workers 2 --resume --protocol closed-loop-long \
				--out runs/$$split-closed-loop/$$agent || exit 1; \
		done; \
		$(VENV)/bin/simdrive leaderboard $(foreach a,$(RESULT_AGENTS),runs/$$split/$(a) runs/$$split-closed-loop/$(a)) \
			--allow-mixed --out runs/leaderboard-$$split || exit 1; \
		$(VENV)/bin/simdrive leaderboard --compare runs/$$split/diffvla runs/$$split/pdm_closed \
			--out runs/compare-$$split || exit 1; \
		$(VENV)/bin/simdrive leaderboard --compare runs/$$split-closed-loop/diffvla runs/$$split-closed-loop/pdm_closed \
			--out runs/compare-$$split-closed-loop || exit 1; \
		$(VENV)/bin/simdrive leaderboard --compare runs/$$split/diffvla runs/$$split/diffvla_gt \
			--out runs/compare-gt-$$split || exit 1; \
		$(VENV)/bin/simdrive leaderboard --compare runs/$$split-closed-loop/diffvla runs/$$split-closed-loop/diffvla_gt \
			--out runs/compare-gt-$$split-closed-loop || exit 1; \
	done

# Pseudo-simulation against the closed loop (docs/evaluation.md, "The pseudo-vs-closed study"): every study agent
# under two-stage and closed-loop-long on navtest (resumable, runs/study/navtest), then the correlations.
study: setup
	$(VENV)/bin/simdrive study pseudo-vs-closed --split navtest --workers 2

# DiffVLA's training data: the human driver on navtrain every 0.5 s, and every 1.5 s a perturbed state labelled
# by PDM-Closed (git-ignored, 2.2 GB, ~13 min on 2 cores, 2026-12-24; 24 min on 2026-12-19).
DATA := data/navtrain
# The sensor DiffVLA's data: the same samples with their rendered front cameras and LiDAR too (git-ignored, 13.5 GB,
# ~22 min on 2 cores, 2026-12-24).
SENSOR_DATA := data/navtrain-sensors
collect: $(DATA)/meta.json $(SENSOR_DATA)/meta.json
$(DATA)/meta.json: | setup
	$(VENV)/bin/simdrive collect --split navtrain --out $(DATA) --workers 2
$(SENSOR_DATA)/meta.json: | setup
	$(VENV)/bin/simdrive collect --split navtrain --out $(SENSOR_DATA) --workers 2 --sensors

# Rebuild the shipped checkpoints (agents/diffvla/weights/, with their metadata JSON) from scratch: ego_mlp, DiffVLA on
# ground truth (diffvla_gt): its three stages (runs/train/diffvla-base.pt), then DAgger rounds on top (runs/train/dagger/: the model drives navtrain
# closed-loop-long, PDM-Closed labels the states it reaches, stage 3 on the aggregate; the round with the best
# closed-loop EPDMS on navholdout goes on), then rounds aimed at the families it fails (the best on navholdout and
# navholdout-long is shipped). About 110 min + 35 min a round on 2 cores; an interrupted `make train`
# goes on from its last finished epoch or round (docs/diffvla.md, "Training"; the shipped DiffVLA was made in steps).
TRAIN := runs/train
# the families where the first rounds' model scored below 0.9x PDM-Closed in the long loop on the validation splits
# navholdout and navholdout-long (docs/diffvla.md, "Aimed rounds")
AIMED_FAMILIES := exit exit_hard intersection_signalised_hard highway_slow_leader roundabout_entry roundabout \
	highway_stop_and_go intersection_unprotected
train: setup collect $(TRAIN)/diffvla-base.pt
	$(VENV)/bin/simdrive train ego_mlp --data $(DATA) --threads 2
	$(VENV)/bin/simdrive dagger --data $(DATA) --init $(TRAIN)/diffvla-base.pt --root $(TRAIN)/dagger --rounds 3 \
		--scenes 600 --extra-split navtrain-long --extra-scenes 150 --epochs 1 --out $(TRAIN)/dagger-best.pt
	$(VENV)/bin/simdrive dagger --data $(DATA) --init $(TRAIN)/dagger-best.pt --root $(TRAIN)/dagger-aimed --rounds 2 \
		--scenes 600 --extra-split navtrain-long --extra-scenes 150 --epochs 1 --validation navholdout navholdout-long \
		--families $(AIMED_FAMILIES) --prior $(TRAIN)/dagger/round[0-9]/ $(TRAIN)/dagger/round[0-9]-*/ --out agents/diffvla/weights/diffvla_gt.pt
	$(MAKE) train-sensor
$(TRAIN)/diffvla-base.pt: $(DATA)/meta.json | setup
	$(VENV)/bin/simdrive train diffvla_gt --data $(DATA) --threads 2 --out $@

# The sensor DiffVLA (diffvla) on top of the shipped ground-truth one (its planner's start): perception and VLM for an
# epoch, then everything together (stage1); then runs of one more epoch of everything, each going on from the one
# before (--proceed: a new warm-up and cosine schedule each), the last shipped. The shipped model was made so, its
# first run before the lane head existed (agents/diffvla/train_sensor.py, docs/diffvla.md "The sensor model").
# About 30 min, then 20-25 min a run, on 2 cores; each run resumes from its last saved step when interrupted and
# is skipped once made.
SENSOR_TRAIN := runs/train/sensor
SENSOR_ARGS := --data $(SENSOR_DATA) --init agents/diffvla/weights/diffvla_gt.pt --threads 2
SENSOR_RUNS := 2 3 4
train-sensor: setup $(SENSOR_DATA)/meta.json
	test -f $(SENSOR_TRAIN)/stage1.pt || $(VENV)/bin/simdrive train diffvla $(SENSOR_ARGS) \
		--perception-epochs 1 --joint-epochs 1 --out $(SENSOR_TRAIN)/stage1.pt
	for k in $(SENSOR_RUNS); do \
		test -f $(SENSOR_TRAIN)/stage$$k.pt || $(VENV)/bin/simdrive train diffvla $(SENSOR_ARGS) --perception-epochs 0 \
			--joint-epochs 1 --proceed $(SENSOR_TRAIN)/stage$$((k - 1)).pt --out $(SENSOR_TRAIN)/stage$$k.pt || exit 1; \
	done
	last=$(SENSOR_TRAIN)/stage$(lastword $(SENSOR_RUNS)); cp $$last.pt agents/diffvla/weights/diffvla.pt && \
		cp $$last.json agents/diffvla/weights/diffvla.json

lint: setup
	$(VENV)/bin/ruff check simdrive agents metrics scenarios tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
