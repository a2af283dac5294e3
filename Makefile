# The README's commands. Each sets up .venv (Python 3.12) when needed, then runs.
SHELL := /bin/bash
VENV := .venv
STAMP := $(VENV)/.limt-setup-done

.PHONY: test test-all lint format demo setup calvin clean-outputs

$(STAMP): pyproject.toml scripts/setup.sh constraints.txt
	@bash scripts/setup.sh

setup: $(STAMP)

# CALVIN's simulator (not on PyPI) into .venv: `make calvin` (the vendored copy) or `make calvin CALVIN_SRC=PATH`
# (your calvin_env git clone, or a .tar.gz of one). Without it the CALVIN tests are skipped.
calvin: $(STAMP)
	@bash scripts/install_calvin.sh $(CALVIN_SRC)

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -m "not slow" tests

test-all: $(STAMP)
	$(VENV)/bin/python -m pytest -q tests

# ruff (configured in pyproject.toml: LeRobot's line length 110); `make format` rewrites the tree in its style
lint: $(STAMP)
	$(VENV)/bin/ruff check limt_lerobot policies dataset_tools tests bench studies
	$(VENV)/bin/ruff format --check limt_lerobot policies dataset_tools tests bench studies

format: $(STAMP)
	$(VENV)/bin/ruff format limt_lerobot policies dataset_tools tests bench studies
	$(VENV)/bin/ruff check --fix limt_lerobot policies dataset_tools tests bench studies

# The whole pipeline (record play, pretrain, train online, evaluate) -> outputs/demo/results.md; a rerun
# resumes. `make demo DEMO_PRESET=tiny DEMO_OUT=outputs/demo_tiny`: the test's seconds-sized preset.
DEMO_PRESET ?= default
DEMO_OUT ?= outputs/demo
demo: $(STAMP)
	$(VENV)/bin/limt demo --preset=$(DEMO_PRESET) --out=$(DEMO_OUT)

clean-outputs:
	rm -rf outputs
