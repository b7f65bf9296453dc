# Two entry points (see README): `make main` and `make test`. Each creates .venv itself.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,bench]'
	touch $(STAMP)

.PHONY: install main test bench
install: $(STAMP)

main: $(STAMP)
	$(BIN)/python main.py --out runs/main

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist worksteal   # 2 workers: the suite is mostly single-threaded (compiles); worksteal balances the long tests

bench: $(STAMP)
	$(BIN)/python bench/planner.py
	$(BIN)/python bench/predictor.py
	$(BIN)/python bench/data.py
	$(BIN)/python bench/convert.py
	$(BIN)/python bench/train.py
