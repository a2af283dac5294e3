# The README's commands. Each sets up .venv (Python 3.12) when needed, then runs.
SHELL := /bin/bash
VENV := .venv
STAMP := $(VENV)/.limt-setup-done

.PHONY: test test-all demo setup clean-outputs

$(STAMP): pyproject.toml scripts/setup.sh
	@bash scripts/setup.sh

setup: $(STAMP)

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -m "not slow" tests

test-all: $(STAMP)
	$(VENV)/bin/python -m pytest -q tests

demo: $(STAMP)
	$(VENV)/bin/limt demo --out outputs/demo

clean-outputs:
	rm -rf outputs
