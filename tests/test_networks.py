import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import networks as N
from tests import np_ref

KEY = jax.random.PRNGKey(0)


@pytest.mark.parametrize("b", [1, 128])
def test_trunk_and_head_shapes(b):
    obs = jnp.zeros((b, 84, 84, 9), jnp.uint8)
    trunk = N.ConvTrunk()
    p = trunk.init(KEY, obs)
    conv = trunk.apply(p, obs)
    chex.assert_shape(conv, (b, 35 * 35 * 32))  # 84 -> 41 -> 39 -> 37 -> 35, VALID
    chex.assert_type(conv, jnp.float32)
    head = N.EmbeddingHead(100)
    hp = head.init(KEY, conv)
    h = head.apply(hp, conv)
    chex.assert_shape(h, (b, 100))
    # one LayerNorm over all 100 dims, PyTorch's eps
    assert hp["params"]["LayerNorm_0"]["scale"].shape == (100,)
    assert head.eps == 1e-5


def test_trunk_non_default_sizes_and_numpy_reference():
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (2, 24, 24, 6), dtype=np.uint8)
    trunk = N.ConvTrunk(num_filters=5, num_layers=3)
    p = trunk.init(KEY, jnp.asarray(obs))
    # perturb the zero taps so the reference checks the whole kernel, not only the centre
    p = jax.tree_util.tree_map(lambda x: x + 0.05 * jax.random.normal(KEY, x.shape), p)
    conv = trunk.apply(p, jnp.asarray(obs))
    chex.assert_shape(conv, (2, 7 * 7 * 5))  # 24 -> 11 -> 9 -> 7
    np.testing.assert_allclose(conv, np_ref.trunk(np_ref.f64(p), obs), rtol=1e-4, atol=1e-5)


def test_delta_orthogonal_init():
    k = N.delta_orthogonal(math.sqrt(2))(KEY, (3, 3, 32, 32))
    k = np.array(k)
    centre = k[1, 1].copy()
    np.testing.assert_allclose(centre.T @ centre, 2.0 * np.eye(32), atol=1e-4)  # orthogonal, gain sqrt(2)
    k[1, 1] = 0
    assert np.all(k == 0)
    # non-square (9 -> 32): orthonormal rows scaled by sqrt(2)
    k = np.asarray(N.delta_orthogonal(math.sqrt(2))(KEY, (3, 3, 9, 32)))[1, 1]
    np.testing.assert_allclose(k @ k.T, 2.0 * np.eye(9), atol=1e-4)


def test_torch_default_init_bounds():
    m = N.MetaLearner(50)
    p = m.init(KEY, jnp.zeros((1, 50)), jnp.zeros((1, 50)))["params"]
    for layer, fan_in in (("TorchDense_0", 100), ("TorchDense_1", 50)):
        bound = 1 / math.sqrt(fan_in)
        for name in ("kernel", "bias"):
            w = np.asarray(p[layer][name])
            assert np.abs(w).max() <= bound + 1e-7
            if w.size > 20:
                assert np.abs(w).max() > 0.8 * bound  # uniform over the whole range, not a narrow normal


@pytest.mark.parametrize("b,a", [(1, 6), (128, 6), (5, 1)])
def test_double_q_actor_shapes_and_bounds(b, a):
    z = jax.random.normal(KEY, (b, 100))
    act = jnp.zeros((b, a))
    q = N.DoubleQ(64)
    qp = q.init(KEY, z, act)
    out = q.apply(qp, z, act)
    chex.assert_shape(out, (2, b))
    assert not np.allclose(out[0], out[1])  # two independent heads
    conv = jax.random.normal(KEY, (b, 300)) * 10
    actor = N.ActorHead(a, 100, 64)
    ap = actor.init(KEY, conv)
    mean, log_std = actor.apply(ap, conv)
    chex.assert_shape([mean, log_std], (b, a))
    assert np.all((np.asarray(log_std) >= -10) & (np.asarray(log_std) <= 2))
    # actor Dense layers orthogonal
    w = np.asarray(ap["params"]["mlp"]["Dense_1"]["kernel"])
    np.testing.assert_allclose(w.T @ w, np.eye(64), atol=1e-4)
    np.testing.assert_array_equal(ap["params"]["mlp"]["Dense_1"]["bias"], 0)


@pytest.mark.parametrize("b", [1, 128])
def test_meta_dynamics_decoder_shapes(b):
    z = jax.random.normal(KEY, (b, 50))
    a = jnp.zeros((b, 6))
    f = N.MetaLearner(50)
    out = f.apply(f.init(KEY, z, z), z, z)
    chex.assert_shape(out, (b,))
    dyn = N.DynamicsModel(50, 512)
    mu, sigma = dyn.apply(dyn.init(KEY, z, a), z * 100, a)
    chex.assert_shape([mu, sigma], (b, 50))
    assert np.all((np.asarray(sigma) >= 1e-4) & (np.asarray(sigma) <= 10.0))
    dec = N.RewardDecoder(512)
    chex.assert_shape(dec.apply(dec.init(KEY, z), z), (b,))


def test_modules_against_numpy_reference():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(4, 50)).astype(np.float32)
    a = rng.uniform(-1, 1, size=(4, 3)).astype(np.float32)
    f = N.MetaLearner(16)
    fp = f.init(KEY, z, z)
    np.testing.assert_allclose(f.apply(fp, z, z[::-1]), np_ref.meta(np_ref.f64(fp), z, z[::-1]), rtol=1e-4, atol=1e-5)
    dyn = N.DynamicsModel(50, 32)
    dp = dyn.init(KEY, z, a)
    for got, want in zip(dyn.apply(dp, z, a), np_ref.dyn(np_ref.f64(dp), z, a)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    dec = N.RewardDecoder(32)
    decp = dec.init(KEY, z)
    np.testing.assert_allclose(dec.apply(decp, z), np_ref.decoder(np_ref.f64(decp), z), rtol=1e-4, atol=1e-5)


def test_adaptive_weight_and_weighted_embedding():
    eta = jnp.zeros(2)
    c = N.adaptive_weight(eta)
    assert float(c) == pytest.approx(0.5)
    eta = jnp.array([0.3, -1.2])
    c = float(N.adaptive_weight(eta))
    assert c == pytest.approx(np.exp(-1.2) / (np.exp(0.3) + np.exp(-1.2)), rel=1e-6)
    h = jax.random.normal(KEY, (7, 100))
    z = N.weighted_embedding(h, 1 - c, c, 50)
    chex.assert_shape(z, (7, 100))
    np.testing.assert_allclose(z[:, :50], (1 - c) * h[:, :50], rtol=1e-6)
    np.testing.assert_allclose(z[:, 50:], c * h[:, 50:], rtol=1e-6)
