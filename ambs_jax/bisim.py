"""Behavioural-similarity targets: closed-form W2 between diagonal Gaussians and the two bisimulation targets.

Both loss forms of docs/SPEC.md §1 live here, selected by `form` ("official" | "paper"):

    reward target    paper: |r_i - r_j|               official: Huber (smooth-L1, beta = 1) of r_i - r_j
    dynamics target  paper: W2(N(mu_i, s_i), N(mu_j, s_j))
                     official: gamma * mean_k sqrt((mu_ik - mu_jk)^2 + (s_ik - s_jk)^2)

sigma is always the standard deviation (not the variance).
"""
from __future__ import annotations

import jax.numpy as jnp


def w2_squared(mu_i, sigma_i, mu_j, sigma_j):
    """Squared 2-Wasserstein distance of diagonal Gaussians: ||mu_i - mu_j||^2 + ||sigma_i - sigma_j||^2.

    Inputs (..., D); output (...). Symmetric, zero on equal inputs.
    """
    return jnp.sum(jnp.square(mu_i - mu_j), axis=-1) + jnp.sum(jnp.square(sigma_i - sigma_j), axis=-1)


def w2(mu_i, sigma_i, mu_j, sigma_j):
    """2-Wasserstein distance of diagonal Gaussians, sqrt(w2_squared). Used as a (stopped) regression target."""
    return jnp.sqrt(w2_squared(mu_i, sigma_i, mu_j, sigma_j))


def huber(x, beta: float = 1.0):
    """PyTorch's smooth_l1 (elementwise): 0.5 x^2 / beta where |x| < beta, else |x| - 0.5 beta."""
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * jnp.square(x) / beta, ax - 0.5 * beta)


def reward_target(r_i, r_j, form: str):
    """Reward-difference target, (B,) -> (B,)."""
    if form == "paper":
        return jnp.abs(r_i - r_j)
    if form == "official":
        return huber(r_i - r_j)
    raise ValueError(f"unknown loss form {form!r}")


def dynamics_target(mu_i, sigma_i, mu_j, sigma_j, form: str, discount: float):
    """Dynamics-difference target between P-hat's predictions for s_i and s_j, (B, D) x 4 -> (B,)."""
    if form == "paper":
        return w2(mu_i, sigma_i, mu_j, sigma_j)
    if form == "official":
        per_dim = jnp.sqrt(jnp.square(mu_i - mu_j) + jnp.square(sigma_i - sigma_j))
        return discount * jnp.mean(per_dim, axis=-1)
    raise ValueError(f"unknown loss form {form!r}")
