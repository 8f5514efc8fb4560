"""The suite compiles at XLA's CPU optimisation level 1 (faster compiles); a test marked `xla_default_level` runs
in a subprocess at XLA's default level (tests/conftest.py). No JAX program is compiled here."""
import os

import pytest

from tests.conftest import DEFAULT_LEVEL_VAR, LEVEL_FLAG, TEST_LEVEL


def test_the_suite_runs_at_level_1():
    assert TEST_LEVEL in os.environ["XLA_FLAGS"].split()
    assert os.environ.get(DEFAULT_LEVEL_VAR) != "1"


@pytest.mark.xla_default_level
def test_a_marked_test_runs_in_a_subprocess_at_the_default_level():
    # only the subprocess that conftest starts for this test sets the variable and drops the level flag
    assert os.environ.get(DEFAULT_LEVEL_VAR) == "1"
    assert LEVEL_FLAG not in os.environ.get("XLA_FLAGS", "")
