"""Helpers shared by the test folders (importable from any test module: pytest puts ``tests/`` on
``sys.path``, see ``pythonpath`` in pyproject.toml). Fixtures live in the conftest modules; plain
code that test modules import lives here, so that no test module imports a ``conftest``:

* :mod:`nfbc_testing.instances`: one FMPy co-simulation instance with its variables and messages;
* :mod:`nfbc_testing.builds`: the project's FMUs, each built once per session;
* :mod:`nfbc_testing.loops`: the stand-in loop scenario of the co-simulation tests.
"""
