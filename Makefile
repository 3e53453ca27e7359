# Two commands: `make demo` (reproduce the paper) and `make test` (the whole suite).
# `make test-lower`: the same suite in .venv-lower, every direct dependency at its lower bound.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: test test-lower demo bench clean

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "make: $(PYTHON) not found; set PYTHON=/path/to/python3.11" >&2; exit 2; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[test,jax,linear,fast]"
	@touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile --no-loadscope-reorder

LOWER := .venv-lower

$(LOWER)/.installed: pyproject.toml constraints-lower.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "make: $(PYTHON) not found; set PYTHON=/path/to/python3.11" >&2; exit 2; }
	test -x $(LOWER)/bin/python || { $(PYTHON) -m venv $(LOWER) && echo '*' > $(LOWER)/.gitignore; }
	$(LOWER)/bin/python -m pip install --quiet --upgrade pip
	$(LOWER)/bin/python -m pip install --quiet -c constraints-lower.txt -e ".[test,jax,linear,fast]"
	@touch $@

test-lower: $(LOWER)/.installed
	$(LOWER)/bin/python -m pytest -n auto --dist loadfile --no-loadscope-reorder

demo: $(STAMP)
	$(BIN)/formatrix reproduce --out out/paper --force

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[bench,jax]"
	$(BIN)/python benchmarks/run.py
	$(BIN)/python benchmarks/discrete_gradient.py

clean:
	rm -rf $(VENV) $(LOWER) out build src/*.egg-info .pytest_cache .hypothesis
