# Two commands for a newcomer: `make train` (set up + short circle-track run) and `make test`.
PY ?= python3
VENV ?= .venv
# PyTorch is installed first, pinned, so pip never resolves the multi-GB CUDA build on its own. Where pip's own
# configuration does not already offer the CPU wheel, point it at PyTorch's CPU wheel index (the URL is on
# pytorch.org's install selector): make setup TORCH_PIP_ARGS="--index-url <that URL>". For a GPU, TORCH_PIP_ARGS
# names the CUDA index instead.
TORCH ?= torch==2.13.0
TORCH_PIP_ARGS ?=
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup train test fuzz wheel-smoke lint bench clean

# setup.py / the C++ core: a changed core is rebuilt (acmpc._native refuses a stale build)
$(STAMP): pyproject.toml setup.py acmpc/csrc/diffmpc.cpp quadrace/csrc/substep.cpp
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q $(TORCH_PIP_ARGS) "$(TORCH)"
	# dev = every extra ([all]: fly, real, video, baselines, sb3) + the test tools: what the tests and README need
	$(BIN)/pip install -q -e ".[dev]"
	# mpc.pytorch, the live reference of `quadrace bench mpc` and its test: its metadata pins numpy<2, its code
	# runs on numpy 2 (measured), so it is installed without its dependencies
	$(BIN)/pip install -q --no-deps "mpc==0.0.6"
	touch $(STAMP)

setup: $(STAMP)

train: $(STAMP)
	$(BIN)/quadrace train --config configs/quickstart.yaml --out runs/quickstart_$$(date +%Y%m%d_%H%M%S)

test: $(STAMP)
	$(BIN)/python -m pytest -x tests

# The fuzz suite at full budget: 100,000 seeded cases per input surface (tracks, drones, configs, policy files,
# MAVLink bytes, mocap frames); `make test` runs it with a small budget. Another seed: QUADRACE_FUZZ_SEED=1
FUZZ_CASES ?= 100000
fuzz: $(STAMP)
	QUADRACE_FUZZ_CASES=$(FUZZ_CASES) $(BIN)/python -m pytest -q tests/test_fuzz.py \
		tests/test_hil_link_safety.py::test_mutated_frame_stream_never_raises_and_every_good_frame_after_garbage_decodes

# Build a wheel, install it into a fresh venv (nothing from the checkout), run train / eval / bench from it
wheel-smoke:
	PY=$(PY) TORCH="$(TORCH)" TORCH_PIP_ARGS="$(TORCH_PIP_ARGS)" .ci/wheel_smoke

lint: $(STAMP)
	$(BIN)/ruff check quadrace acmpc hil quadrace_cli cli.py tests examples

bench: $(STAMP)
	$(BIN)/quadrace bench env --drones 256 --seconds 10 --model realistic
	$(BIN)/quadrace bench mpc

clean:
	rm -rf $(VENV) .pytest_cache  # never runs/: trained policies are not build products
