import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ambs_jax import bisim
from tests import np_ref


def gaussians(seed, b=16, d=50):
    rng = np.random.default_rng(seed)
    mu_i, mu_j = rng.normal(size=(2, b, d))
    s_i, s_j = rng.uniform(1e-4, 3.0, size=(2, b, d))
    return mu_i, s_i, mu_j, s_j


@pytest.mark.parametrize("b,d", [(1, 50), (128, 50), (3, 7)])
def test_w2_matches_float64_reference(b, d):
    mu_i, s_i, mu_j, s_j = gaussians(0, b, d)
    args32 = [jnp.asarray(x, jnp.float32) for x in (mu_i, s_i, mu_j, s_j)]
    w2sq = bisim.w2_squared(*args32)
    w2 = bisim.w2(*args32)
    chex.assert_shape([w2sq, w2], (b,))
    chex.assert_type([w2sq, w2], jnp.float32)
    ref = np_ref.w2_squared(mu_i, s_i, mu_j, s_j)
    np.testing.assert_allclose(w2sq, ref, rtol=1e-5)
    np.testing.assert_allclose(w2, np.sqrt(ref), rtol=1e-5)
    # W2^2 = ||mu_i - mu_j||^2 + ||sigma_i - sigma_j||^2, written independently
    np.testing.assert_allclose(
        w2sq, np.linalg.norm(mu_i - mu_j, axis=-1) ** 2 + np.linalg.norm(s_i - s_j, axis=-1) ** 2, rtol=1e-5)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 20))
def test_w2_symmetric_and_zero_on_equal(seed, d):
    mu_i, s_i, mu_j, s_j = [jnp.asarray(x, jnp.float32) for x in gaussians(seed, 4, d)]
    np.testing.assert_allclose(bisim.w2(mu_i, s_i, mu_j, s_j), bisim.w2(mu_j, s_j, mu_i, s_i), rtol=1e-6)
    np.testing.assert_array_equal(bisim.w2(mu_i, s_i, mu_i, s_i), np.zeros(4))
    assert np.all(np.asarray(bisim.w2(mu_i, s_i, mu_j, s_j)) >= 0)


def test_huber_matches_torch_smooth_l1_definition():
    x = np.linspace(-3, 3, 61)
    np.testing.assert_allclose(bisim.huber(jnp.asarray(x)), np_ref.huber(x), rtol=1e-6, atol=1e-7)


def test_targets_differ_between_forms_as_specified():
    rng = np.random.default_rng(1)
    r_i, r_j = rng.uniform(-3, 3, size=(2, 32))
    paper = bisim.reward_target(jnp.asarray(r_i), jnp.asarray(r_j), "paper")
    official = bisim.reward_target(jnp.asarray(r_i), jnp.asarray(r_j), "official")
    chex.assert_shape([paper, official], (32,))
    np.testing.assert_allclose(paper, np.abs(r_i - r_j), rtol=1e-6)
    np.testing.assert_allclose(official, np_ref.huber(r_i - r_j), rtol=1e-5, atol=1e-6)

    mu_i, s_i, mu_j, s_j = gaussians(2, 32, 50)
    a = [jnp.asarray(x, jnp.float32) for x in (mu_i, s_i, mu_j, s_j)]
    d_paper = bisim.dynamics_target(*a, form="paper", discount=0.99)
    d_off = bisim.dynamics_target(*a, form="official", discount=0.99)
    chex.assert_shape([d_paper, d_off], (32,))
    np.testing.assert_allclose(d_paper, np.sqrt(np_ref.w2_squared(mu_i, s_i, mu_j, s_j)), rtol=1e-5)
    ref_off = 0.99 * np.mean(np.sqrt((mu_i - mu_j) ** 2 + (s_i - s_j) ** 2), -1)
    np.testing.assert_allclose(d_off, ref_off, rtol=1e-5)
    assert not np.allclose(d_paper, d_off)
    with pytest.raises(ValueError, match="unknown loss form"):
        bisim.reward_target(jnp.zeros(2), jnp.zeros(2), "nope")


def test_w2_is_jittable():
    mu_i, s_i, mu_j, s_j = [jnp.asarray(x, jnp.float32) for x in gaussians(3, 5, 6)]
    np.testing.assert_allclose(jax.jit(bisim.w2)(mu_i, s_i, mu_j, s_j), bisim.w2(mu_i, s_i, mu_j, s_j), rtol=1e-6)
