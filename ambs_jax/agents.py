"""Which learner module an agent uses: `ambs_jax.learner` (ambs, sac, drq, dbc, dbc_drq: one-step transitions,
frame stacks) or `ambs_jax.slac.learner` (slac: windows of transitions and a per-env acting history).

Both modules present the interface the loop calls (ambs_jax.steps, ambs_jax.training, ambs_jax.evaluation):
    create(cfg, obs_shape, action_dim, key) -> TrainState
    sample_batch(state, buffer, key, batch_size) -> the update's batch, from the device replay
    example_batch(cfg, obs_shape, action_dim, batch_size) -> a batch of zeros of the right structure
    _update(state, batch, schedule_step, due) -> (state, metrics)
    due_for(cfg, schedule, step, updates_done=None) -> its static `due` (SLAC's reads the updates done so far)
    init_history(state, obs) / push_history(state, history, action, obs) -> what `act` reads (AMBS: obs itself)
    act(state, history, key, deterministic=False) -> actions
`cfg.agent` is static (a TrainState's cfg is not a pytree leaf), so the choice is made at trace time.
"""
from __future__ import annotations

from ambs_jax import learner
from ambs_jax.config import LearnerConfig


def learner_module(cfg: LearnerConfig):
    """The module implementing `cfg.agent`'s learner (the interface above)."""
    if cfg.agent == "slac":
        from ambs_jax.slac import learner as slac_learner

        return slac_learner
    return learner


def of(state):
    """The learner module of a TrainState (one seed's or the seeds' stacked one)."""
    return learner_module(state.cfg)


def init_history(state, obs):
    return of(state).init_history(state, obs)


def push_history(state, history, action, obs):
    return of(state).push_history(state, history, action, obs)
