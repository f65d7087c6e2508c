# One-command setup: every target that needs the environment builds it first, from nothing.
PY ?= python3
# where torch comes from: empty is pip's default (on Linux PyPI's wheel carries CUDA, several GB); e.g.
# `make test TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu` for the CPU-only wheel, as the Dockerfile does
TORCH_INDEX_URL ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test lint demo clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0 $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL))
	$(BIN)/pip install -q -e '.[all,dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -c "import shared, client, sys; assert 'torch' not in sys.modules, 'shared/client must not import torch'"
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/clasp demo

clean-venv:
	rm -rf $(VENV)
