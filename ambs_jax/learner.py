"""The SAC + AMBS learner: `TrainState`, `create`, the ONE jitted `update`, and `act`.

`update(state, batch)` runs docs/SPEC.md §3 in the released code's order, each stage a public pure function
`(state, views, batch, key) -> (state, metrics)` (keys: `split_keys(state.rng)`; views: `make_views`):
    1. augment   make_views: four independent random shifts, v1, v2 of s and n1, n2 of s'
    2. critic    critic_step: y from the target encoder + target Q heads (actor on the online trunk), then Q1, Q2
                 on v1, v2; gradients into trunk, head, eta, Q heads; clip 40; the critic's Adam
    3. represent representation_step: recompute phi with the just-updated encoder; 0.5 l(Theta) + 0.01 model loss
                 (official); the encoder's OWN Adam (trunk + head) and the model Adam (f_r, f_d, P-hat, decoder);
                 drq_pses: pses_step, the PSEs contrastive loss on a trajectory pair (update's `pse` argument),
                 here in its "critic" form; its default "actor" form runs after stage 4 (the authors' order)
    4. actor     actor_step, every `actor_update_every` updates: actor on v1 (conv stopped), clip 40; temperature
    5. targets   target_step, every `target_update_every` updates: Q heads tau 0.01, whole encoder (incl. eta)
                 tau 0.05
"""
from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from ambs_jax import augment, losses, pses, replay
from ambs_jax.config import UPDATE_SCHEDULES, LearnerConfig
from ambs_jax.networks import (
    ActorHead,
    ConvTrunk,
    DoubleQ,
    DynamicsModel,
    EmbeddingHead,
    MetaLearner,
    PSEProjection,
    RewardDecoder,
)
from ambs_jax.types import Batch, Views  # noqa: F401  (Batch re-exported: learner.Batch)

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
    proj: nn.Module | None = None  # representation "pses" with a projection: pses.embed's h


def make_networks(cfg: LearnerConfig, action_dim: int) -> Networks:
    return Networks(
        trunk=ConvTrunk(cfg.num_filters, cfg.num_conv_layers, dtype=jnp.dtype(cfg.conv_dtype), conv_impl=cfg.conv_impl),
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
        proj=_pse_projection(cfg),
    )


def _pse_projection(cfg: LearnerConfig) -> PSEProjection | None:
    """The PSE loss's projection: on the critic's embedding, `pses_projection_layers` Dense-ReLU then the output
    layer; on the actor's MLP (pses_embedding "actor", whose hidden layers are the authors' first two), the output
    Dense-ReLU alone. None without the PSE loss or with pses_projection_dim 0."""
    if cfg.representation != "pses" or cfg.pses_projection_dim == 0:
        return None
    layers = 0 if pse_actor_form(cfg) else cfg.pses_projection_layers
    return PSEProjection(cfg.pses_projection_hidden, layers, cfg.pses_projection_dim)


def pse_actor_form(cfg: LearnerConfig) -> bool:
    """Whether the PSE loss embeds with the actor (and trains it): representation "pses", pses_embedding "actor"."""
    return cfg.representation == "pses" and cfg.pses_embedding == "actor"


# ----------------------------------------------------------------------------------------------------------
# optimisers (pure functions of the config, rebuilt at trace time)
# ----------------------------------------------------------------------------------------------------------
def _adam(lr, cfg, clip=None, b1=None):
    adam = optax.adam(lr, b1=cfg.adam_beta1 if b1 is None else b1, b2=cfg.adam_beta2)
    adam = optax.flatten(adam) if cfg.flat_optimizers else adam  # elementwise: the same numbers either way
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
    model          {"f_r", "f_d", "dyn", "decoder"}; representation pses: {"proj"}, the PSE loss's projection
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
    if cfg.agent == "slac":
        raise ValueError("agent 'slac' has its own learner, ambs_jax.slac.learner (ambs_jax.agents.learner_module)")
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
    if cfg.representation == "pses":  # the PSE loss's projection only (or nothing): no f_r, f_d, P-hat, decoder
        width = cfg.hidden_dim if pse_actor_form(cfg) else cfg.embedding_dim  # the actor's MLP / the embedding
        model = {} if nets.proj is None else {"proj": nets.proj.init(keys[7], jnp.zeros((1, width), jnp.float32))}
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
        model_opt=model_optimizer(cfg).init(pse_model_params(cfg, model, actor)),
        actor_opt=actor_optimizer(cfg).init(actor),
        alpha_opt=alpha_optimizer(cfg).init(log_alpha),
        last_actor_metrics={k: jnp.zeros((), jnp.float32) for k in ACTOR_METRICS},
        cfg=cfg,
        action_dim=action_dim,
        obs_shape=tuple(obs_shape),
    )


