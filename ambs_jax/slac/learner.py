"""The SLAC learner: `TrainState`, `create`, the ONE jitted `update`, `act` and the acting history.

Hyperparameters (Lee et al. 2020, App. B "Network Architectures" and App. C "Training and Evaluation Details";
the values as checked against the authors' released slac.gin / train_eval defaults, docs/SLAC.md): sequences
of 8 transitions; latent z1 32-d, z2 256-d; 2 x 256 MLPs everywhere; decoder std sqrt(0.1); Adam 1e-4 for the model, 3e-4 for actor, critic and temperature; batches of 32 windows
for the model and 256 for the actor-critic; discount 0.99; target tau 0.005 every step; 64 x 64 frames; actions
repeated per task (cheetah_run 4, walker_walk 2, ball_in_cup_catch 4, finger_spin 1). Defaults live in
`config.LearnerConfig` (slac_* fields) and `config.agent_config("slac")`; docs/SLAC.md lists the differences.

`update(state, batch)` on a `types.Sequences` batch of B windows (frames (B, L + 1, H, W, 3)):
    1. model   model_step: -ELBO of the first `slac_model_batch_size` windows; the model's Adam (encoder,
               decoder, latent Gaussians, reward model)
    2. latents with the updated model, gradient stopped: features of every frame and z_{1:L+1} ~ q
    3. critic  critic_step: Q(z_L, a_L) regressed on r_L + gamma (min Q'(z_{L+1}, a') - alpha log pi(a' | x_{2:L+1},
               a_{2:L})), a' ~ pi; 0.5 squared error per head
    4. actor   actor_step: alpha log pi(a | x_{1:L}, a_{1:L-1}) - min Q(z_L, a); then the temperature towards
               the target entropy -|A|
    5. target  target_step: Q' <- Q' + tau (Q - Q')
(Indices 1-based as in the paper: z_L is the latent of the window's last-but-one frame x_L.)
That is the paper's order (slac_update_order "paper"); "released" is the authors' code's, every loss from the
state before the update: 2 reads the model from before 1, and 4 the critic from before 3.
"""
from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from ambs_jax import losses, replay
from ambs_jax.learner import check_schedule, select_tree
from ambs_jax.config import LearnerConfig
from ambs_jax.slac import elbo
from ambs_jax.slac.model import MODEL_PARTS, Networks, make_networks
from ambs_jax.types import Sequences

Params = Any


def _adam(lr, cfg, b1=None):
    return optax.adam(lr, b1=cfg.adam_beta1 if b1 is None else b1, b2=cfg.adam_beta2)


def model_optimizer(cfg):
    return _adam(cfg.model_lr, cfg)


def critic_optimizer(cfg):
    return _adam(cfg.critic_lr, cfg)


def actor_optimizer(cfg):
    return _adam(cfg.actor_lr, cfg)


def alpha_optimizer(cfg):
    return _adam(cfg.alpha_lr, cfg, b1=cfg.alpha_beta1)


class TrainState(struct.PyTreeNode):
    """Everything the SLAC learner owns. model {MODEL_PARTS}: the latent model (its encoder's features are the
    actor's input too, gradient stopped); critic {"q"}; target_critic its soft copy; *_opt the Adam states."""

    step: jax.Array
    rng: jax.Array
    model: Params
    critic: Params
    actor: Params
    log_alpha: jax.Array
    target_critic: Params
    model_opt: Any
    critic_opt: Any
    actor_opt: Any
    alpha_opt: Any
    cfg: LearnerConfig = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)
    obs_shape: tuple = struct.field(pytree_node=False)

    @property
    def nets(self) -> Networks:
        return make_networks(self.cfg, self.action_dim)

    @property
    def target_entropy(self) -> float:
        return -float(self.action_dim) if self.cfg.target_entropy is None else self.cfg.target_entropy


