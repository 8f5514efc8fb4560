"""The SAC + AMBS learner: `TrainState`, `create`, the ONE jitted `update`, and `act`.

`update(state, batch)` runs SPEC §3 in the released code's order:
    1. augment   four independent random shifts: v1, v2 of s and n1, n2 of s'
    2. critic    y from the target encoder + target Q heads (actor on the online trunk), then Q1, Q2 on v1, v2;
                 gradients into trunk, head, eta, Q heads; clip 40; the critic's Adam
    3. represent recompute phi with the just-updated encoder; 0.5 l(Theta) + 0.01 model loss (official);
                 the encoder's OWN Adam (trunk + head) and the model Adam (f_r, f_d, P-hat, decoder)
    4. actor     every `actor_update_every` updates: actor on v1 (conv stopped), clip 40; temperature
    5. targets   every `target_update_every` updates: Q heads tau 0.01, whole encoder (incl. eta) tau 0.05
"""
from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from ambs_jax import augment, losses
from ambs_jax.config import LearnerConfig
from ambs_jax.networks import (
    ActorHead,
    ConvTrunk,
    DoubleQ,
    DynamicsModel,
    EmbeddingHead,
    MetaLearner,
    RewardDecoder,
)

Params = Any


class Networks(NamedTuple):
    """The Flax modules of one agent (structure only, no parameters)."""

    trunk: nn.Module
    head: nn.Module
    critic: nn.Module
    actor: nn.Module
    f_r: nn.Module
    f_d: nn.Module
    dyn: nn.Module
    decoder: nn.Module


def make_networks(cfg: LearnerConfig, action_dim: int) -> Networks:
    return Networks(
        trunk=ConvTrunk(cfg.num_filters, cfg.num_conv_layers, dtype=jnp.dtype(cfg.conv_dtype)),
        head=EmbeddingHead(cfg.embedding_dim, cfg.layer_norm_eps),
        critic=DoubleQ(cfg.hidden_dim),
        actor=ActorHead(
            action_dim,
            cfg.embedding_dim,
            cfg.hidden_dim,
            cfg.actor_embedding_scale,
            cfg.actor_log_std_min,
            cfg.actor_log_std_max,
            cfg.layer_norm_eps,
        ),
        f_r=MetaLearner(cfg.meta_hidden_dim),
        f_d=MetaLearner(cfg.meta_hidden_dim),
        dyn=DynamicsModel(cfg.latent_dim, cfg.model_hidden_dim, cfg.model_sigma_min, cfg.model_sigma_max,
                          cfg.layer_norm_eps),
        decoder=RewardDecoder(cfg.model_hidden_dim, cfg.layer_norm_eps),
    )


