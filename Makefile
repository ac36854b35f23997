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

test: venv
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) runs .pytest_cache
