"""Every loss against a float64 NumPy re-implementation, both loss forms, on a fixed small batch."""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import learner, losses
from tests import np_ref
from tests.conftest import synthetic_batch, tiny_config

OBS = (20, 20, 9)
A = 3
B = 6


def setup(form="official"):
    cfg = tiny_config(loss_form=form, num_filters=4, num_conv_layers=2, hidden_dim=16)
    state = learner.create(cfg, OBS, A, jax.random.PRNGKey(1))
    # random eta / biases so nothing hides behind zeros or c = 0.5
    state = state.replace(encoder={**state.encoder, "eta": jnp.array([0.4, -0.3])})
    batch = synthetic_batch(B, OBS, A, seed=3)
    return cfg, state, batch


def np_policy(actor_p, conv, noise):
    mean, log_std = np_ref.actor(actor_p, conv)
    u = mean + noise * np.exp(log_std)
    a = np.tanh(u)
    logp = np.sum(-0.5 * noise**2 - log_std, -1) - 0.5 * math.log(2 * math.pi) * mean.shape[-1]
    logp -= np.sum(np.log(np.maximum(1 - a**2, 0) + 1e-6), -1)
    return a, logp


def np_encode(enc, obs):
    conv = np_ref.trunk(enc["trunk"], obs)
    return conv, np_ref.head(enc["head"], conv)


def np_weighted(h, eta):
    c = np_ref.softmax(eta)[1]
    return np.concatenate([(1 - c) * h[:, :50], c * h[:, 50:]], -1), c


def test_critic_target_and_loss_match_numpy():
    cfg, state, batch = setup()
    nets = state.nets
    key = jax.random.PRNGKey(7)
    views = jnp.stack([batch.next_obs, batch.next_obs[::-1]])
    y = losses.critic_target(nets, cfg, losses.TargetInputs(state.encoder, state.target_encoder,
                                                            state.target_critic["q"], state.actor, state.log_alpha,
                                                            views, batch.reward), key)
    chex.assert_shape(y, (B,))
    enc, tenc = np_ref.f64(state.encoder), np_ref.f64(state.target_encoder)
    flat = np.concatenate([np.asarray(batch.next_obs), np.asarray(batch.next_obs)[::-1]])
    noise = np.asarray(jax.random.normal(key, (2 * B, A)), np.float64)
    a2, logp = np_policy(np_ref.f64(state.actor), np_ref.trunk(enc["trunk"], flat), noise)
    z_bar, _ = np_weighted(np_encode(tenc, flat)[1], tenc["eta"])
    v = np_ref.double_q(np_ref.f64(state.target_critic["q"]), z_bar, a2).min(0) - 0.1 * logp
    y_ref = np.asarray(batch.reward, np.float64) + 0.99 * v.reshape(2, B).mean(0)
    np.testing.assert_allclose(y, y_ref, rtol=1e-4, atol=1e-4)

    obs_views = jnp.stack([batch.obs, batch.obs[:, ::-1]])
    loss, aux = losses.critic_loss({"encoder": state.encoder, "q": state.critic["q"]}, nets, cfg, obs_views,
                                   batch.action, y)
    chex.assert_shape(loss, ())
    flat = np.concatenate([np.asarray(batch.obs), np.asarray(batch.obs)[:, ::-1]])
    z, c = np_weighted(np_encode(enc, flat)[1], enc["eta"])
    q = np_ref.double_q(np_ref.f64(state.critic["q"]), z, np.tile(np.asarray(batch.action, np.float64), (2, 1)))
    yy = np.tile(np.asarray(y, np.float64), 2)
    ref = 0.5 * (np.mean((q[0] - yy) ** 2) + np.mean((q[1] - yy) ** 2))
    np.testing.assert_allclose(loss, ref, rtol=1e-4)
    assert float(aux["c"]) == pytest.approx(c, rel=1e-6)


@pytest.mark.parametrize("form", ["official", "paper"])
def test_meta_learner_loss_matches_numpy(form):
    cfg, state, batch = setup(form)
    rng = np.random.default_rng(5)
    h1, h2 = rng.normal(size=(2, B, 100)).astype(np.float32)
    target_action = rng.uniform(-1, 1, (B, A)).astype(np.float32)
    perm = np.array([3, 0, 5, 1, 2, 4])
    c = 0.37
    loss, aux = losses.meta_learner_loss(state.model, state.nets, cfg, jnp.float32(c), jnp.asarray(h1),
                                         jnp.asarray(h2), jnp.asarray(perm), batch.reward, jnp.asarray(target_action))
    chex.assert_shape(loss, ())
    ref = np_ref.meta_learner_loss(np_ref.f64(state.model), form, c, h1.astype(np.float64), h2.astype(np.float64),
                                   perm, np.asarray(batch.reward, np.float64), target_action.astype(np.float64))
    np.testing.assert_allclose(loss, ref, rtol=2e-4)


def test_loss_forms_differ():
    _, state, batch = setup()
    rng = np.random.default_rng(5)
    h1, h2 = [jnp.asarray(x) for x in rng.normal(size=(2, B, 100)).astype(np.float32)]
    args = (jnp.float32(0.4), h1, h2, jnp.asarray(np.roll(np.arange(B), 1)), batch.reward, batch.action)
    off, _ = losses.meta_learner_loss(state.model, state.nets, tiny_config(loss_form="official"), *args)
    pap, _ = losses.meta_learner_loss(state.model, state.nets, tiny_config(loss_form="paper"), *args)
    assert abs(float(off) - float(pap)) > 1e-3