class Batch(struct.PyTreeNode):
    """A replay batch: obs / next_obs uint8 (B, H, W, C); action (B, A) float32; reward (B,) float32."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array


# ----------------------------------------------------------------------------------------------------------
# optimisers (pure functions of the config, rebuilt at trace time)
# ----------------------------------------------------------------------------------------------------------
def _adam(lr, cfg, clip=None, b1=None):
    adam = optax.adam(lr, b1=cfg.adam_beta1 if b1 is None else b1, b2=cfg.adam_beta2)
    return optax.chain(optax.clip_by_global_norm(clip), adam) if clip else adam


def critic_optimizer(cfg):
    return _adam(cfg.critic_lr, cfg, clip=cfg.grad_clip_norm)


def encoder_optimizer(cfg):
    return _adam(cfg.encoder_lr, cfg)


def model_optimizer(cfg):
    return _adam(cfg.model_lr, cfg)


def actor_optimizer(cfg):
    return _adam(cfg.actor_lr, cfg, clip=cfg.grad_clip_norm)


def alpha_optimizer(cfg):
    return _adam(cfg.alpha_lr, cfg, b1=cfg.alpha_beta1)


# ----------------------------------------------------------------------------------------------------------
# state
# ----------------------------------------------------------------------------------------------------------
class TrainState(struct.PyTreeNode):
    """Everything the learner owns, one immutable pytree.

    encoder        {"trunk", "head", "eta"}: the critic's encoder; eta (2,) gives c = softmax(eta)[1]
    critic         {"q"}: the double Q heads
    actor          the actor's own Dense+LN head and MLP (its conv trunk is the critic's, stopped)
    model          {"f_r", "f_d", "dyn", "decoder"}
    target_encoder, target_critic: soft-updated copies
    *_opt          optimiser states; the encoder has TWO: inside critic_opt (critic loss) and encoder_opt
                   (representation loss, trunk + head only)
    """

    step: jax.Array  # number of updates done (int32)
    rng: jax.Array
    encoder: Params
    critic: Params
    actor: Params
    model: Params
    log_alpha: jax.Array
    target_encoder: Params
    target_critic: Params
    critic_opt: Any
    encoder_opt: Any
    model_opt: Any
    actor_opt: Any
    alpha_opt: Any
    last_actor_metrics: Any  # actor/temperature metrics of the latest actor update
    cfg: LearnerConfig = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)
    obs_shape: tuple = struct.field(pytree_node=False)

    @property
    def nets(self) -> Networks:
        return make_networks(self.cfg, self.action_dim)

    @property
    def target_entropy(self) -> float:
        return -float(self.action_dim) if self.cfg.target_entropy is None else self.cfg.target_entropy


def create(cfg: LearnerConfig, obs_shape: tuple, action_dim: int, key: jax.Array) -> TrainState:
    """Initialise every parameter, target and optimiser state. obs_shape = (H, W, C) of uint8 observations."""
    cfg.validate()
    nets = make_networks(cfg, action_dim)
    keys = jax.random.split(key, 9)
    obs = jnp.zeros((1,) + tuple(obs_shape), jnp.uint8)
    act = jnp.zeros((1, action_dim), jnp.float32)
    trunk = nets.trunk.init(keys[0], obs)
    conv = nets.trunk.apply(trunk, obs)
    head = nets.head.init(keys[1], conv)
    encoder = {"trunk": trunk, "head": head, "eta": jnp.zeros((2,), jnp.float32)}
    z = jnp.zeros((1, cfg.embedding_dim), jnp.float32)
    zr = jnp.zeros((1, cfg.reward_dim if cfg.split_embedding else cfg.embedding_dim), jnp.float32)
    zd = jnp.zeros((1, cfg.latent_dim), jnp.float32)
    critic = {"q": nets.critic.init(keys[2], z, act)}
    actor = nets.actor.init(keys[3], conv)
    model = {
        "f_r": nets.f_r.init(keys[4], zr, zr),
        "f_d": nets.f_d.init(keys[5], zd, zd),
        "dyn": nets.dyn.init(keys[6], zd, act),
        "decoder": nets.decoder.init(keys[7], zd),
    }
    log_alpha = jnp.asarray(jnp.log(cfg.init_temperature), jnp.float32)
    copy = lambda t: jax.tree_util.tree_map(jnp.array, t)  # noqa: E731  (fresh buffers: targets never alias)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        rng=keys[8],
        encoder=encoder,
        critic=critic,
        actor=actor,
        model=model,
        log_alpha=log_alpha,
        target_encoder=copy(encoder),
        target_critic=copy(critic),
        critic_opt=critic_optimizer(cfg).init({"encoder": encoder, "q": critic["q"]}),
        encoder_opt=encoder_optimizer(cfg).init({"trunk": trunk, "head": head}),
        model_opt=model_optimizer(cfg).init(model),
        actor_opt=actor_optimizer(cfg).init(actor),
        alpha_opt=alpha_optimizer(cfg).init(log_alpha),
        last_actor_metrics={k: jnp.zeros((), jnp.float32) for k in ("actor_loss", "alpha_loss", "entropy")},
        cfg=cfg,
        action_dim=action_dim,
        obs_shape=tuple(obs_shape),
    )


# ----------------------------------------------------------------------------------------------------------
# the update
# ----------------------------------------------------------------------------------------------------------
def _freeze_trunk(grads):
    """Zero the conv trunk's gradients (Adam then leaves it exactly as it is)."""
    enc = grads["encoder"]
    return {**grads, "encoder": {**enc, "trunk": jax.tree_util.tree_map(jnp.zeros_like, enc["trunk"])}}


DIAG_SALT = 0xD1A6  # the diagnostics' key is folded from the augmentation key: the update's own streams stay as they were


def _encoder_flow(source: str, grads, updates) -> dict:
    """What one loss does to the encoder: the global norm of its gradient on the conv trunk and on the Dense+LN
    head, and of the step its own Adam takes there (Adam rescales, so a loss's weight does not set its step)."""
    def norm(tree):
        return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))

    return {f"{source}_trunk_grad": norm(grads["trunk"]), f"{source}_head_grad": norm(grads["head"]),
            f"{source}_trunk_step": norm(updates["trunk"]), f"{source}_head_step": norm(updates["head"])}


