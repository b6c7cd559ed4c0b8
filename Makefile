# The two commands of the README: `make repro` (set-up + the main job) and `make test` (set-up + the tests).
SHELL := /bin/bash
VENV ?= .venv
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE = 1
export MLFLOW_DISABLE_TELEMETRY = true
export DO_NOT_TRACK = 1
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)

.PHONY: setup repro test test-slow serve bench

setup:
	bash scripts/setup.sh

repro: setup
	lada repro

test: setup
	python -m pytest -q

test-slow: setup
	python -m pytest -q -m "slow"; rc=$$?; [ $$rc -eq 0 ] || [ $$rc -eq 5 ]

serve: setup
	lada serve

bench: setup
	for b in benchmarks/*.py; do python $$b || exit 1; done