# ----------------------------------------------------------------------------------------------------------
# the update's stages: pure functions (state, views, batch, key) -> (state, metrics)
# ----------------------------------------------------------------------------------------------------------
DIAG_SALT = 0xD1A6  # the diagnostics' key is folded from the augmentation key: the update's own streams stay as they were


class StageKeys(NamedTuple):
    """The keys of one update, from `split_keys(state.rng)`: what `make_views` and each stage receives."""

    views: jax.Array  # make_views: the four random shifts
    critic: tuple  # critic_step: (the target's a' ~ pi, the Q-spread diagnostic's actions)
    representation: tuple  # representation_step: (the permutation j, the model loss's sample)
    actor: jax.Array  # actor_step: a ~ pi
    target: None = None  # target_step draws nothing


def split_keys(rng) -> tuple[jax.Array, StageKeys]:
    """(the state's next rng, the keys of this update): `rng` splits into 6 as the update always has."""
    rng, k_aug, k_target, k_perm, k_model, k_actor = jax.random.split(rng, 6)
    keys = StageKeys(views=k_aug, critic=(k_target, jax.random.fold_in(k_aug, DIAG_SALT)),
                     representation=(k_perm, k_model), actor=k_actor)
    return rng, keys


def _freeze_trunk(grads):
    """Zero the conv trunk's gradients (Adam then leaves it exactly as it is)."""
    enc = grads["encoder"]
    return {**grads, "encoder": {**enc, "trunk": jax.tree_util.tree_map(jnp.zeros_like, enc["trunk"])}}


def _apply_gradients(optimizer, grads, opt_state, params):
    """One optimiser step: gradient -> optimiser -> apply. Returns (new params, new opt state, the updates)."""
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, updates


def _encoder_flow(source: str, grads, updates) -> dict:
    """What one loss does to the encoder: the global norm of its gradient on the conv trunk and on the Dense+LN
    head, and of the step its own Adam takes there (Adam rescales, so a loss's weight does not set its step)."""
    return {f"{source}_trunk_grad": _norm(grads["trunk"]), f"{source}_head_grad": _norm(grads["head"]),
            f"{source}_trunk_step": _norm(updates["trunk"]), f"{source}_head_step": _norm(updates["head"])}


