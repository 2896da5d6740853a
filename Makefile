# The two commands of the README: `make example` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup example test lint
setup:
	bash scripts/setup_env.sh

example: setup
	$(PY) examples/newsvendor_netpg.py

test:
	bash scripts/test.sh

lint:
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .
