# Quick start: `make demo` then `make test` (see README.md).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench envelope venv valgrind sanitize clean

# An editable install's own modules get their bytecode here, as pip gives an installed package's
# (an environment with PYTHONDONTWRITEBYTECODE=1 would otherwise compile them in every process:
# ~35 ms CPU per `nfbc run`, more per test process); a module edited later is compiled again.
venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	$(PY) -m compileall -q cosim fmu_src plant_model tests
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m cosim.demo --out runs

# The suite on TEST_WORKERS processes (pytest-xdist), a test file's tests in one of them (their
# module fixtures computed once); the project's FMUs are built once for all (tests/conftest.py).
# The files are handed out in xdist groups, in the order tests/conftest.py gives them: the files
# using the shared Dask cluster together and first (one cluster; the longest group), then the
# files with slow tests, then the rest (--no-loadscope-reorder keeps that order).
# One OpenBLAS thread per process: numpy's and scipy's OpenBLAS each start a thread per core, and
# with two test processes on two cores those threads oversubscribe them (full suite, -n 2: 314 s
# with them, 155 s without, same load).
TEST_WORKERS ?= 2
test: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder

# memcheck on the reference importer fmusim running the plant FMU (tests/fmu/valgrind_fmusim.py)
valgrind: $(STAMP)
	$(PY) tests/fmu/valgrind_fmusim.py

# AddressSanitizer + UndefinedBehaviorSanitizer build of every C part (fmu_src/native.py builds them
# with SANITIZE_FLAGS under NFBC_SANITIZE=1), run over their tests; any report stops the run.
# Python itself is not instrumented: gcc's ASan runtime is preloaded, and leak detection (the
# interpreter's own) is off. To add a C part loaded in-process: list it in
# tests/reliability/test_sanitizer.py (C_PARTS) and its tests here. The FMUs' FMI binary
# (fmu_src/fmi2_python.c) runs in a C host: its test compiles host and binary with the same
# sanitizers (tests/fmu/test_c_host.py::test_sanitizer_build_of_host_and_binary).
SANITIZE_TESTS := tests/reliability/test_sanitizer.py tests/core/test_kernel.py \
                  tests/core/test_kernel_exact.py \
                  tests/plant/test_native_plant.py \
                  tests/fmu/test_c_host.py::test_sanitizer_build_of_host_and_binary \
                  tests/reliability/test_parameters_hypothesis.py::test_the_kernel_and_the_numpy_path_take_the_same_step
# tests of those files that run no C of the project (kept short: about a minute in all)
SANITIZE_SKIP  := not test_numpy_path_reproduces_the_recorded_trajectory
sanitize: $(STAMP)
	NFBC_SANITIZE=1 LD_PRELOAD="$$($(CC) -print-file-name=libasan.so)" \
	ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 \
	UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1 \
	$(PY) -m pytest -q -p no:cacheprovider -k "$(SANITIZE_SKIP)" $(SANITIZE_TESTS)

bench: $(STAMP)
	$(PY) benchmarks/bench.py
	$(PY) benchmarks/first_run.py

# The family studies and the figures of the adaptive design against its targets (13 min on
# two idle cores): benchmarks/envelope*/ (study.json, runs.csv, CDF figures) and benchmarks/envelope.md
envelope: $(STAMP)
	$(PY) -m cosim.build --out dist
	$(VENV)/bin/nfbc sweep envelope --workers 2 --out benchmarks/envelope --resume
	$(VENV)/bin/nfbc sweep envelope-payload --workers 2 --out benchmarks/envelope-payload --resume
	$(VENV)/bin/nfbc sweep payload-stiffness --workers 2 --out benchmarks/payload-stiffness --resume
	$(VENV)/bin/nfbc sweep monte-carlo-plant --workers 2 --out benchmarks/monte-carlo-plant --resume
	$(PY) benchmarks/envelope_report.py --out benchmarks/envelope.md

clean:
	rm -rf runs dist build *.egg-info
