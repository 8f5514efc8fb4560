"""SLAC's latent model objective (Lee et al. 2020, §4 and App. A-B): the sequence ELBO over a window.

Generative model (z_t = [z1_t, z2_t]; t = 1 .. L + 1 frames, a_t and r_t for t = 1 .. L):
    z1_1 ~ N(0, I)                  z2_1 ~ p(z2_1 | z1_1)
    z1_{t+1} ~ p(z1_{t+1} | z2_t, a_t)                z2_{t+1} ~ p(z2_{t+1} | z1_{t+1}, z2_t, a_t)
    x_t ~ N(D(z_t), sigma_x^2 I) (sigma_x fixed)      r_t ~ N(mu_r(z_t, a_t, z_{t+1}), sigma_r(.)^2)
Posterior (filtering): q(z1_1 | x_1), q(z1_{t+1} | x_{t+1}, z2_t, a_t); z2's posterior IS the prior's conditional
(shared network), so its KL term is zero and only z1's KL is left:
    ELBO = sum_{t=1}^{L+1} log p(x_t | z_t) + sum_{t=1}^{L} log p(r_t | z_t, a_t, z_{t+1})
           - sum_{t=1}^{L+1} KL(q(z1_t | .) || p(z1_t | .))
with z ~ q sampled by reparameterisation and the KLs analytic (diagonal Gaussians); the model loss is -ELBO
averaged over the batch (summed over time and dimensions, as the authors' code).

All functions are pure; `nets` is `model.make_networks(...)`, `params` the TrainState's `model` dict.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(x, mean, std, axes=-1):
    """log N(x; mean, diag(std^2)), summed over `axes` (an int or a tuple of trailing axes)."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * jnp.square(z) - jnp.log(std) - 0.5 * LOG_2PI, axis=axes)


def kl_diag_gaussians(mean_q, std_q, mean_p, std_p):
    """KL(N(mean_q, std_q^2) || N(mean_p, std_p^2)) of diagonal Gaussians, summed over the last axis."""
    var_ratio = jnp.square(std_q / std_p)
    t = jnp.square((mean_q - mean_p) / std_p)
    return 0.5 * jnp.sum(var_ratio + t - 1.0 - jnp.log(var_ratio), axis=-1)


class Posterior(NamedTuple):
    """The filtered posterior of a window, each (B, T, .) with T = L + 1: samples z1, z2; q(z1_t | .)'s mean and
    std; the prior p(z1_t | .)'s mean and std at the posterior's z2_{t-1} (N(0, I) at t = 1)."""

    z1: jax.Array
    z2: jax.Array
    q_mean: jax.Array
    q_std: jax.Array
    p_mean: jax.Array
    p_std: jax.Array

    @property
    def z(self):
        return jnp.concatenate([self.z1, self.z2], axis=-1)


def _sample(key, mean, std):
    return mean + std * jax.random.normal(key, mean.shape, mean.dtype)


def filter_posterior(nets, params, features, actions, key) -> Posterior:
    """Sample z_{1:L+1} ~ q given the frames' features (B, L + 1, F) and actions (B, L, A): a lax.scan over t,
    unrolled (L is 8), since on a GPU a rolled one is a while loop whose predicate the host reads back every
    iteration (docs/SLAC.md)."""
    chex.assert_rank([features, actions], 3)
    b, t_len, _ = features.shape
    chex.assert_shape(actions, (b, t_len - 1, None))
    k1, k2, k_scan = jax.random.split(key, 3)
    q_mean, q_std = nets.q_z1_first.apply(params["q_z1_first"], features[:, 0])
    z1 = _sample(k1, q_mean, q_std)
    z2 = _sample(k2, *nets.p_z2_first.apply(params["p_z2_first"], z1))
    first = (z1, z2, q_mean, q_std, jnp.zeros_like(q_mean), jnp.ones_like(q_std))

    def step(z2_prev, xs):
        feat, act, k = xs
        ka, kb = jax.random.split(k)
        p_mean, p_std = nets.p_z1.apply(params["p_z1"], z2_prev, act)
        qm, qs = nets.q_z1.apply(params["q_z1"], feat, z2_prev, act)
        z1_t = _sample(ka, qm, qs)
        z2_t = _sample(kb, *nets.p_z2.apply(params["p_z2"], z1_t, z2_prev, act))
        return z2_t, (z1_t, z2_t, qm, qs, p_mean, p_std)

    keys = jax.random.split(k_scan, t_len - 1)
    time_major = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    _, rest = jax.lax.scan(step, z2, (time_major(features[:, 1:]), time_major(actions), keys), unroll=True)
    parts = [jnp.concatenate([f[:, None], time_major(r)], axis=1) for f, r in zip(first, rest)]
    post = Posterior(*parts)
    chex.assert_shape([post.z1, post.q_mean, post.q_std, post.p_mean, post.p_std], (b, t_len, q_mean.shape[-1]))
    chex.assert_shape(post.z2, (b, t_len, z2.shape[-1]))
    return post


class ElboTerms(NamedTuple):
    """Per-sequence terms (B, T) or (B, L): the image and reward log-likelihoods and z1's KL at each step."""

    image_ll: jax.Array
    reward_ll: jax.Array
    kl: jax.Array

    @property
    def elbo(self):
        """(B,): the window's ELBO."""
        return self.image_ll.sum(-1) + self.reward_ll.sum(-1) - self.kl.sum(-1)


def elbo_terms(frames, x_mean, x_std, rewards, r_mean, r_std, post: Posterior) -> ElboTerms:
    """The ELBO's terms from the model's outputs: frames and x_mean (B, T, S, S, 3) (x_std a scalar), rewards
    (B, L) with r_mean, r_std (B, L), and the posterior's z1 Gaussians (B, T, d1)."""
    b, t_len = frames.shape[:2]
    chex.assert_equal_shape([frames, x_mean])
    chex.assert_shape([rewards, r_mean, r_std], (b, t_len - 1))
    image_ll = gaussian_log_prob(frames, x_mean, x_std, axes=(-3, -2, -1))
    reward_ll = gaussian_log_prob(rewards[..., None], r_mean[..., None], r_std[..., None])
    kl = kl_diag_gaussians(post.q_mean, post.q_std, post.p_mean, post.p_std)
    chex.assert_shape([image_ll, kl], (b, t_len))
    return ElboTerms(image_ll, reward_ll, kl)


def model_loss(nets, params, frames, actions, rewards, x_std: float, key):
    """-ELBO averaged over the batch, for float frames (B, L + 1, S, S, 3) in [0, 1], actions (B, L, A), rewards
    (B, L). Returns (loss, (metrics, the posterior, the features))."""
    features = nets.encoder.apply(params["encoder"], frames)
    post = filter_posterior(nets, params, features, actions, key)
    z = post.z
    x_mean = nets.decoder.apply(params["decoder"], z)
    r_mean, r_std = nets.reward.apply(params["reward"], z[:, :-1], actions, z[:, 1:])
    terms = elbo_terms(frames, x_mean, x_std, rewards, r_mean[..., 0], r_std[..., 0], post)
    loss = -jnp.mean(terms.elbo)
    metrics = {"model_loss": loss, "image_log_lik": jnp.mean(terms.image_ll.sum(-1)),
               "reward_log_lik": jnp.mean(terms.reward_ll.sum(-1)), "kl_z1": jnp.mean(terms.kl.sum(-1)),
               "reward_mse": jnp.mean(jnp.square(r_mean[..., 0] - rewards))}
    return loss, (metrics, post, features)