def _norm(tree):
    """The global L2 norm of a tree's leaves."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


def _soft(target, online, tau, flat: bool = False):
    """(1 - tau) target + tau online, written t + tau (o - t): exactly t where o == t (a frozen trunk's target
    stays bit-identical under any compiler; the two-product form is exact there only by luck of rounding).
    `flat`: on one raveled vector (LearnerConfig.flat_optimizers), the same numbers."""
    if not flat:
        return jax.tree_util.tree_map(lambda t, o: t + tau * (o - t), target, online)
    t, unravel = ravel_pytree(target)
    o, _ = ravel_pytree(online)
    return unravel(t + tau * (o - t))


def make_views(cfg: LearnerConfig, key, batch: Batch) -> Views:
    """Two independently shifted views of s and two of s' -> Views of (2, B, H, W, C) each; the identity without
    augmentation."""
    pad = cfg.crop_pad if cfg.augment else 0
    ka = jax.random.split(key, 4)
    return Views(obs=augment.random_shifts(ka[:2], batch.obs, pad),
                 next_obs=augment.random_shifts(ka[2:], batch.next_obs, pad))


def critic_step(state: TrainState, views: Views, batch: Batch, key) -> tuple[TrainState, dict]:
    """Stage 2: the soft Bellman target, then the double-Q loss on both views of s; its gradient (trunk, head, eta,
    Q heads; clip 40) through the critic's Adam. Changes encoder, critic, critic_opt. key = StageKeys.critic."""
    cfg, nets = state.cfg, state.nets
    k_target, k_diag = key
    target = losses.critic_target(nets, cfg, losses.TargetInputs(
        encoder=state.encoder, target_encoder=state.target_encoder, target_q=state.target_critic["q"],
        actor=state.actor, log_alpha=state.log_alpha, next_views=views.next_obs, reward=batch.reward), k_target)
    params = {"encoder": state.encoder, "q": state.critic["q"]}
    (_, aux), grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
        params, nets, cfg, views.obs, batch.action, target)
    if cfg.freeze_conv:
        grads = _freeze_trunk(grads)
    params, critic_opt, updates = _apply_gradients(critic_optimizer(cfg), grads, state.critic_opt, params)
    encoder = params["encoder"]
    metrics = {
        "critic_loss": aux["critic_loss"], "q1": aux["q1"], "q2": aux["q2"], "target_q": jnp.mean(target),
        **({"c": losses.part_weights(encoder["eta"], cfg)[1]} if cfg.split_embedding else {}),
        **_encoder_flow("critic", grads["encoder"], updates["encoder"]),
        **losses.embedding_spread(aux["h"], cfg),
        **losses.q_action_spread(nets, params["q"], aux["z"], k_diag),
    }
    return state.replace(encoder=encoder, critic={"q": params["q"]}, critic_opt=critic_opt), metrics


def representation_step(state: TrainState, views: Views, batch: Batch, key, pse=None) -> tuple[TrainState, dict]:
    """Stage 3: with the encoder as it now is, the representation + model loss (one backward pass, two optimisers:
    the encoder's own Adam on trunk + head, the model Adam on f_r, f_d, P-hat, decoder); eta is kept. The identity
    for SAC and DrQ (no representation loss); representation "pses": `pses_step` on the trajectory pairs `pse`
    (a pses.PSEData). Changes encoder (trunk, head), encoder_opt, model, model_opt. key = StageKeys.representation."""
    cfg, nets = state.cfg, state.nets
    if cfg.representation == "none":
        return state, {}
    if cfg.representation == "pses":
        return pses_step(state, pse, key)
    k_perm, k_model = key
    encoder = state.encoder
    perm = jax.random.permutation(k_perm, batch.obs.shape[0])
    params = {"encoder": {"trunk": encoder["trunk"], "head": encoder["head"]}, "model": state.model}
    inputs = losses.RepresentationInputs(eta=encoder["eta"], actor=state.actor, obs_views=views.obs,
                                         next_obs=views.next_obs[0], action=batch.action, reward=batch.reward,
                                         perm=perm)
    (_, aux), grads = jax.value_and_grad(losses.representation_loss, has_aux=True)(params, nets, cfg, inputs,
                                                                                   k_model)
    if cfg.freeze_conv:
        grads = _freeze_trunk(grads)
    new_enc, encoder_opt, enc_updates = _apply_gradients(encoder_optimizer(cfg), grads["encoder"],
                                                         state.encoder_opt, params["encoder"])
    model, model_opt, _ = _apply_gradients(model_optimizer(cfg), grads["model"], state.model_opt, state.model)
    encoder = {"trunk": new_enc["trunk"], "head": new_enc["head"], "eta": encoder["eta"]}
    metrics = {**aux, **_encoder_flow("rep", grads["encoder"], enc_updates)}
    return state.replace(encoder=encoder, encoder_opt=encoder_opt, model=model, model_opt=model_opt), metrics


def pse_model_params(cfg: LearnerConfig, model: dict, actor) -> dict:
    """What the model Adam steps: the model; in the PSE loss's actor form also the actor's parameters, which that
    loss trains (its head and hidden layers; the output layer's gradient is 0, so Adam leaves it exactly)."""
    return {**model, "actor": actor} if pse_actor_form(cfg) else model


