"""The suite compiles at XLA's CPU optimisation level 1 (faster compiles); a test marked `xla_default_level` runs
in a subprocess at XLA's default level (tests/conftest.py). No JAX program is compiled here."""
import os
import subprocess
import sys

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


def test_the_default_level_subprocess_drops_a_level_the_caller_set(pytestconfig):
    """XLA_FLAGS naming another level (here 0) still gives the marked test XLA's default level."""
    node = "tests/test_xla_level.py::test_a_marked_test_runs_in_a_subprocess_at_the_default_level"
    env = {k: v for k, v in os.environ.items() if k != DEFAULT_LEVEL_VAR}
    env["XLA_FLAGS"] = f"{LEVEL_FLAG}=0"
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", node],
                       cwd=pytestconfig.rootpath, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout[-3000:]
