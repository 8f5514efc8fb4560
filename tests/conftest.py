import os
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# A persistent XLA compilation cache per xdist worker, shared with the subprocesses its tests start (they inherit
# the environment) and with later runs: most tests compile the same tiny-config programs, and a cache hit turns
# ~8 s of compiling into ~1.5 s. Only compile time changes; the key covers the program and the versions. Not one
# directory for both workers: JAX writes an entry in place (not via a rename), so a worker could read the other's
# half-written entry ("incomplete or truncated stream" warning, then a recompile).
_cache_root = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "ambs_jax_test_xla_cache"))
if os.environ.get("PYTEST_XDIST_WORKER"):  # a worker inherits the controller's variable (set above): extend it
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(_cache_root, os.environ["PYTEST_XDIST_WORKER"])
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ambs_jax import learner  # noqa: E402
from ambs_jax.checkpoint import Checkpointer  # noqa: E402
from ambs_jax.config import LearnerConfig  # noqa: E402


def tiny_config(**kw) -> LearnerConfig:
    """Small widths so CPU tests are fast; the structure (and 100-d embedding) is the real one."""
    base = dict(num_filters=8, hidden_dim=32, model_hidden_dim=32, meta_hidden_dim=16)
    base.update(kw)
    return LearnerConfig(**base)


def synthetic_batch(batch_size=8, obs_shape=(84, 84, 9), action_dim=6, seed=0) -> learner.Batch:
    rng = np.random.default_rng(seed)
    return learner.Batch(
        obs=jax.numpy.asarray(rng.integers(0, 256, (batch_size,) + obs_shape, dtype=np.uint8)),
        action=jax.numpy.asarray(rng.uniform(-1, 1, (batch_size, action_dim)).astype(np.float32)),
        reward=jax.numpy.asarray(rng.uniform(0, 2, (batch_size,)).astype(np.float32)),
        next_obs=jax.numpy.asarray(rng.integers(0, 256, (batch_size,) + obs_shape, dtype=np.uint8)),
    )


def state_template(cfg: LearnerConfig, obs_shape=(84, 84, 9), action_dim=6) -> learner.TrainState:
    """A TrainState of the right structure to restore a checkpoint into (its values are overwritten)."""
    return learner.create(cfg, obs_shape, action_dim, jax.random.PRNGKey(0))


def restore_latest(run_dir, state_like, replay_like=None):
    """(latest step, state, loop dict, replay or None) of a run directory's latest checkpoint."""
    ck = Checkpointer(os.path.join(run_dir, "checkpoints"))
    try:
        return (ck.latest_step(), *ck.restore(state_like, replay_like))
    finally:
        ck.close()


@pytest.fixture
def tiny_cfg():
    return tiny_config()


def pytest_sessionfinish(session):
    """Free JAX's compiled programs and collect garbage before pytest-xdist tells the controller this worker is
    done. Else pytest's own end-of-session collections (its unraisable-exception check) run after that message, and
    execnet interrupts a worker still busy 5 s after it (SIGINT), which lands in hypothesis's gc callback as a
    PytestUnraisableExceptionWarning: harmless, but it read like a failure."""
    import gc

    jax.clear_caches()
    for _ in range(3):  # measured: 6.7 and 8.5 s in the two workers of a full run
        gc.collect()
