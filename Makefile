# skelcomp: `make demo` runs the main job, `make test` runs the whole suite (lint, types, tests).
# Both create or reuse .venv and install what they need (apt packages included) on first use.
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.skelcomp-installed

.PHONY: demo test lint typecheck pytest setup clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh
	touch $@

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/skelcomp demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP)
	$(BIN)/pytest

test: lint typecheck pytest

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache
