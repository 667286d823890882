# Two commands for a new user:  make demo  (set up + run the main job)  and  make test.
PYTHON ?= python3.11
VENV ?= .venv
# PyTorch pin. On the project's machines the machine's own package index serves the CPU wheel of
# this version; from the public PyPI alone the same pin is the default CUDA build (several GB).
# Another version: `make test TORCH_SPEC='torch==2.5.1'`.
TORCH_SPEC ?= torch==2.13.0
# Index for the torch install only (empty: pip's configured indexes). CPU build on a machine that
# reaches only the public indexes: `make test TORCH_INDEX=https://download.pytorch.org/whl/cpu`.
TORCH_INDEX ?=
EXTRAS ?= dev,ray,carla,bench
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv install demo test lint bench-quick clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -q "$(TORCH_SPEC)" $(if $(TORCH_INDEX),--index-url "$(TORCH_INDEX)")
	$(PY) -m pip install -q -e ".[$(EXTRAS)]" "$(TORCH_SPEC)"
	touch $(STAMP)

venv install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/adaptdrive demo

test: $(STAMP)
	$(VENV)/bin/ruff check adaptdrive tests benchmarks
	$(PY) -m pytest -q tests

lint: $(STAMP)
	$(VENV)/bin/ruff check adaptdrive tests benchmarks

bench-quick: $(STAMP)
	$(PY) benchmarks/throughput.py --quick
	$(PY) benchmarks/meta_gradient.py --quick
	$(PY) benchmarks/iteration.py --quick

clean:
	rm -rf $(VENV) build *.egg-info
