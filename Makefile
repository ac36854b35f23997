# Two commands a user needs: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test bench clean

venv: $(STAMP)

# torch first and pinned: the CPU build of 2.13.0 is what these machines carry; an unpinned torch pulls CUDA.
$(STAMP): pyproject.toml constraints.txt tools/system_deps.sh
	bash tools/system_deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

demo: venv
	$(BIN)/vidnerf demo --out runs/demo --overwrite

# one pytest-xdist worker a core, a test file to a worker (a file's fixtures are trained once), the files with slow
# tests first (tests/conftest.py, which also gives each worker its share of the threads): on 2 cores 9.9 minutes
# against 12.0 in one process
test: venv
	$(BIN)/python -m pytest -n auto --dist loadfile --no-loadscope-reorder

clean:
	rm -rf $(VENV) runs .pytest_cache