def _init_model(nets: Networks, cfg: LearnerConfig, action_dim: int, keys) -> dict:
    s, d1, d2 = cfg.slac_image_size, cfg.slac_latent1_dim, cfg.slac_latent2_dim
    x = jnp.zeros((1, s, s, 3), jnp.float32)
    a, z1, z2 = jnp.zeros((1, action_dim)), jnp.zeros((1, d1)), jnp.zeros((1, d2))
    feat = jnp.zeros((1, 8 * cfg.slac_base_depth))
    z = jnp.zeros((1, d1 + d2))
    args = {"encoder": (x,), "decoder": (z,), "q_z1_first": (feat,), "q_z1": (feat, z2, a), "p_z2_first": (z1,),
            "p_z1": (z2, a), "p_z2": (z1, z2, a), "reward": (z, a, z)}
    return {name: getattr(nets, name).init(k, *args[name]) for name, k in zip(MODEL_PARTS, keys)}


def create(cfg: LearnerConfig, obs_shape: tuple, action_dim: int, key: jax.Array) -> TrainState:
    """Initialise every parameter, the target critic and the optimiser states. obs_shape: the env's (H, W, 3k)
    observation (SLAC reads single frames, (H, W, 3)). One jitted program whose initialisers draw from XLA's
    RngBitGenerator (an "rbg" key made from `key`'s bits): on a 2-core CPU, threefry's draws of every parameter
    shape compiled for about a minute (eagerly, op by op, longer still). The update's own stream (state.rng) is
    the usual threefry key, split from `key`."""
    cfg.validate()
    return _create(cfg, tuple(obs_shape), int(action_dim), key)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _create(cfg: LearnerConfig, obs_shape: tuple, action_dim: int, key: jax.Array) -> TrainState:
    nets = make_networks(cfg, action_dim)
    k_init, rng = jax.random.split(key)
    bits = jax.random.key_data(k_init) if jnp.issubdtype(k_init.dtype, jax.dtypes.prng_key) else k_init
    keys = jax.random.split(jax.random.wrap_key_data(jnp.tile(bits.astype(jnp.uint32), 2), impl="rbg"),
                            len(MODEL_PARTS) + 2)
    model = _init_model(nets, cfg, action_dim, keys[:len(MODEL_PARTS)])
    L, f = cfg.slac_sequence_length, 8 * cfg.slac_base_depth
    actor = nets.actor.init(keys[-2], jnp.zeros((1, L, f)), jnp.zeros((1, L - 1, action_dim)))
    critic = {"q": nets.critic.init(keys[-1], jnp.zeros((1, cfg.slac_latent1_dim + cfg.slac_latent2_dim)),
                                    jnp.zeros((1, action_dim)))}
    log_alpha = jnp.asarray(jnp.log(cfg.init_temperature), jnp.float32)
    return TrainState(
        step=jnp.zeros((), jnp.int32), rng=rng, model=model, critic=critic, actor=actor, log_alpha=log_alpha,
        target_critic=jax.tree_util.tree_map(jnp.array, critic),
        model_opt=model_optimizer(cfg).init(model), critic_opt=critic_optimizer(cfg).init(critic),
        actor_opt=actor_optimizer(cfg).init(actor), alpha_opt=alpha_optimizer(cfg).init(log_alpha),
        cfg=cfg, action_dim=action_dim, obs_shape=tuple(obs_shape))


# ----------------------------------------------------------------------------------------------------------
# the update's stages: pure functions
# ----------------------------------------------------------------------------------------------------------
def model_frames(frames, size: int):
    """uint8 frames (..., H, W, 3) -> float32 in [0, 1], resized (antialiased bilinear) to (..., size, size, 3)."""
    x = frames.astype(jnp.float32) / 255.0
    if x.shape[-3:-1] != (size, size):
        x = jax.image.resize(x, x.shape[:-3] + (size, size, 3), method="linear", antialias=True)
    return x