def _soft(target, online, tau):
    """(1 - tau) target + tau online, written t + tau (o - t): exactly t where o == t (a frozen trunk's target
    stays bit-identical under any compiler; the two-product form is exact there only by luck of rounding)."""
    return jax.tree_util.tree_map(lambda t, o: t + tau * (o - t), target, online)


def make_views(cfg: LearnerConfig, key, batch: Batch):
    """Two independently shifted views of s and two of s' -> (2, B, H, W, C) each; the identity without
    augmentation."""
    pad = cfg.crop_pad if cfg.augment else 0
    ka = jax.random.split(key, 4)
    obs_views = jnp.stack([augment.random_shift(ka[0], batch.obs, pad), augment.random_shift(ka[1], batch.obs, pad)])
    next_views = jnp.stack([augment.random_shift(ka[2], batch.next_obs, pad),
                            augment.random_shift(ka[3], batch.next_obs, pad)])
    return obs_views, next_views


def _update(state: TrainState, batch: Batch, schedule_step=None):
    cfg, nets = state.cfg, state.nets
    b = batch.obs.shape[0]
    rng, k_aug, k_target, k_perm, k_model, k_actor = jax.random.split(state.rng, 6)
    sched = state.step if schedule_step is None else jnp.asarray(schedule_step, jnp.int32)

    # 1. augmentation: four independent views ----------------------------------------------------------
    obs_views, next_views = make_views(cfg, k_aug, batch)
    v1, n1 = obs_views[0], next_views[0]

    # 2. critic -------------------------------------------------------------------------------------------
    target = losses.critic_target(nets, cfg, state.encoder, state.target_encoder, state.target_critic["q"],
                                  state.actor, state.log_alpha, next_views, batch.reward, k_target)
    critic_params = {"encoder": state.encoder, "q": state.critic["q"]}
    (_, c_aux), grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
        critic_params, nets, cfg, obs_views, batch.action, target)
    if cfg.freeze_conv:
        grads = _freeze_trunk(grads)
    updates, critic_opt = critic_optimizer(cfg).update(grads, state.critic_opt, critic_params)
    diag = _encoder_flow("critic", grads["encoder"], updates["encoder"])
    critic_params = optax.apply_updates(critic_params, updates)
    encoder, critic = critic_params["encoder"], {"q": critic_params["q"]}

    # 3. representation + model (one backward pass, two optimisers); SAC and DrQ have none --------------
    if cfg.representation == "none":
        r_aux, encoder_opt, model_opt, model = {}, state.encoder_opt, state.model_opt, state.model
    else:
        perm = jax.random.permutation(k_perm, b)
        rep_params = {"encoder": {"trunk": encoder["trunk"], "head": encoder["head"]}, "model": state.model}
        (_, r_aux), grads = jax.value_and_grad(losses.representation_loss, has_aux=True)(
            rep_params, nets, cfg, encoder["eta"], state.actor, obs_views, n1, batch.action, batch.reward, perm,
            k_model)
        if cfg.freeze_conv:
            grads = _freeze_trunk(grads)
        enc_updates, encoder_opt = encoder_optimizer(cfg).update(grads["encoder"], state.encoder_opt,
                                                                 rep_params["encoder"])
        diag |= _encoder_flow("rep", grads["encoder"], enc_updates)
        new_enc = optax.apply_updates(rep_params["encoder"], enc_updates)
        encoder = {"trunk": new_enc["trunk"], "head": new_enc["head"], "eta": encoder["eta"]}
        model_updates, model_opt = model_optimizer(cfg).update(grads["model"], state.model_opt, state.model)
        model = optax.apply_updates(state.model, model_updates)

    # 4. actor + temperature, every actor_update_every updates ------------------------------------------
    def actor_step(args):
        actor, actor_opt, log_alpha, alpha_opt = args
        conv, h = losses.encode(nets, encoder, v1)
        z, _ = losses.critic_input(h, encoder["eta"], cfg)
        (_, a_aux), g = jax.value_and_grad(losses.actor_loss, has_aux=True)(
            actor, nets, cfg, conv, z, critic["q"], log_alpha, k_actor)
        upd, actor_opt = actor_optimizer(cfg).update(g, actor_opt, actor)
        actor = optax.apply_updates(actor, upd)
        (_, t_aux), g = jax.value_and_grad(losses.alpha_loss, has_aux=True)(
            log_alpha, a_aux["log_prob"], state.target_entropy)
        upd, alpha_opt = alpha_optimizer(cfg).update(g, alpha_opt, log_alpha)
        log_alpha = optax.apply_updates(log_alpha, upd)
        metrics = {"actor_loss": a_aux["actor_loss"], "alpha_loss": t_aux["alpha_loss"],
                   "entropy": a_aux["entropy"]}
        return (actor, actor_opt, log_alpha, alpha_opt), metrics

    def no_actor_step(args):
        return args, state.last_actor_metrics

    (actor, actor_opt, log_alpha, alpha_opt), actor_metrics = jax.lax.cond(
        sched % cfg.actor_update_every == 0, actor_step, no_actor_step,
        (state.actor, state.actor_opt, state.log_alpha, state.alpha_opt))

    # 5. soft targets, every target_update_every updates ------------------------------------------------
    def target_step(args):
        t_enc, t_critic = args
        return _soft(t_enc, encoder, cfg.encoder_tau), _soft(t_critic, critic, cfg.critic_tau)

    target_encoder, target_critic = jax.lax.cond(
        sched % cfg.target_update_every == 0, target_step, lambda a: a, (state.target_encoder, state.target_critic))

    new_state = state.replace(
        step=state.step + 1, rng=rng, encoder=encoder, critic=critic, actor=actor, model=model,
        log_alpha=log_alpha, target_encoder=target_encoder, target_critic=target_critic, critic_opt=critic_opt,
        encoder_opt=encoder_opt, model_opt=model_opt, actor_opt=actor_opt, alpha_opt=alpha_opt,
        last_actor_metrics=actor_metrics)
    metrics = {
        "critic_loss": c_aux["critic_loss"],
        "q1": c_aux["q1"],
        "q2": c_aux["q2"],
        "target_q": jnp.mean(target),
        **({"c": losses.part_weights(encoder["eta"], cfg)[1]} if cfg.split_embedding else {}),
        "alpha": jnp.exp(log_alpha),
        "batch_reward": jnp.mean(batch.reward),
        **{k: v for k, v in r_aux.items()},
        **actor_metrics,
        **diag,
        **losses.embedding_spread(c_aux["h"], cfg),
        **losses.q_action_spread(nets, critic["q"], c_aux["z"], jax.random.fold_in(k_aug, DIAG_SALT)),
    }
    return new_state, metrics


