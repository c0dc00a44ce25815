# Quick start: `make demo` then `make test` (see README.md).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench envelope venv clean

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

bench: $(STAMP)
	$(PY) benchmarks/bench.py

# The family studies and the figures of the adaptive design against its targets (about 1-2 h on
# two cores): benchmarks/envelope*/ (study.json, runs.csv, CDF figures) and benchmarks/envelope.md
envelope: $(STAMP)
	$(PY) -m cosim.build --out dist
	$(VENV)/bin/nfbc sweep envelope --workers 2 --out benchmarks/envelope --resume
	$(VENV)/bin/nfbc sweep envelope-payload --workers 2 --out benchmarks/envelope-payload --resume
	$(VENV)/bin/nfbc sweep payload-stiffness --workers 2 --out benchmarks/payload-stiffness --resume
	$(VENV)/bin/nfbc sweep monte-carlo-plant --workers 2 --out benchmarks/monte-carlo-plant --resume
	$(PY) benchmarks/envelope_report.py --out benchmarks/envelope.md

clean:
	rm -rf runs dist build *.egg-info