def _apply(optimizer, grads, opt_state, params):
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def model_step(state: TrainState, frames, batch: Sequences, key) -> tuple[TrainState, dict]:
    """Stage 1: one Adam step of the latent model on -ELBO of the first slac_model_batch_size windows. `frames`:
    the batch's float frames (`model_frames`)."""
    cfg, nets = state.cfg, state.nets
    m = min(cfg.slac_model_batch_size, frames.shape[0])
    loss_fn = lambda p: elbo.model_loss(nets, p, frames[:m], batch.action[:m], batch.reward[:m],  # noqa: E731
                                        cfg.slac_decoder_std, key)
    (_, (metrics, _, _)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.model)
    model, model_opt = _apply(model_optimizer(cfg), grads, state.model_opt, state.model)
    return state.replace(model=model, model_opt=model_opt), metrics


class Latents(NamedTuple):
    """The actor-critic's inputs from one window batch, gradient stopped: features (B, L + 1, F) of every frame,
    z (B, L + 1, d1 + d2) ~ q."""

    features: jax.Array
    z: jax.Array

    def actor_inputs(self, actions, nxt: bool):
        """(features, actions) of pi at the window's last-but-one frame (x_{1:L}, a_{1:L-1}) or, nxt, its last
        (x_{2:L+1}, a_{2:L})."""
        return (self.features[:, 1:], actions[:, 1:]) if nxt else (self.features[:, :-1], actions[:, :-1])


def latents(state: TrainState, frames, batch: Sequences, key) -> Latents:
    """Stage 2: the (updated) model's features and a posterior sample of every window, gradient stopped."""
    nets, model = state.nets, state.model
    features = nets.encoder.apply(model["encoder"], frames)
    post = elbo.filter_posterior(nets, model, features, batch.action, key)
    return Latents(jax.lax.stop_gradient(features), jax.lax.stop_gradient(post.z))


def policy(nets, actor, inputs, key):
    mean, log_std = nets.actor.apply(actor, *inputs)
    return losses.squashed_gaussian(mean, log_std, key)


def critic_step(state: TrainState, lat: Latents, batch: Sequences, key) -> tuple[TrainState, dict]:
    """Stage 3: the soft Bellman target of the window's last transition and the double-Q loss."""
    cfg, nets = state.cfg, state.nets
    b, L = batch.reward.shape
    a_next, logp_next = policy(nets, state.actor, lat.actor_inputs(batch.action, nxt=True), key)
    q_next = nets.critic.apply(state.target_critic["q"], lat.z[:, L], a_next)  # (2, B)
    alpha = jnp.exp(state.log_alpha)
    target = batch.reward[:, L - 1] + cfg.discount * (jnp.min(q_next, axis=0) - alpha * logp_next)
    target = jax.lax.stop_gradient(target)
    chex.assert_shape(target, (b,))

    def loss_fn(q_params):
        q = nets.critic.apply(q_params, lat.z[:, L - 1], batch.action[:, L - 1])
        return jnp.sum(0.5 * jnp.mean(jnp.square(q - target[None]), axis=1)), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic["q"])
    q_params, critic_opt = _apply(critic_optimizer(cfg), {"q": grads}, state.critic_opt, state.critic)
    metrics = {"critic_loss": loss, "q1": jnp.mean(q[0]), "q2": jnp.mean(q[1]), "target_q": jnp.mean(target)}
    return state.replace(critic=q_params, critic_opt=critic_opt), metrics


def alpha_loss(log_alpha, log_prob, target_entropy):
    """The temperature's loss on log alpha, as SAC's automatic tuning in the authors' code (tf-agents):
    mean(log alpha * stop(-log pi - target entropy))."""
    return jnp.mean(log_alpha * jax.lax.stop_gradient(-log_prob - target_entropy))


