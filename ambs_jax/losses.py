"""Every loss of SAC + AMBS, one function each: `(params, ...) -> (loss, aux)`.

    critic_target        docs/SPEC.md §3.2 / paper eq. 12-13   y = r + gamma * mean_views[min Q_bar(n, a') - alpha log pi(a'|n)]
    critic_loss          docs/SPEC.md §3.2 / paper eq. 12      Q1, Q2 on both views of s against y
    representation_loss  docs/SPEC.md §1, §3.3 / paper eq. 9   the meta-learner regression l(Theta), both loss forms
    model_loss           docs/SPEC.md §1 / paper eq. 14        P-hat's likelihood-style loss (+ reward decoder, official)
    actor_loss           docs/SPEC.md §3.4 / paper eq. 10      alpha log pi - min(Q1, Q2), critic encoder stopped
    alpha_loss           docs/SPEC.md §3.4 / paper eq. 11      alpha * stop(-log pi - H_bar)

`nets` is the `Networks` bundle of `ambs_jax.learner` (Flax modules; no parameters inside).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ambs_jax import bisim
from ambs_jax.networks import adaptive_weight, weighted_embedding

sg = jax.lax.stop_gradient


# ----------------------------------------------------------------------------------------------------------
# policy helpers
# ----------------------------------------------------------------------------------------------------------
def squashed_gaussian(mean, log_std, key):
    """Sample a = tanh(u), u ~ N(mean, exp(log_std)); log-prob with the tanh correction (B, A) -> (B, A), (B,)."""
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + noise * jnp.exp(log_std)
    a = jnp.tanh(u)
    log_prob = jnp.sum(-0.5 * jnp.square(noise) - log_std, axis=-1) - 0.5 * math.log(2 * math.pi) * mean.shape[-1]
    log_prob = log_prob - jnp.sum(jnp.log(jax.nn.relu(1.0 - jnp.square(a)) + 1e-6), axis=-1)
    return a, log_prob


def policy(nets, actor_params, conv, key):
    """Stochastic action and its log-prob from conv features (B, F)."""
    mean, log_std = nets.actor.apply(actor_params, conv)
    return squashed_gaussian(mean, log_std, key)


def encode(nets, enc_params, obs):
    """Online or target encoder: uint8 obs (N, H, W, C) -> (conv (N, F), h (N, 100))."""
    conv = nets.trunk.apply(enc_params["trunk"], obs)
    return conv, nets.head.apply(enc_params["head"], conv)


def part_weights(eta, cfg, c=None):
    """(w_r, w_d): the weights of the reward and dynamics parts, (1 - c, c) with c = softmax(eta)[1].

    c_mode "fixed" stops eta's gradient (c stays at its initial 0.5); "dbc" uses DBC's fixed (1, gamma).
    With `c` given (a dynamics weight already computed, e.g. stopped) eta is not read: the weights are (1 - c, c),
    or DBC's under c_mode "dbc".
    """
    if cfg.c_mode == "dbc":
        return jnp.float32(1.0), jnp.float32(cfg.discount)
    if c is None:
        c = adaptive_weight(eta if cfg.c_mode == "learned" else sg(eta))
    return 1.0 - c, c


def critic_input(h, eta, cfg):
    """The critic's input and the dynamics weight: [w_r phi_r, w_d phi_d] for a split embedding (AMBS), the
    embedding itself otherwise (SAC, DrQ, DBC, AMBS w/o c; the weight is then reported as nan-free 0)."""
    if not cfg.split_embedding:
        return h, jnp.float32(0.0)
    w_r, w_d = part_weights(eta, cfg)
    return weighted_embedding(h, w_r, w_d, cfg.reward_dim), w_d


def _flat(views):
    """(V, B, ...) -> (V * B, ...)."""
    return views.reshape((-1,) + views.shape[2:])


# ----------------------------------------------------------------------------------------------------------
# critic
# ----------------------------------------------------------------------------------------------------------
class TargetInputs(NamedTuple):
    """What the soft Bellman target reads (`critic_target`)."""

    encoder: Any  # the ONLINE encoder {"trunk", "head", "eta"}: its conv trunk feeds the actor
    target_encoder: Any  # {"trunk", "head", "eta"}
    target_q: Any  # the target double-Q heads
    actor: Any  # the actor's parameters
    log_alpha: jax.Array  # ()
    next_views: jax.Array  # (V, B, H, W, C) uint8 views of s'
    reward: jax.Array  # (B,)


def critic_target(nets, cfg, inputs: TargetInputs, key):
    """Soft Bellman target y (B,), no gradient, averaged over the V views of s' in `inputs.next_views`.

    a' ~ pi(.|n) uses the ONLINE conv trunk (the actor shares the critic's trunk); Q_bar uses the target
    encoder (conv, head, eta) and the target Q heads.
    """
    v, b = inputs.next_views.shape[:2]
    flat = _flat(inputs.next_views)
    conv_online = nets.trunk.apply(inputs.encoder["trunk"], flat)
    next_action, next_log_prob = policy(nets, inputs.actor, conv_online, key)
    _, h_bar = encode(nets, inputs.target_encoder, flat)
    z_bar, _ = critic_input(h_bar, inputs.target_encoder["eta"], cfg)
    q_bar = jnp.min(nets.critic.apply(inputs.target_q, z_bar, next_action), axis=0)
    value = q_bar - jnp.exp(inputs.log_alpha) * next_log_prob
    value = jnp.mean(value.reshape(v, b), axis=0)
    return sg(inputs.reward + cfg.discount * value)


def critic_loss(critic_params, nets, cfg, obs_views, action, target):
    """Double-Q regression on every view of s, buffer action. critic_params = {"encoder", "q"}.

    loss = 1/2 [MSE(Q1, y) + MSE(Q2, y)], each MSE over all V * B rows (as the released code: the views are
    concatenated into one batch; paper eq. 12's 1/2 (Q - y)^2 with the views averaged).
    Gradients reach the conv trunk, the Dense+LN head, eta and both Q heads.
    """
    v, b = obs_views.shape[:2]
    enc = critic_params["encoder"]
    _, h = encode(nets, enc, _flat(obs_views))
    z, c = critic_input(h, enc["eta"], cfg)
    q = nets.critic.apply(critic_params["q"], z, jnp.tile(action, (v, 1)))  # (2, V * B)
    err = q - jnp.tile(target, v)[None]
    loss = 0.5 * jnp.sum(jnp.mean(jnp.square(err), axis=-1))
    return loss, {"critic_loss": loss, "q1": jnp.mean(q[0]), "q2": jnp.mean(q[1]), "c": c, "h": sg(h[:b]),
                  "z": sg(z[:b])}


# ----------------------------------------------------------------------------------------------------------
# representation: meta-learners f_r, f_d and the dynamics model P-hat
# ----------------------------------------------------------------------------------------------------------
class RepresentationInputs(NamedTuple):
    """What the representation + model loss reads besides its parameters (`representation_loss`)."""

    eta: jax.Array  # (2,) the critic encoder's eta: c = softmax(eta)[1], stopped
    actor: Any  # the actor's parameters (the official form's target action)
    obs_views: jax.Array  # (2, B, H, W, C) views v1, v2 of s
    next_obs: jax.Array  # (B, H, W, C) view n1 of s'
    action: jax.Array  # (B, A) buffer actions
    reward: jax.Array  # (B,)
    perm: jax.Array  # (B,) int: the j paired with each i


def representation_loss(rep_params, nets, cfg, inputs: RepresentationInputs, key):
    """0.5 * l(Theta) + 0.01 * model loss (official) or l(Theta) + model loss (paper); one backward pass.

    rep_params = {"encoder": {"trunk", "head"}, "model": {"f_r", "f_d", "dyn", "decoder"}}; `inputs` the views,
    the transition, the permutation and eta; `key` the model loss's sample.

    Targets are under stop-gradient; c = softmax(eta)[1] is stopped (eta is not an argument of the gradient).
    l(Theta) terms (i = batch order, j = perm):
        (1-c) [f_r(phi_r(s_i^1), phi_r(s_j^1)) - R_ij]^2 + c [f_d(phi_d(s_i^1), phi_d(s_j^1)) - D_ij]^2
      + (1-c) [f_r(x_j, phi_r(s_i^2)) - R_ij]^2          + c [f_d(y_j, phi_d(s_i^2)) - D_ij]^2
    with (x_j, y_j) = phi(s_j^2) in the paper form and phi(s_j^1) in the official form. In the official form each
    f is squared and the weight multiplies inside the square: (c f - c target)^2, and the reduction is the
    released code's: 1/2 mean over the 2B pairs of the reward terms + 1/2 mean over the 2B pairs of the dynamics
    terms (= 1/4 of the per-sample sum of the four terms). The paper form is the plain batch mean of eq. 9.
    """
    form = cfg.loss_form
    enc, model = rep_params["encoder"], rep_params["model"]
    action, reward, perm = inputs.action, inputs.reward, inputs.perm
    c = sg(part_weights(inputs.eta, cfg)[1])
    ld = cfg.latent_dim

    b = inputs.obs_views.shape[1]
    conv = nets.trunk.apply(enc["trunk"], _flat(inputs.obs_views))
    if not cfg.representation_trunk_grad:  # the diagnosis variant: these losses train the Dense+LN head only
        conv = sg(conv)
    h = nets.head.apply(enc["head"], conv)
    h1, h2 = h[:b], h[b:]
    if cfg.representation == "dbc":
        rep, aux = dbc_loss(model, nets, cfg, h1, perm, reward, action)
        target_action = None
    elif form == "official":
        mean, _ = nets.actor.apply(inputs.actor, sg(conv[:b]))
        target_action = sg(jnp.tanh(mean))  # the policy's deterministic action at s_i (view 1)
    else:
        target_action = action  # the buffer action a_i
    if cfg.representation == "ambs":
        rep, aux = meta_learner_loss(model, nets, cfg, c, h1, h2, perm, reward, target_action)

    _, h_next = encode(nets, enc, inputs.next_obs)
    next_latent = sg(h_next[:, -ld:])  # phi_d(s'^1): online encoder, stopped
    zd1 = h1[:, -ld:]
    m_loss, m_aux = model_loss(model, nets, cfg, zd1 if form == "official" else sg(zd1), action, next_latent,
                               reward, key)
    if form == "official":
        total = cfg.representation_weight * rep + cfg.model_weight * m_loss
    else:
        total = rep + m_loss
    return total, {**aux, **m_aux}


def meta_learner_loss(model_params, nets, cfg, c, h1, h2, perm, reward, target_action):
    """l(Theta) of eq. 9 from the embeddings h1 = phi(s^1), h2 = phi(s^2) (B, D) and the weight c (stopped).

    The dynamics target uses P-hat(phi_d(s_i^1), target_action_i) under stop-gradient. Ablations: distance
    "l1" replaces f(x, y) by ||x - y||_1 ("w/o f"); an unsplit embedding uses ONE meta-learner (f_r) on the
    whole phi regressing the summed target R + D ("w/o c"); c_mode "dbc" weighs the parts (1, gamma).
    """
    form = cfg.loss_form
    rd = cfg.reward_dim
    split = cfg.split_embedding
    w_r, w_d = part_weights(None, cfg, c=c)
    zd1 = h1[:, rd:] if split else h1

    mu, sigma = nets.dyn.apply(model_params["dyn"], sg(zd1), sg(target_action))
    r_target = sg(bisim.reward_target(reward, reward[perm], form))
    d_target = sg(bisim.dynamics_target(mu, sigma, mu[perm], sigma[perm], form, cfg.discount))

    def f(name, x, y):
        if cfg.distance == "l1":
            return jnp.sum(jnp.abs(x - y), axis=-1)
        out = getattr(nets, name).apply(model_params[name], x, y)
        return jnp.square(out) if form == "official" else out

    if form == "official":
        sq = lambda w, f_, t: jnp.square(w * f_ - w * t)  # noqa: E731
    else:
        sq = lambda w, f_, t: w * jnp.square(f_ - t)  # noqa: E731

    def second(z1, z2):  # the "symmetric" half's first argument: phi(s_j^1) official, phi(s_j^2) paper
        return (z1 if form == "official" else z2)[perm]

    if split:
        zr1, zr2, zd2 = h1[:, :rd], h2[:, :rd], h2[:, rd:]
        fr1, fd1 = f("f_r", zr1, zr1[perm]), f("f_d", zd1, zd1[perm])
        fr2, fd2 = f("f_r", second(zr1, zr2), zr2), f("f_d", second(zd1, zd2), zd2)
        per_sample = (sq(w_r, fr1, r_target) + sq(w_d, fd1, d_target)
                      + sq(w_r, fr2, r_target) + sq(w_d, fd2, d_target))
        norms = {"phi_r_norm": jnp.mean(jnp.abs(zr1)),  # mean |phi_r| (the paper's norm plot)
                 "phi_d_norm": jnp.mean(jnp.abs(zd1)),
                 "f_r": 0.5 * jnp.mean(fr1 + fr2), "f_d": 0.5 * jnp.mean(fd1 + fd2)}
        scale = 0.25  # official: 1/2 mean over 2B of the reward terms + 1/2 mean over 2B of the dynamics terms
    else:
        target = r_target + d_target
        f1, f2 = f("f_r", h1, h1[perm]), f("f_r", second(h1, h2), h2)
        per_sample = sq(1.0, f1, target) + sq(1.0, f2, target)
        norms = {"phi_norm": jnp.mean(jnp.abs(h1)), "f": 0.5 * jnp.mean(f1 + f2)}
        scale = 0.5
    rep = jnp.mean(per_sample) * (scale if form == "official" else 1.0)
    aux = {"representation_loss": rep, "reward_target": jnp.mean(r_target), "dynamics_target": jnp.mean(d_target),
           **norms}
    return rep, aux


def dbc_loss(model_params, nets, cfg, h, perm, reward, action):
    """DBC (Zhang et al. 2021): mean[(||phi_i - phi_j||_1 - |r_i - r_j| - gamma W2(P-hat_i, P-hat_j))^2].

    P-hat takes the stopped embedding and the buffer action; the target is stopped.
    """
    mu, sigma = nets.dyn.apply(model_params["dyn"], sg(h), action)
    target = sg(jnp.abs(reward - reward[perm]) + cfg.discount * bisim.w2(mu, sigma, mu[perm], sigma[perm]))
    dist = jnp.sum(jnp.abs(h - h[perm]), axis=-1)
    loss = jnp.mean(jnp.square(dist - target))
    return loss, {"representation_loss": loss, "bisim_target": jnp.mean(target), "latent_l1": jnp.mean(dist),
                  "phi_norm": jnp.mean(jnp.abs(h))}


def model_loss(model_params, nets, cfg, latent, action, next_latent, reward, key):
    """Dynamics-model loss given phi_d(s) (B, 50), a (B, A) and the stopped target phi_d(s') (B, 50).

    paper (eq. 14):  mean[((phi_d(s') - mu) / (2 sigma))^2]
    official:        mean[0.5 ((phi_d(s') - mu) / (2 sigma))^2 + log sigma] + MSE(decoder(z), r),  z ~ P-hat
                     (reparameterised sample; the released code halves mu and the target before dividing by sigma)
    """
    mu, sigma = nets.dyn.apply(model_params["dyn"], latent, action)
    if cfg.loss_form == "paper":
        loss = jnp.mean(jnp.square((next_latent - mu) / (2.0 * sigma)))
        return loss, {"model_loss": loss, "model_sigma": jnp.mean(sigma)}
    diff = (mu - next_latent) / (2.0 * sigma)
    transition = jnp.mean(0.5 * jnp.square(diff) + jnp.log(sigma))
    sample = mu + sigma * jax.random.normal(key, mu.shape, mu.dtype)
    decoded = nets.decoder.apply(model_params["decoder"], sample)
    reward_mse = jnp.mean(jnp.square(decoded - reward))
    loss = transition + reward_mse
    return loss, {"model_loss": loss, "transition_loss": transition, "reward_decoder_loss": reward_mse,
                  "model_sigma": jnp.mean(sigma)}


# ----------------------------------------------------------------------------------------------------------
# diagnostics (metrics only: nothing here changes a parameter)
# ----------------------------------------------------------------------------------------------------------
def embedding_spread(h, cfg):
    """How much the embedding varies across the batch: the std over states of each dimension, averaged over
    dimensions, per part of a split embedding (phi_r, phi_d) or of the whole one. Near 0: collapse."""
    std = jnp.std(h, axis=0)
    if not cfg.split_embedding:
        return {"emb_batch_std": jnp.mean(std)}
    return {"phi_r_batch_std": jnp.mean(std[:cfg.reward_dim]), "phi_d_batch_std": jnp.mean(std[cfg.reward_dim:])}


def q_action_spread(nets, q_params, z, key, n_actions: int = 8):
    """min(Q1, Q2) at `n_actions` uniform random actions per state: its std over the actions, averaged over the
    states of z (B, D), and its std over the states (at the same actions), for comparison. A critic that cannot
    tell actions apart at a state gives the actor nothing to follow."""
    b = z.shape[0]
    a = jax.random.uniform(key, (n_actions, b, nets.actor.action_dim), jnp.float32, -1.0, 1.0)
    zz = jnp.broadcast_to(z[None], (n_actions,) + z.shape).reshape(n_actions * b, -1)
    q = jnp.min(nets.critic.apply(q_params, zz, a.reshape(n_actions * b, -1)), axis=0).reshape(n_actions, b)
    return {"q_action_std": jnp.mean(jnp.std(q, axis=0)), "q_state_std": jnp.mean(jnp.std(q, axis=1))}


# ----------------------------------------------------------------------------------------------------------
# actor and temperature
# ----------------------------------------------------------------------------------------------------------
def actor_loss(actor_params, nets, cfg, conv, z_critic, q_params, log_alpha, key):
    """mean(alpha log pi(a|s) - min(Q1, Q2)(s, a)), a ~ pi; conv features and the critic's input are stopped,
    only the actor's own parameters get gradients (alpha stopped too)."""
    action, log_prob = policy(nets, actor_params, sg(conv), key)
    q = jnp.min(nets.critic.apply(q_params, sg(z_critic), action), axis=0)
    alpha = sg(jnp.exp(log_alpha))
    loss = jnp.mean(alpha * log_prob - q)
    return loss, {"actor_loss": loss, "log_prob": log_prob, "entropy": -jnp.mean(log_prob)}


def alpha_loss(log_alpha, log_prob, target_entropy):
    """Temperature loss on log alpha: mean(alpha * stop(-log pi - H_bar))."""
    loss = jnp.mean(jnp.exp(log_alpha) * sg(-log_prob - target_entropy))
    return loss, {"alpha_loss": loss}
