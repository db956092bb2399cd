# PBVR: developer commands. One venv per tested Blender (.venvs/bpy-<version>, made by `make setup`
# from .ci/blenders.txt); the tools run in the newest one's.
SHELL := /bin/bash
.DEFAULT_GOAL := help

PY := .venvs/bpy-$(shell awk '!/^#/ && NF {print $$1; exit}' .ci/blenders.txt)/bin/python
EXT_OUT ?= dist

.PHONY: help setup test demo wheels extension validate clean mutants

help:
	@echo "make setup      system libraries (apt, only if missing), a venv per tested Blender (.ci/blenders.txt)"
	@echo "make test       setup, then the test matrix: the whole suite on the newest Blender, the"
	@echo "                Blender-facing tests on the others (PBVR_BLENDERS=\"5.3.1\" to run some only)"
	@echo "make demo       setup, then render the demo data set to out/demo.exr and out/demo.png"
	@echo "make wheels     download the wheels that blender_manifest.toml lists into wheels/"
	@echo "make extension  wheels, then build and validate $(EXT_OUT)/pbvr-<version>-<platform>.zip (4 platforms)"
	@echo "make mutants    mutation check: small plausible bugs in a copy of the project, each must fail a test (~5 min)"
	@echo "make clean      remove dist/, out/, wheels/ and caches (keeps .venv)"

setup:
	@bash .ci/setup.sh

# pytest's exit status is also written to out/pytest.rc (make itself exits 2 on any failure);
# exit status 5 (no tests collected) is reported as an error.
test: setup
	@bash .ci/test.sh

demo: setup
	@mkdir -p out
	$(PY) -m pbvr demo

# not part of CI's time (~4-5 min on 2 cores): .ci/mutants.py --list shows the mutants
mutants: setup
	$(PY) .ci/mutants.py

wheels: setup
	$(PY) .ci/extension.py wheels

extension: setup
	$(PY) .ci/extension.py build --output-dir $(EXT_OUT)

validate: setup
	$(PY) .ci/extension.py validate --output-dir $(EXT_OUT)

clean:
	rm -rf dist out wheels .hypothesis .pytest_cache
	find . -path ./.venv -prune -o -name __pycache__ -type d -exec rm -rf {} +