def actor_step(state: TrainState, lat: Latents, batch: Sequences, key) -> tuple[TrainState, dict]:
    """Stage 4: the actor on x_{1:L}, a_{1:L-1} against min Q(z_L, .), then the temperature."""
    cfg, nets = state.cfg, state.nets
    L = batch.reward.shape[1]
    inputs, z = lat.actor_inputs(batch.action, nxt=False), lat.z[:, L - 1]
    alpha = jnp.exp(state.log_alpha)

    def loss_fn(actor):
        a, logp = policy(nets, actor, inputs, key)
        q = jnp.min(nets.critic.apply(state.critic["q"], z, a), axis=0)
        return jnp.mean(alpha * logp - q), logp

    (a_loss, logp), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor)
    actor, actor_opt = _apply(actor_optimizer(cfg), grads, state.actor_opt, state.actor)
    t_loss, g = jax.value_and_grad(alpha_loss)(state.log_alpha, logp, state.target_entropy)
    log_alpha, alpha_opt = _apply(alpha_optimizer(cfg), g, state.alpha_opt, state.log_alpha)
    metrics = {"actor_loss": a_loss, "alpha_loss": t_loss, "entropy": -jnp.mean(logp)}
    return state.replace(actor=actor, actor_opt=actor_opt, log_alpha=log_alpha, alpha_opt=alpha_opt), metrics


def target_step(state: TrainState) -> TrainState:
    """Stage 5: the target critic tau `critic_tau` towards the critic (every update)."""
    tau = state.cfg.critic_tau
    return state.replace(target_critic=jax.tree_util.tree_map(lambda t, o: t + tau * (o - t), state.target_critic,
                                                              state.critic))


def _actor_critic(state: TrainState, frames, batch: Sequences, keys, lat_model) -> tuple[TrainState, dict]:
    """Critic, actor + temperature and the soft target, on latents of `lat_model` (the updated model, or under
    slac_update_order "released" the model before its step). "released" also gives the actor and temperature the
    critic from before the critic step, as the authors' one gradient tape does."""
    k_latent, k_critic, k_actor = keys
    lat = latents(state.replace(model=lat_model), frames, batch, k_latent)
    after_critic, c_metrics = critic_step(state, lat, batch, k_critic)
    if state.cfg.slac_update_order == "released":
        after_actor, a_metrics = actor_step(state, lat, batch, k_actor)
        state = after_critic.replace(**{f: getattr(after_actor, f) for f in ACTOR_FIELDS})
    else:
        state, a_metrics = actor_step(after_critic, lat, batch, k_actor)
    return target_step(state), {**c_metrics, **a_metrics, "model_pretraining": jnp.float32(0.0)}


ACTOR_FIELDS = ("actor", "actor_opt", "log_alpha", "alpha_opt")  # what actor_step changes


def _model_only(state: TrainState, frames, batch: Sequences, keys, lat_model) -> tuple[TrainState, dict]:
    """A pre-training update's rest: nothing. Its actor-critic metrics read 0 and `model_pretraining` 1. `frames`
    is not read (the host's pre-training program passes None: it resizes the model's windows alone)."""
    spec = jax.eval_shape(partial(model_frames, size=state.cfg.slac_image_size), batch.frames)
    shapes = jax.eval_shape(_actor_critic, state, spec, batch, keys, lat_model)[1]
    return state, {**jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes),
                   "model_pretraining": jnp.float32(1.0)}


def _masked_pretraining(state: TrainState, *args):
    """The actor-critic always computed, its result kept only after pre-training (jnp.where): no branch."""
    pre = state.step < state.cfg.slac_pretrain_updates
    return select_tree(pre, _model_only(state, *args), _actor_critic(state, *args))


def _model_only_program(cfg: LearnerConfig, due) -> bool:
    """Whether `due` compiles the host's pre-training program (the model step alone): False, with pre-training on."""
    return due is False and bool(cfg.slac_pretrain_updates)


