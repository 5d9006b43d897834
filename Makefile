# The two commands (see README.md):
#   make demo   set everything up when needed, then run the demo
#   make test   set everything up when needed, then run the test suite
.PHONY: demo test setup
VENV ?= .venv

setup:
	@bash scripts/setup.sh

demo: setup
	@$(VENV)/bin/t3dp demo

test: setup
	@$(VENV)/bin/python -m pytest -q
