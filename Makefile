# dbsope: `make figures` regenerates every paper figure, `make test` runs the test suite (README §Quick start).
SHELL := /bin/bash
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.dbsope-env-stamp
# The environment is rebuilt only when environment.lock or pyproject.toml change (content, not timestamps).
ENV_KEY = $(shell cat environment.lock pyproject.toml | (sha256sum 2>/dev/null || shasum -a 256) | cut -c1-64)
PROFILE ?= paper
ONLY ?=
TIMEOUT_S ?=
PYTEST_ARGS ?=

.PHONY: help env figures test check-notebooks verify-cache mutation lint

help:
	@echo "make env              create/update $(VENV) from environment.lock (no-op when up to date)"
	@echo "make figures          run every notebooks/fig*.ipynb at PROFILE=$(PROFILE) (ONLY='fig02 fig05' to pick;"
	@echo "                      PROFILE=smoke writes to the ignored smoke/figures/ and smoke/data/)"
	@echo "make test             the test suite, smoke notebooks included (PYTEST_ARGS='-k cache' to pick)"
	@echo "make check-notebooks  source-notebook hygiene (no outputs, one parameters cell)"
	@echo "make verify-cache     re-hash every artifact in data/ against meta.json and MANIFEST.json"
	@echo "make mutation         mutmut on the core modules, each against its own tests (MUTATION_ARGS='--sample 40')"
	@echo "make lint             ruff format --check and ruff check of dbsope/, tests/ and benchmarks/"

env:
	@if [ -x "$(BIN)/python" ] && [ "$$(cat '$(STAMP)' 2>/dev/null)" = "$(ENV_KEY)" ]; then \
	  echo "$(VENV) is up to date (environment.lock and pyproject.toml unchanged)"; \
	else \
	  set -e; \
	  [ -x "$(BIN)/python" ] || $(PYTHON) -m venv "$(VENV)"; \
	  "$(BIN)/python" -m pip install -r environment.lock; \
	  "$(BIN)/python" -m pip install --no-deps -e .; \
	  "$(BIN)/python" -c "from dbsope.bgm import kernel; print('simulator kernel:', kernel.build())"; \
	  echo "$(ENV_KEY)" > "$(STAMP)"; \
	fi

figures: env
	@echo "PROFILE=$(PROFILE): figures and executed notebooks go to $(if $(filter paper,$(PROFILE)),figures/ (artifacts from data/),figures/$(PROFILE)/ (artifacts in data/$(PROFILE)/; both ignored by git))"
	"$(BIN)/dbsope" figures --profile $(PROFILE) $(if $(filter paper,$(PROFILE)),--cached-only) $(if $(ONLY),--only $(ONLY)) $(if $(TIMEOUT_S),--timeout-s $(TIMEOUT_S))

test: env
	DBSOPE_QUIET=1 TQDM_DISABLE=1 MPLBACKEND=Agg "$(BIN)/python" -m pytest $(PYTEST_ARGS)

check-notebooks: env
	"$(BIN)/dbsope" check-notebooks

verify-cache: env
	"$(BIN)/dbsope" cache verify

# Mutation testing (docs/mutation.md); not part of `make test`. Needs the `dev` extra (mutmut, pinned in environment.lock).
MUTATION_ARGS ?=
mutation: env
	nice -n 10 env OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 "$(BIN)/python" tests/mutation/run.py $(MUTATION_ARGS)

# One formatter and linter (ruff, pinned in the dev extra); run by .ci/run.
lint: env
	"$(BIN)/ruff" format --check dbsope tests benchmarks
	"$(BIN)/ruff" check dbsope tests benchmarks