def _rest(due, state: TrainState, *args):
    """The update after its model step; `args` = (frames, batch, keys, the latents' model). `due` (static): True =
    the actor-critic, False = nothing (pre-training), both as the host chose (`due_at`); "mask"; None = a lax.cond
    on state.step. Without pre-training every `due` is the actor-critic: the program has no branch."""
    cfg = state.cfg
    if _model_only_program(cfg, due):
        return _model_only(state, *args)
    if due is True or not cfg.slac_pretrain_updates:
        return _actor_critic(state, *args)
    if due == "mask":
        return _masked_pretraining(state, *args)
    return jax.lax.cond(state.step < cfg.slac_pretrain_updates, _model_only, _actor_critic, state, *args)


def _update(state: TrainState, batch: Sequences, schedule_step=None, due=None, pse=None):
    """The update, un-jitted. `schedule_step` and `pse` (drq_pses's pairs) are accepted for the loop's interface
    and not read: every stage runs every update (the paper's target update period 1, one actor step per critic
    step), except that the first `cfg.slac_pretrain_updates` updates (counted by state.step) train the model alone.
    How that switch compiles is `due` (static; `due_for`): None a lax.cond, "mask", or the host's choice (a bool:
    the actor-critic runs); with no pre-training the program has no switch whatever `due` is."""
    cfg = state.cfg
    if due not in (None, True, False, "mask"):
        raise ValueError(f"due={due!r}: None, True, False or 'mask' (slac.learner.due_for)")
    b, L = batch.reward.shape
    chex.assert_shape(batch.frames, (b, L + 1, None, None, 3))
    chex.assert_shape(batch.action, (b, L, state.action_dim))
    chex.assert_type([batch.frames, batch.action, batch.reward], [jnp.uint8, jnp.float32, jnp.float32])
    rng, k_model, *keys = jax.random.split(state.rng, 5)
    frames, model_in = _frames(cfg, batch, due)
    before = state.model
    state, m_metrics = model_step(state, model_in, batch, k_model)
    lat_model = before if cfg.slac_update_order == "released" else state.model
    state, ac_metrics = _rest(due, state, frames, batch, tuple(keys), lat_model)
    metrics = {**m_metrics, **ac_metrics, "alpha": jnp.exp(state.log_alpha), "batch_reward": jnp.mean(batch.reward)}
    return state.replace(step=state.step + 1, rng=rng), metrics


def _frames(cfg: LearnerConfig, batch: Sequences, due):
    """(every window's model frames, the model step's): the host's pre-training program (`due` False) resizes the
    model's slac_model_batch_size windows alone and returns None for the rest, which it never reads; every other
    program resizes all windows once and gives the model its first ones. A window's frames are resized alone, so
    the model's inputs are the same either way."""
    if _model_only_program(cfg, due):
        return None, model_frames(batch.frames[:cfg.slac_model_batch_size], cfg.slac_image_size)
    frames = model_frames(batch.frames, cfg.slac_image_size)
    return frames, frames[:cfg.slac_model_batch_size]


jitted_update = jax.jit(_update, donate_argnums=0, static_argnames="due")
"""The jitted `_update`, called by `update` always with one signature (as ambs_jax.learner's)."""


def update(state: TrainState, batch: Sequences, schedule_step=None, due=None, pse=None):
    """update(state, batch: Sequences) -> (state, metrics): ONE jitted SLAC step (state donated). Every call
    reaches `jitted_update` spelled the same way, so naming an argument does not compile the program again."""
    return jitted_update(state, batch, schedule_step, due=due, pse=pse)


def due_at(cfg: LearnerConfig, updates_done: int) -> bool:
    """Whether the update after `updates_done` updates runs the actor-critic (the host's static `due`): False for
    the first `slac_pretrain_updates`, the model's pre-training."""
    return int(updates_done) >= cfg.slac_pretrain_updates


