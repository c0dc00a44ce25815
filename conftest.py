"""Hooks for the whole test suite (tests/ holds the tests and their own conftest files)."""


def pytest_unconfigure(config):
    """Before the interpreter exits: let every pythonfmu binary the tests loaded drop its
    interpreter state (pythonfmu 0.7.0's exit-time use-after-free otherwise aborts the test
    process, after the tests, in about one run in eight: docs/fmu-hosting.md)."""
    from cosim.master import release_loaded_libraries

    release_loaded_libraries()
