import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ambs_jax import learner  # noqa: E402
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


@pytest.fixture
def tiny_cfg():
    return tiny_config()