def due_for(cfg: LearnerConfig, schedule: str, schedule_step: int, updates_done: int | None = None):
    """The static `due` of `update` under `schedule` (learner.SCHEDULES). Only the pre-training switch is
    scheduled: with `slac_pretrain_updates` 0 every schedule is one program (None). Otherwise "cond" -> None (a
    lax.cond on state.step: on a GPU the host reads its predicate back inside every update), "mask" -> "mask",
    "host" -> `due_at(cfg, updates_done)`, the updates done so far (state.step, which the host counts;
    `schedule_step`, the agent step, is not it: the pre-training updates are the catch-up's, all at one agent step)."""
    check_schedule(schedule)
    if not cfg.slac_pretrain_updates:
        return None
    if schedule == "host":
        if updates_done is None:
            raise ValueError("slac.learner.due_for: the host schedule with pre-training needs updates_done")
        return due_at(cfg, updates_done)
    return None if schedule == "cond" else "mask"


# ----------------------------------------------------------------------------------------------------------
# the loop's interface (ambs_jax.agents): batches, acting and its per-env history
# ----------------------------------------------------------------------------------------------------------
def sample_batch(state: TrainState, buffer, key, batch_size: int) -> Sequences:
    """B windows of L transitions from the device replay (`replay.sample_windows`), inside the update's jit."""
    return replay.sample_windows(buffer, key, batch_size, state.cfg.slac_sequence_length)


def example_batch(cfg: LearnerConfig, obs_shape: tuple, action_dim: int, batch_size: int) -> Sequences:
    L = cfg.slac_sequence_length
    return Sequences(frames=jnp.zeros((batch_size, L + 1) + tuple(obs_shape[:2]) + (3,), jnp.uint8),
                     action=jnp.zeros((batch_size, L, action_dim), jnp.float32),
                     reward=jnp.zeros((batch_size, L), jnp.float32))


class History(NamedTuple):
    """What pi reads when acting, per env: frames uint8 (..., L, H, W, 3), oldest first (the last is the current
    one), and the L - 1 actions between them (..., L - 1, A). At an episode's start every frame is the reset frame
    and every action 0 (the paper's actor has no earlier inputs there; training windows never reach before the
    episode's start)."""

    frames: jax.Array
    actions: jax.Array


@partial(jax.jit, static_argnames=("length", "action_dim"))
def _init_history(obs, length: int, action_dim: int) -> History:
    frame = jnp.asarray(obs)[..., -3:]
    frames = jnp.broadcast_to(frame[..., None, :, :, :], frame.shape[:-3] + (length,) + frame.shape[-3:])
    return History(frames, jnp.zeros(frame.shape[:-3] + (length - 1, action_dim), jnp.float32))


@jax.jit
def _push_history(history: History, action, obs) -> History:
    frame = jnp.asarray(obs)[..., -3:]
    frames = jnp.concatenate([history.frames[..., 1:, :, :, :], frame[..., None, :, :, :]], axis=-4)
    action = jnp.asarray(action, jnp.float32)
    actions = jnp.concatenate([history.actions[..., 1:, :], action[..., None, :]], axis=-2)
    return History(frames, actions)


def init_history(state: TrainState, obs) -> History:
    """The history at an episode's start from the env's observation (..., H, W, 3k) (its newest frame), any
    leading axes (seeds, worlds, eval envs)."""
    return _init_history(obs, state.cfg.slac_sequence_length, state.action_dim)


def push_history(state: TrainState, history: History, action, obs) -> History:
    """The history after `action` (..., A) led to the observation `obs` (..., H, W, 3k)."""
    return _push_history(history, action, obs)


@partial(jax.jit, static_argnames="deterministic")
def act(state: TrainState, history: History, key, deterministic: bool = False):
    """Action in [-1, 1]^A from a History of one env ((L, H, W, 3), (L - 1, A)) or of B envs (leading B)."""
    nets, cfg = state.nets, state.cfg
    single = history.frames.ndim == 4
    frames, actions = (history.frames[None], history.actions[None]) if single else history
    features = nets.encoder.apply(state.model["encoder"], model_frames(frames, cfg.slac_image_size))
    mean, log_std = nets.actor.apply(state.actor, features, actions)
    a = jnp.tanh(mean) if deterministic else losses.squashed_gaussian(mean, log_std, key)[0]
    return a[0] if single else a