update = jax.jit(_update, donate_argnums=0)
update.__doc__ = """update(state, batch, schedule_step=None) -> (state, metrics). ONE jitted SAC+AMBS step.

`state` is donated. `schedule_step` (optional int) is the counter the every-2nd actor/target schedule reads
(default: state.step); the training loop passes the agent step, as the released code does (its 1,000
catch-up updates at step 1,000 all update actor and targets)."""


def update_many(state: TrainState, batches: Batch, schedule_steps=None):
    """K fused updates in one call (lax.scan over a leading axis of `batches`)."""
    return _update_many(state, batches, schedule_steps)


@partial(jax.jit, donate_argnums=0)
def _update_many(state, batches, schedule_steps):
    def body(s, xs):
        batch, sched = xs
        return _update(s, batch, sched)

    k = batches.reward.shape[0]
    if schedule_steps is None:
        schedule_steps = state.step + jnp.arange(k, dtype=jnp.int32)
    return jax.lax.scan(body, state, (batches, schedule_steps))


# ----------------------------------------------------------------------------------------------------------
# acting
# ----------------------------------------------------------------------------------------------------------
@partial(jax.jit, static_argnames="deterministic")
def act(state: TrainState, obs, key, deterministic: bool = False):
    """Action in [-1, 1]^A for uint8 obs (H, W, C) or (B, H, W, C): tanh(mean) if deterministic, else a sample."""
    nets = state.nets
    single = obs.ndim == 3
    x = obs[None] if single else obs
    conv = nets.trunk.apply(state.encoder["trunk"], x)
    mean, log_std = nets.actor.apply(state.actor, conv)
    if deterministic:
        a = jnp.tanh(mean)
    else:
        a, _ = losses.squashed_gaussian(mean, log_std, key)
    return a[0] if single else a
