# The two commands (see README.md):
#   make demo   set everything up when needed, then run the demo
#   make test   set everything up when needed, then run the test suite (what CI runs)
#   make test-fast   the same without the tests marked slow (a few minutes)
.PHONY: demo test test-fast lint setup
VENV ?= .venv

setup:
	@bash scripts/setup.sh

demo: setup
	@$(VENV)/bin/t3dp demo

# ruff and the import-linter layering contracts (pyproject.toml), then the tests
lint: setup
	@$(VENV)/bin/ruff check -q .
	@$(VENV)/bin/lint-imports --no-cache > /dev/null || $(VENV)/bin/lint-imports --no-cache

# one pytest worker per core (pytest-xdist), a file per worker at a time: module fixtures are built once, and each
# worker has a ROS domain of its own; the longest files first (tests/conftest.py LONGEST_FIRST, kept in that order)
PYTEST = $(VENV)/bin/python -m pytest -q -n auto --dist loadfile --no-loadscope-reorder

test: lint
	@$(PYTEST)

test-fast: lint
	@$(PYTEST) -m "not slow"
