# Kraken toolkit: user-facing targets.
#
#   make preprocess   generate a small synthetic WOMD sample and run the main job on it (`kraken preprocess`)
#   make test         run the lint and type gate, then the test suites, each in its own environment
#   make lint         ruff check, ruff format --check and mypy (settings in pyproject.toml)
#   make golden       regenerate the golden outputs in tests/expect/ (after a meant change of output), then check them
#   make setup        build (or refresh) both environments (and install Chromium for the browser tests); a no-op when they are current
#   make lock         re-resolve requirements/*.in into the exact pins in requirements/*.txt
#   make clean        remove generated data and build outputs (keeps the environments)
#   make distclean    clean, and remove the environments too
#
# Two environments, because the ETL side (waymo-open-dataset -> tensorflow 2.13, numpy 1.23)
# and the training side (torch, numpy 2.x) cannot share one; see README.md.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help

PYTHON ?= python3

VENV_ETL   := .venv-etl
VENV_TRAIN := .venv-train

# TensorFlow must never grab a GPU in ETL: it maps all GPU memory at import, which would starve
# a training job on the same host, and nothing in ETL needs a GPU. An empty
# CUDA_VISIBLE_DEVICES hides every device from TF (and from anything else in the process).
ETL_PY   := CUDA_VISIBLE_DEVICES= $(VENV_ETL)/bin/python
TRAIN_PY := $(VENV_TRAIN)/bin/python

# preprocess: with no INPUT, a synthetic sample (SYNTH_FILES x SYNTH_SCENES scenes, seed 0) plus the
# real WOMD scenario where it exists, through the Beam pipeline on the local FnApiRunner with
# WORKERS processes. INPUT takes one or more globs (space-separated); OUTPUT, RUNNER, WORKERS
# and PREPROCESS_ARGS (e.g. "--formats wds --scenes-per-shard 64") override the rest; FEATURIZE
# names the featurizer config (configs/featurize/*.toml: raster size, resolution, rotation,
# history; e.g. FEATURIZE=configs/featurize/200px.toml OUTPUT=data/shards-200px). A rerun
# into the same OUTPUT resumes and skips finished shards. RUNNER=FnApiRunner, not DirectRunner:
# DirectRunner would first try to download the Prism runner (no network here) before falling
# back to the same FnApiRunner.
SAMPLE       ?= data/sample
SYNTH_FILES  ?= 4
SYNTH_SCENES ?= 25
# One real WOMD scenario, licensed and never committed; used only where it exists. Its path is
# KRAKEN_WOMD_RECORD where set; the default here and in tests/conftest.py is the only place it
# is written down (the tests get it from the variable, exported below).
WOMD_FIXTURE ?= $(or $(KRAKEN_WOMD_RECORD),$(dir $(CURDIR))shared/womd/motion_data_one_scenario.tfrecord)
export KRAKEN_WOMD_RECORD := $(abspath $(WOMD_FIXTURE))
SYNTH_GLOB   := $(SAMPLE)/training.tfrecord-*-of-$(shell printf %05d $(SYNTH_FILES))
INPUT        ?= $(SYNTH_GLOB) $(wildcard $(WOMD_FIXTURE))
OUTPUT       ?= data/shards
RUNNER       ?= FnApiRunner
WORKERS      ?= 2
# Small shards for the small sample, so that both workers write some.
SCENES_PER_SHARD ?= 32
PREPROCESS_ARGS ?=
FEATURIZE ?= configs/featurize/default.toml

# Each environment has two stamps, so that a change to pyproject.toml reinstalls only the
# project (seconds) while a change to a lock file rebuilds the environment from scratch (minutes).
#   .deps.stamp     the venv holds exactly requirements/<env>.txt
#   .kraken.stamp   the project is installed in it, editable
# The project stamp also depends on the top-level package __init__ files, because a new
# top-level package (say pipelines/) is only importable after an editable reinstall.
PROJECT_FILES := pyproject.toml $(wildcard */__init__.py)

