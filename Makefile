# Two commands on a fresh machine: `make demo` and `make test`. Both bootstrap uv and the locked environment.
SHELL := /bin/bash
.DEFAULT_GOAL := help

UV_VERSION := 0.13.14
UV := .tools/bin/uv
VENV_BIN := .venv/bin

# Project-local homes for Prefect, Hugging Face / LeRobot, torch and matplotlib, HF offline mode and MUJOCO_GL=egl
# are set by veritas_core/runtime_env.py when the `veritas` CLI or the test suite starts (one place, and it
# also covers `uv run veritas ...` outside make). Values already in the environment win.
STATE := $(CURDIR)/.veritas
# uv cannot download interpreters here; it uses the pyenv Python named in .python-version.
export UV_PYTHON_DOWNLOADS := never
ifneq ($(wildcard /etc/ssl/certs/ca-certificates.crt),)
export SSL_CERT_FILE ?= /etc/ssl/certs/ca-certificates.crt
endif

PYTEST_ARGS ?=
# The suite runs in two pytest-xdist workers: tests hold torch to one thread, so one process leaves a core idle.
TEST_WORKERS ?= 2

.PHONY: help sync test test-slow lint format demo ui doctor bench-render clean

help:  ## list targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

$(UV):
	python3 -m venv .tools
	.tools/bin/python -m pip install --quiet --disable-pip-version-check "uv==$(UV_VERSION)"

# Bytecode: where PYTHONDONTWRITEBYTECODE is set (this project's CI machines set it), no process caches bytecode,
# so every spawned rollout worker, lerobot-train run and test worker compiled torch, LeRobot and diffusers from
# source again (16 of a worker's 28 s to load a checkpoint, measured). Compiling all 20,453 files at install
# (`uv sync --compile-bytecode`) took 40 s of a fresh clone's `make demo`; the processes make starts import about
# a fifth of them. So make lets them write the bytecode of what they import, into .venv and the project's
# __pycache__ (both ignored by git): the first process to import a module compiles it once, every later one reads it.
unexport PYTHONDONTWRITEBYTECODE

sync: $(UV)  ## install the locked environment into .venv
	$(UV) sync --locked

# pytest exits 5 when it collects nothing: that is "no tests", not a failure, so it is passed on as 0 here.
test: sync  ## run the tests CI runs (everything not marked slow)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(VENV_BIN)/python -m pytest -n $(TEST_WORKERS) --dist worksteal $(PYTEST_ARGS); \
	rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; rc=0; fi; exit $$rc

test-slow: sync  ## run the slow experiments too
	OMP_NUM_THREADS=1 $(VENV_BIN)/python -m pytest -m "slow or not slow" $(PYTEST_ARGS)

lint: sync  ## ruff lint and format check
	$(VENV_BIN)/ruff check .
	$(VENV_BIN)/ruff format --check .

format: sync  ## apply ruff fixes and formatting
	$(VENV_BIN)/ruff check --fix .
	$(VENV_BIN)/ruff format .

demo: sync  ## run the main job on the embedded default (configs/quickstart.yaml)
	OMP_NUM_THREADS=1 $(VENV_BIN)/veritas demo --config configs/quickstart.yaml

ui: sync  ## Prefect server and UI on http://127.0.0.1:4200 (project-local database in .veritas/prefect)
	$(VENV_BIN)/veritas ui

doctor: sync  ## check the environment
	$(VENV_BIN)/veritas doctor

bench-render: sync  ## offscreen render cost benchmark
	OMP_NUM_THREADS=1 $(VENV_BIN)/veritas bench render

clean:  ## remove the environment and tool homes (keeps datasets/)
	rm -rf .venv .tools $(STATE)
