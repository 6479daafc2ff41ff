# Two commands do everything on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat requirements.txt | cksum | cut -d' ' -f1)

CURVE_EPOCHS := [4,8,16,32,48]

.PHONY: setup demo extras curves test test-all test-slurm lint format bench clean

$(STAMP): requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -r requirements.txt
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(PY) demo.py

# Tests in TEST_WORKERS processes (pytest-xdist), a test file per worker at a time: most of
# the suite's time is single-threaded (interpreter start-ups of the CLIs, numba's first compile).
TEST_WORKERS ?= 2
test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test-all: setup
	$(PY) -m pytest -q -m "" -n $(TEST_WORKERS) --dist loadfile

# The optional SLURM launcher, exercised through submitit's local executor.
test-slurm: setup
	$(PY) -m pip install -q -r requirements-slurm.txt
	$(PY) -m pytest -q -m "" tests/test_train.py -k submitit

# Each family's learning curve on the demo world (one member per training length, as the
# demo trains it): what the demo's epochs were chosen from.
curves: setup
	for model in lapred pgp laformer; do \
	  $(PY) -m experiments.learning_curve model=$$model epochs='$(CURVE_EPOCHS)' || exit 1; \
	done

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The experiments outside the demo's time budget, on the demo's members (after make demo):
# the devkit's baselines and the world's statistics, Algorithm 1's sensitivity grid, the map-aware risk, MBRM as PGP's aggregator,
# the selector benchmark on prediction files (predict.py's for three ensembles, k = 10 each,
# and the devkit's own constant-velocity file), and the
# lane-path decoder ablation (its own world copy and 2 seeds a family under artifacts/path).
SELECTOR_POOL := [predictions/val/3x_pgp.json,predictions/val/3x_lapred.json,predictions/val/3x_laformer.json,devkit/val/cv_preds.json]
extras: demo curves
	$(PY) -m data.synthetic.devkit_baselines --dataroot artifacts/worlds/demo-seed0
	$(PY) -m data.synthetic.stats --dataroot artifacts/worlds/demo-seed0 --out artifacts/results/world_stats/results.json
	$(PY) evaluate.py experiment=paper_sensitivity force=true
	$(PY) evaluate.py experiment=map_risk force=true
	$(PY) evaluate.py experiment=pgp_aggregator force=true
	mkdir -p artifacts/devkit/val
	$(PY) -m nuscenes.eval.prediction.baseline_model_inference --version v1.0-trainval --data_root artifacts/worlds/demo-seed0 --split_name val --output_dir artifacts/devkit/val
	for ensemble in 3x_pgp 3x_lapred 3x_laformer; do \
	  $(PY) predict.py ensemble=$$ensemble k=10 split=val out=artifacts/predictions/val/$$ensemble.json force=true || exit 1; \
	done
	$(PY) evaluate.py experiment=selectors pool='$(SELECTOR_POOL)' split=val force=true
	$(PY) demo.py --decoder path --root artifacts/path --seeds 2 --members-only

bench: setup
	$(PY) bench/run.py

clean:
	rm -rf artifacts