.PHONY: help setup setup-etl setup-train setup-browser lint test test-etl test-train golden preprocess lock lock-etl lock-train clean distclean

help:
	@sed -n 's/^#   make /  make /p' $(firstword $(MAKEFILE_LIST))

setup: setup-etl setup-train setup-browser
setup-etl: $(VENV_ETL)/.kraken.stamp
setup-train: $(VENV_TRAIN)/.kraken.stamp

# The browser tests of `kraken inspect serve` (train suite) drive Debian's Chromium through its
# chromedriver: system packages, installed here when missing (apt-get as root, else sudo). No
# browser is downloaded at test time.
BROWSER_PACKAGES := chromium chromium-driver
setup-browser:
	@if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then sudo=; elif command -v sudo >/dev/null; then sudo=sudo; else \
	  echo "setup-browser: install the Debian packages $(BROWSER_PACKAGES) (needs root)" >&2; exit 1; fi; \
	echo "setup-browser: apt-get install $(BROWSER_PACKAGES)"; \
	$$sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$sudo apt-get install -y -qq $(BROWSER_PACKAGES) >/dev/null

# $(1): venv dir, $(2): lock file. A lock file lists the whole environment (pip, setuptools
# included), so it is installed with --no-deps: exactly those versions, nothing resolved
# again. `pip check` then proves it consistent, except for the lines of
# requirements/<env>-known-conflicts.txt (why each one is accepted: requirements/<env>-override.in).
define venv_rules
$(1)/.deps.stamp: $(2) $(wildcard $(2:.txt=-known-conflicts.txt))
	rm -rf $(1)
	$(PYTHON) -m venv $(1)
	$(1)/bin/python -m pip install --quiet --no-deps -r $(2)
	@out=$$$$($(1)/bin/python -m pip check 2>&1) && echo "$$$$out" || { \
	  known=$(2:.txt=-known-conflicts.txt); \
	  unknown=$$$$(echo "$$$$out" | { if [ -f $$$$known ]; then grep -v -x -F -f $$$$known; else cat; fi; } || true); \
	  if [ -n "$$$$unknown" ]; then echo "$$$$out" >&2; echo "pip check: conflicts not in $$$$known" >&2; exit 1; fi; \
	  echo "pip check: only the known conflicts of $$$$known"; }
	touch $$@

$(1)/.kraken.stamp: $(1)/.deps.stamp $(PROJECT_FILES)
	$(1)/bin/python -m pip install --quiet --no-deps -e .
	touch $$@
endef
$(eval $(call venv_rules,$(VENV_ETL),requirements/etl.txt))
$(eval $(call venv_rules,$(VENV_TRAIN),requirements/train.txt))

# Each suite runs in its own environment. Tests marked with neither `etl` nor `train` run in
# both on purpose: the format code must work on numpy 1.23 and 2.x. Both suites always run;
# `make test` fails if either fails. pytest's exit 5 ("no tests collected") is not a failure.
PYTEST_OK := rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest: no tests collected"; exit 0; fi; exit $$rc

# The lint and type gate, in the train environment (ruff and mypy are pinned in
# requirements/train.txt). All three run; it fails if any does.
LINT_PATHS := kraken pipelines tools tests
lint: setup-train
	@rc=0; \
	echo '== ruff check $(LINT_PATHS)'; $(VENV_TRAIN)/bin/ruff check $(LINT_PATHS) || rc=1; \
	echo '== ruff format --check $(LINT_PATHS)'; $(VENV_TRAIN)/bin/ruff format --check $(LINT_PATHS) || rc=1; \
	echo '== mypy (files: pyproject.toml [tool.mypy])'; $(TRAIN_PY) -m mypy || rc=1; \
	exit $$rc

test: setup lint
	@rc=0; \
	$(MAKE) --no-print-directory test-etl || rc=1; \
	$(MAKE) --no-print-directory test-train || rc=1; \
	if [ $$rc -ne 0 ]; then echo "make test: a suite failed (see above)" >&2; fi; \
	exit $$rc