def pses_step(state: TrainState, pse, key) -> tuple[TrainState, dict]:
    """Representation "pses" (DrQ + PSEs): one trajectory pair drawn from `pse` (pses.sample_pair), one random shift
    for all its frames (with cfg.augment), and the CME loss (pses.pse_loss) on the embedding as it now is: the
    encoder's own Adam on the trunk (+ the critic's head in the "critic" form; in the "actor" form that head's
    gradient is 0 and it stays as it is), the model Adam on the projection (+ the actor in the "actor" form); eta
    is kept. key = StageKeys.representation (the pair's draws, the shift)."""
    if pse is None:
        raise ValueError("representation 'pses' (agent drq_pses) needs the trajectory pairs: update(state, batch, "
                         "pse=PSEData) (ambs_jax/pses_data.py collects them)")
    cfg, nets = state.cfg, state.nets
    k_pair, k_shift = key
    sample = pses.sample_pair(k_pair, pse, cfg.pses_window, cfg.pses_anchors)
    sample = pses.shift_pair(k_shift, sample, cfg.crop_pad if cfg.augment else 0)
    encoder = state.encoder
    params = {"encoder": {"trunk": encoder["trunk"], "head": encoder["head"]},
              "model": pse_model_params(cfg, state.model, state.actor)}
    (_, aux), grads = jax.value_and_grad(pses.pse_loss, has_aux=True)(params, nets, cfg, sample)
    if cfg.freeze_conv:
        grads = _freeze_trunk(grads)
    new_enc, encoder_opt, enc_updates = _apply_gradients(encoder_optimizer(cfg), grads["encoder"],
                                                         state.encoder_opt, params["encoder"])
    stepped, model_opt = params["model"], state.model_opt
    if stepped:  # the model Adam on the projection and, in the actor form, the actor
        stepped, model_opt, m_updates = _apply_gradients(model_optimizer(cfg), grads["model"], model_opt, stepped)
    model, actor = {k: v for k, v in stepped.items() if k != "actor"}, stepped.get("actor", state.actor)
    encoder = {"trunk": new_enc["trunk"], "head": new_enc["head"], "eta": encoder["eta"]}
    metrics = {**aux, **_encoder_flow("pse", grads["encoder"], enc_updates)}
    if pse_actor_form(cfg):
        metrics.update(pse_actor_grad=_norm(grads["model"]["actor"]), pse_actor_step=_norm(m_updates["actor"]))
    return state.replace(encoder=encoder, encoder_opt=encoder_opt, model=model, model_opt=model_opt,
                         actor=actor), metrics


ACTOR_METRICS = ("actor_loss", "alpha_loss", "entropy")


def actor_step(state: TrainState, views: Views, batch: Batch, key) -> tuple[TrainState, dict]:
    """Stage 4: the actor on view v1 (conv features and critic input stopped; clip 40), then the temperature.
    Changes actor, actor_opt, log_alpha, alpha_opt, last_actor_metrics. key = StageKeys.actor."""
    cfg, nets = state.cfg, state.nets
    conv, h = losses.encode(nets, state.encoder, views.obs[0])
    z, _ = losses.critic_input(h, state.encoder["eta"], cfg)
    (_, a_aux), g = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        state.actor, nets, cfg, conv, z, state.critic["q"], state.log_alpha, key)
    actor, actor_opt, _ = _apply_gradients(actor_optimizer(cfg), g, state.actor_opt, state.actor)
    (_, t_aux), g = jax.value_and_grad(losses.alpha_loss, has_aux=True)(
        state.log_alpha, a_aux["log_prob"], state.target_entropy)
    log_alpha, alpha_opt, _ = _apply_gradients(alpha_optimizer(cfg), g, state.alpha_opt, state.log_alpha)
    metrics = {"actor_loss": a_aux["actor_loss"], "alpha_loss": t_aux["alpha_loss"], "entropy": a_aux["entropy"]}
    return state.replace(actor=actor, actor_opt=actor_opt, log_alpha=log_alpha, alpha_opt=alpha_opt,
                         last_actor_metrics=metrics), metrics


