# Two commands are the contract: `make demo` and `make test` (see README).
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
# a wheel index for torch only, e.g. https://download.pytorch.org/whl/cu128 for a CUDA build (default: the registry)
TORCH_INDEX ?=
# the package's extras: dev (the tests); a GPU user adds gpu (README, "GPU install")
EXTRAS ?= dev
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(EXTRAS)

.PHONY: setup demo test test-slow clean-demo

setup: $(STAMP)

# Idempotent: rebuilt only when the package metadata changes.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP)

demo: setup
	$(BIN)/tpsdrive demo --config configs/demo.yaml --out runs/demo

test: setup
	$(BIN)/python -m pytest -q -n 2

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

clean-demo:
	rm -rf runs/demo