@pytest.mark.parametrize("form", ["official", "paper"])
def test_model_loss_matches_numpy(form):
    cfg, state, batch = setup(form)
    rng = np.random.default_rng(6)
    latent, nxt = rng.normal(size=(2, B, 50)).astype(np.float32)
    key = jax.random.PRNGKey(9)
    loss, aux = losses.model_loss(state.model, state.nets, cfg, jnp.asarray(latent), batch.action, jnp.asarray(nxt),
                                  batch.reward, key)
    chex.assert_shape(loss, ())
    noise = np.asarray(jax.random.normal(key, (B, 50)), np.float64)
    ref = np_ref.model_loss(np_ref.f64(state.model), form, latent.astype(np.float64),
                            np.asarray(batch.action, np.float64), nxt.astype(np.float64),
                            np.asarray(batch.reward, np.float64), noise)
    np.testing.assert_allclose(loss, ref, rtol=1e-4)


@pytest.mark.parametrize("form", ["official", "paper"])
def test_representation_loss_composes_weights_and_stops_gradients(form):
    """total = 0.5 l + 0.01 model (official) / l + model (paper), with the next-state target a constant."""
    cfg, state, batch = setup(form)
    nets = state.nets
    perm = jnp.asarray(np.roll(np.arange(B), 2))
    key = jax.random.PRNGKey(3)
    views = jnp.stack([batch.obs, batch.obs[:, :, ::-1]])
    rep_params = {"encoder": {"trunk": state.encoder["trunk"], "head": state.encoder["head"]}, "model": state.model}
    eta = state.encoder["eta"]
    c = jax.nn.softmax(eta)[1]
    next_latent = losses.encode(nets, rep_params["encoder"], batch.next_obs)[1][:, 50:]  # a constant here

    def reference(p):
        conv, h = losses.encode(nets, p["encoder"], views.reshape((-1,) + OBS))
        h1, h2 = h[:B], h[B:]
        if form == "official":
            ta = jnp.tanh(nets.actor.apply(state.actor, jax.lax.stop_gradient(conv[:B]))[0])
        else:
            ta = batch.action
        rep, _ = losses.meta_learner_loss(p["model"], nets, cfg, c, h1, h2, perm, batch.reward, ta)
        zd1 = h1[:, 50:] if form == "official" else jax.lax.stop_gradient(h1[:, 50:])
        m, _ = losses.model_loss(p["model"], nets, cfg, zd1, batch.action, next_latent, batch.reward, key)
        return 0.5 * rep + 0.01 * m if form == "official" else rep + m

    def lib(p):
        inputs = losses.RepresentationInputs(eta, state.actor, views, batch.next_obs, batch.action, batch.reward,
                                             perm)
        return losses.representation_loss(p, nets, cfg, inputs, key)[0]

    np.testing.assert_allclose(lib(rep_params), reference(rep_params), rtol=1e-5)
    g_lib, g_ref = jax.grad(lib)(rep_params), jax.grad(reference)(rep_params)
    # identical gradients: no gradient reaches the encoder through phi_d(s') (the reference holds it constant)
    for a, b in zip(jax.tree_util.tree_leaves(g_lib), jax.tree_util.tree_leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)
    assert float(jnp.abs(g_lib["encoder"]["trunk"]["params"]["Conv_0"]["kernel"]).sum()) > 0


def test_actor_and_alpha_losses_match_numpy():
    cfg, state, batch = setup()
    nets = state.nets
    key = jax.random.PRNGKey(11)
    conv, h = losses.encode(nets, state.encoder, batch.obs)
    z, _ = losses.critic_input(h, state.encoder["eta"], cfg)
    loss, aux = losses.actor_loss(state.actor, nets, cfg, conv, z, state.critic["q"], state.log_alpha, key)
    chex.assert_shape([loss, aux["log_prob"]], [(), (B,)])
    noise = np.asarray(jax.random.normal(key, (B, A)), np.float64)
    a, logp = np_policy(np_ref.f64(state.actor), np.asarray(conv, np.float64), noise)
    q = np_ref.double_q(np_ref.f64(state.critic["q"]), np.asarray(z, np.float64), a).min(0)
    np.testing.assert_allclose(loss, np.mean(0.1 * logp - q), rtol=1e-4)
    np.testing.assert_allclose(aux["log_prob"], logp, rtol=1e-4, atol=1e-4)
    la = jnp.float32(np.log(0.3))
    al, _ = losses.alpha_loss(la, aux["log_prob"], -3.0)
    np.testing.assert_allclose(al, np.mean(0.3 * (-logp + 3.0)), rtol=1e-4)
    # the gradient on log alpha is alpha * mean(-log pi - H_bar) (the log pi factor is stopped)
    g = jax.grad(lambda x: losses.alpha_loss(x, aux["log_prob"], -3.0)[0])(la)
    np.testing.assert_allclose(g, 0.3 * np.mean(-logp + 3.0), rtol=1e-4)