test-etl: setup-etl
	@echo '== ETL suite: $(ETL_PY) -m pytest -m "not train" $(PYTEST_ARGS)'
	@$(ETL_PY) -m pytest -m "not train" $(PYTEST_ARGS) || { $(PYTEST_OK); }

test-train: setup-train setup-browser
	@echo '== train suite: $(TRAIN_PY) -m pytest -m "not etl" $(PYTEST_ARGS)'
	@$(TRAIN_PY) -m pytest -m "not etl" $(PYTEST_ARGS) || { $(PYTEST_OK); }

# Golden outputs (tests/test_expect.py): written in each environment (the ETL one owns the Zarr
# store and the picture, the train one the metrics), then checked in both, so that a file both
# write must agree between them. Commit the diff of tests/expect/ with the change that made it.
GOLDEN_TEST := tests/test_expect.py
golden: setup-etl setup-train
	EXPECTTEST_ACCEPT=1 $(ETL_PY) -m pytest -q -m "not train" $(GOLDEN_TEST)
	EXPECTTEST_ACCEPT=1 $(TRAIN_PY) -m pytest -q -m "not etl" $(GOLDEN_TEST)
	$(ETL_PY) -m pytest -q -m "not train" $(GOLDEN_TEST)
	$(TRAIN_PY) -m pytest -q -m "not etl" $(GOLDEN_TEST)
	git status --short tests/expect

# The synthetic sample is regenerated each time (seconds; the same bytes for the same seed),
# unless INPUT is given.
preprocess: setup-etl
	$(if $(filter command line environment,$(origin INPUT)),,$(ETL_PY) -m kraken synth --out $(SAMPLE) --files $(SYNTH_FILES) --scenes-per-file $(SYNTH_SCENES) --seed 0)
	$(ETL_PY) -m kraken preprocess $(foreach i,$(INPUT),--input '$(i)') --output $(OUTPUT) \
	  --config $(FEATURIZE) --scenes-per-shard $(SCENES_PER_SHARD) --runner=$(RUNNER) --direct_num_workers=$(WORKERS) \
	  $(if $(filter-out 1,$(WORKERS)),--direct_running_mode=multi_processing) $(PREPROCESS_ARGS)

# Re-resolve a lock file in a scratch venv. The local torch wheel's version string is
# 2.13.0+cpu; the lock says torch==2.13.0, which that wheel satisfies. The lock file is
# replaced only when its content changed: a new mtime rebuilds that environment.
lock: lock-etl lock-train
lock-etl lock-train: lock-%:
	rm -rf .venv-lock-$*
	$(PYTHON) -m venv .venv-lock-$*
	.venv-lock-$*/bin/python -m pip install --quiet -r requirements/$*.in
	if [ -f requirements/$*-override.in ]; then .venv-lock-$*/bin/python -m pip install --quiet -r requirements/$*-override.in; fi
	{ printf '%s\n' \
	    '# Exact pins for the $* environment (.venv-$*), all of it: `make setup` installs it with --no-deps.' \
	    '# Generated by `make lock` from requirements/$*.in (then $*-override.in where present); edit those, not this one.' \
	    '# Python 3.11, Linux x86_64.'; \
	  .venv-lock-$*/bin/python -m pip freeze --all --exclude-editable | sed 's/+cpu$$//'; \
	} > .venv-lock-$*/lock.txt
	cmp -s .venv-lock-$*/lock.txt requirements/$*.txt || cp .venv-lock-$*/lock.txt requirements/$*.txt
	rm -rf .venv-lock-$*

clean:
	rm -rf data build dist .pytest_cache
	find . -path ./.git -prune -o -path './.venv-*' -prune -o -type d -name __pycache__ -exec rm -rf {} +
	find . -path ./.git -prune -o -path './.venv-*' -prune -o -type d -name '*.egg-info' -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV_ETL) $(VENV_TRAIN) .venv-lock-*