def target_step(state: TrainState, views: Views, batch: Batch, key) -> tuple[TrainState, dict]:
    """Stage 5: soft targets, Q heads tau `critic_tau`, the whole encoder (eta included) tau `encoder_tau`.
    Changes target_encoder, target_critic; reads neither views, batch nor key (StageKeys.target is None)."""
    cfg = state.cfg
    flat = cfg.flat_optimizers
    return state.replace(target_encoder=_soft(state.target_encoder, state.encoder, cfg.encoder_tau, flat),
                         target_critic=_soft(state.target_critic, state.critic, cfg.critic_tau, flat)), {}


# the TrainState fields each scheduled stage changes (the schedule's lax.cond / mask carries only these)
ACTOR_FIELDS = ("actor", "actor_opt", "log_alpha", "alpha_opt", "last_actor_metrics")
TARGET_FIELDS = ("target_encoder", "target_critic")


SCHEDULES = UPDATE_SCHEDULES[1:]  # cond, host, mask
"""How the every-k actor / target schedule is compiled (results: docs/PERFORMANCE.md): "cond" (a lax.cond on the
traced schedule step: one program, but on a GPU the host reads the predicate back, so it waits on the device inside
every update), "host" (the host, which knows the step, picks one of two compiled variants: `due_at`), "mask" (both
branches always computed, the result selected by jnp.where: one program, no read-back, the actor's cost every
update). All three give the same parameters."""


def due_at(cfg: LearnerConfig, schedule_step: int) -> tuple[bool, bool]:
    """(actor_step due, target_step due) at `schedule_step`, on the host: the static `due` of a "host" update."""
    step = int(schedule_step)
    return step % cfg.actor_update_every == 0, step % cfg.target_update_every == 0


def check_schedule(schedule: str) -> None:
    """Refuse a name that is not one of SCHEDULES (the loop resolves "auto" first: steps.resolve_update_schedule)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown update schedule {schedule!r}; valid: {', '.join(SCHEDULES)}")


def select_tree(run: jax.Array, new, old):
    """`new` where the traced bool `run` holds, else `old`, leaf by leaf (jnp.where): a branch without a branch."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(run, a, b), new, old)


def due_for(cfg: LearnerConfig, schedule: str, schedule_step: int, updates_done: int | None = None):
    """The static `due` argument of `update` at `schedule_step` under `schedule` (one of SCHEDULES): "cond" ->
    None (one program, a lax.cond on the traced step), "mask" -> "mask", "host" -> `due_at(cfg, schedule_step)`.
    `updates_done` (the updates so far, which SLAC's pre-training switch reads) is not read here."""
    check_schedule(schedule)
    if schedule == "host":
        return due_at(cfg, schedule_step)
    return None if schedule == "cond" else schedule


def _on_schedule(run: jax.Array, stage, fields, skip_metrics, state, views, batch, key):
    """`stage` if `run` (a traced bool) else the identity with `skip_metrics`, under one lax.cond over `fields`."""
    def yes(parts):
        s, m = stage(state.replace(**parts), views, batch, key)
        return {f: getattr(s, f) for f in fields}, m

    def no(parts):
        return parts, skip_metrics

    parts, metrics = jax.lax.cond(run, yes, no, {f: getattr(state, f) for f in fields})
    return state.replace(**parts), metrics


def _masked(run: jax.Array, stage, fields, skip_metrics, state, views, batch, key):
    """`stage` always computed; `fields` and metrics selected by `run` (jnp.where): no branch, no read-back."""
    s, m = stage(state, views, batch, key)
    parts = {f: select_tree(run, getattr(s, f), getattr(state, f)) for f in fields}
    return state.replace(**parts), select_tree(run, m, skip_metrics)


def _scheduled(due, run, stage, fields, skip_metrics, state, views, batch, key):
    """One scheduled stage: `due` a static bool (the host chose: the stage or nothing), "mask", or None (cond)."""
    if due is True:
        return stage(state, views, batch, key)
    if due is False:
        return state, skip_metrics
    schedule = _masked if due == "mask" else _on_schedule
    return schedule(run, stage, fields, skip_metrics, state, views, batch, key)


