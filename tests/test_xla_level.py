"""The suite compiles at XLA's CPU optimisation level 1 (faster compiles; tests/conftest.py). No JAX program is
compiled here."""
import os

from tests.conftest import TEST_LEVEL


def test_the_suite_runs_at_level_1():
    assert TEST_LEVEL in os.environ["XLA_FLAGS"].split()
