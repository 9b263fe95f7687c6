# Two commands do everything on a fresh machine with Python 3.11 and pip:
#   make run    set up, then run the main job (the paper reproduction, quick mode)
#   make test   set up, then run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
ARGS   ?= --quick
JOBS   ?= -1

.PHONY: setup run test bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# torch first and pinned: the CPU build of 2.13.0 lies on this disk; an unpinned torch pulls CUDA.
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test,robots]'
	touch $@

setup: $(VENV)/.installed

run: setup
	$(BIN)/python -m torchcal reproduce $(ARGS) --n-jobs $(JOBS)

# the notebook's kernel keeps its plan cache in build/test-cache (git-ignored, emptied first), never in
# ~/.cache/torchcal; the tests themselves use a folder of their own per run (tests/conftest.py)
test: setup
	rm -rf build/test-cache
	TORCHCAL_CACHE="$(CURDIR)/build/test-cache" $(BIN)/python -m pytest -q --nbmake tests notebooks

bench: setup
	for f in benchmarks/bench_*.py; do $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) results .pytest_cache