def _update(state: TrainState, batch: Batch, schedule_step=None, due=None, pse=None):
    """The update, un-jitted: make_views, critic_step, representation_step, then actor_step every
    `actor_update_every` and target_step every `target_update_every` values of the schedule step.

    `due` (static) says how the schedule is compiled (SCHEDULES): None = "cond" on the traced schedule step;
    "mask"; or the host's (actor due, target due) pair of bools (`due_at`), when schedule_step is not read.
    `pse`: the trajectory pairs (pses.PSEData) of representation "pses"; read by no other agent."""
    cfg = state.cfg
    if isinstance(due, str) and due != "mask" and due != "cond":
        raise ValueError(f"due={due!r}: None, 'cond', 'mask' or a pair of bools (learner.due_at)")
    due = None if due == "cond" else due
    actor_due, target_due = due if isinstance(due, tuple) else (due, due)
    sched = state.step if schedule_step is None else jnp.asarray(schedule_step, jnp.int32)
    rng, keys = split_keys(state.rng)
    views = make_views(cfg, keys.views, batch)
    state, c_metrics = critic_step(state, views, batch, keys.critic)
    pse_last = pse_actor_form(cfg)  # the PSE loss's actor form runs after the actor step, as the authors' code
    if not pse_last:
        state, r_metrics = representation_step(state, views, batch, keys.representation, pse)
    state, a_metrics = _scheduled(actor_due, sched % cfg.actor_update_every == 0, actor_step, ACTOR_FIELDS,
                                  state.last_actor_metrics, state, views, batch, keys.actor)
    if pse_last:
        state, r_metrics = pses_step(state, pse, keys.representation)
    state, _ = _scheduled(target_due, sched % cfg.target_update_every == 0, target_step, TARGET_FIELDS, {}, state,
                          views, batch, keys.target)
    metrics = {**c_metrics, "alpha": jnp.exp(state.log_alpha), "batch_reward": jnp.mean(batch.reward),
               **r_metrics, **a_metrics}
    return state.replace(step=state.step + 1, rng=rng), metrics


jitted_update = jax.jit(_update, donate_argnums=0, static_argnames="due")
"""The jitted `_update`, called by `update` always with one signature (its `_cache_size()` counts the programs)."""


def update(state: TrainState, batch: Batch, schedule_step=None, due=None, pse=None):
    """update(state, batch, schedule_step=None, due=None, pse=None) -> (state, metrics). ONE jitted SAC+AMBS step
    (`pse`: drq_pses's trajectory pairs, a pses.PSEData).

    `state` is donated. `schedule_step` (optional int) is the counter the every-2nd actor/target schedule reads
    (default: state.step); the training loop passes the agent step, as the released code does (its 1,000
    catch-up updates at step 1,000 all update actor and targets). `due` (static): how that schedule is compiled
    (SCHEDULES; `due_for(cfg, schedule, step)` gives it for a schedule name).

    Every call reaches `jitted_update` spelled the same way: jax.jit keys its cache on which arguments a call
    names, so `update(s, b, 1)` and `update(s, b, 1, due=None)` compiled the same program twice (~14 s each on a
    2-core CPU)."""
    return jitted_update(state, batch, schedule_step, due=due, pse=pse)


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


# ----------------------------------------------------------------------------------------------------------
# the loop's interface, shared with ambs_jax.slac.learner (ambs_jax.agents): batches and the acting history
# ----------------------------------------------------------------------------------------------------------
def sample_batch(state: TrainState, buffer, key, batch_size: int) -> Batch:
    """A uniform batch of transitions from the device replay (`replay.sample`), inside the update's jit."""
    return replay.sample(buffer, key, batch_size)


def example_batch(cfg: LearnerConfig, obs_shape: tuple, action_dim: int, batch_size: int) -> Batch:
    return Batch(obs=jnp.zeros((batch_size,) + tuple(obs_shape), jnp.uint8),
                 action=jnp.zeros((batch_size, action_dim), jnp.float32),
                 reward=jnp.zeros((batch_size,), jnp.float32),
                 next_obs=jnp.zeros((batch_size,) + tuple(obs_shape), jnp.uint8))


def init_history(state: TrainState, obs):
    """What `act` reads at an episode's start: the env's frame stack itself."""
    return obs


def push_history(state: TrainState, history, action, obs):
    """What `act` reads after a step: the new frame stack."""
    return obs
