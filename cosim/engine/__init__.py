"""The engine: runs a :class:`cosim.scenarios.binding.Plan` and records it.

``base`` (outcome, failure, progress), ``instance`` (one FMPy slave and its prepared calls),
``algorithms`` (Gauss-Seidel, Jacobi, sample offsets), ``fmpy_engine`` and ``libcosim_engine`` (the
two engines, side by side on ``base``), ``run`` (the driver: engine, recorder, summary),
``recorder`` (result.csv, summary.json), ``metrics``, ``faults``, ``figures``. Import the module
you need (``from cosim.engine.run import run``); this package imports nothing itself.
"""
