# Quick start: `make demo` then `make test` (see README.md).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench venv valgrind clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m cosim.demo --out runs

test: $(STAMP)
	$(PY) -m pytest -q

# memcheck on the reference importer fmusim running the plant FMU (tests/fmu/valgrind_fmusim.py)
valgrind: $(STAMP)
	$(PY) tests/fmu/valgrind_fmusim.py

bench: $(STAMP)
	$(PY) benchmarks/bench.py

clean:
	rm -rf runs dist build *.egg-info
