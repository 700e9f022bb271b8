# Two commands for a newcomer: `make train` (set up + short circle-track run) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup train test lint bench clean

# setup.py / the C++ core: a changed core is rebuilt (acmpc._native refuses a stale build)
$(STAMP): pyproject.toml setup.py acmpc/csrc/diffmpc.cpp
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# torch first, pinned, so pip takes the CPU wheel and never resolves a multi-GB CUDA build
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

train: $(STAMP)
	$(BIN)/quadrace train --config configs/circle_quick.yaml --out runs/quickstart_$$(date +%Y%m%d_%H%M%S)

test: $(STAMP)
	$(BIN)/python -m pytest -x tests

lint: $(STAMP)
	$(BIN)/ruff check quadrace acmpc hil cli.py tests

bench: $(STAMP)
	$(BIN)/quadrace bench env --drones 256 --seconds 10 --model realistic
	$(BIN)/quadrace bench mpc

clean:
	rm -rf $(VENV) .pytest_cache  # never runs/: trained policies are not build products
