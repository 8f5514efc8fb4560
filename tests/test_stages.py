"""The update's public stages: `update` is exactly their composition (with the actor / target schedule), and each
stage changes only the parts of the TrainState it owns."""
import dataclasses

import chex
import jax
import numpy as np
import pytest

from ambs_jax import learner
from conftest import synthetic_batch, tiny_config

OBS, A, B = (84, 84, 9), 6, 8
STAGES = {"critic": learner.critic_step, "representation": learner.representation_step,
          "actor": learner.actor_step, "target": learner.target_step}
JIT = {name: jax.jit(f) for name, f in STAGES.items()}


def host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def parts(state) -> dict:
    """The TrainState's array fields by name, the encoder split into its trunk / head / eta."""
    out = {f.name: getattr(state, f.name) for f in dataclasses.fields(state) if f.metadata.get("pytree_node", True)}
    enc = out.pop("encoder")
    return {**out, **{f"encoder.{k}": v for k, v in enc.items()}}


def changed(before, after) -> set:
    a, b = parts(before), parts(after)
    assert a.keys() == b.keys()
    return {k for k in a if not all(np.array_equal(x, y) for x, y in
                                    zip(jax.tree_util.tree_leaves(a[k]), jax.tree_util.tree_leaves(b[k])))}


def compose(state, batch, sched):
    """The update written out by hand from the public stages (each jitted alone), the schedule in Python."""
    cfg = state.cfg
    rng, keys = learner.split_keys(state.rng)
    views = jax.jit(learner.make_views, static_argnums=0)(cfg, keys.views, batch)
    chex.assert_shape([views.obs, views.next_obs], (2, B) + OBS)
    state, metrics = JIT["critic"](state, views, batch, keys.critic)
    state, m = JIT["representation"](state, views, batch, keys.representation)
    metrics |= m
    if sched % cfg.actor_update_every == 0:
        state, m = JIT["actor"](state, views, batch, keys.actor)
    else:
        m = state.last_actor_metrics
    metrics |= m
    if sched % cfg.target_update_every == 0:
        state, _ = JIT["target"](state, views, batch, keys.target)
    return state.replace(step=state.step + 1, rng=rng), metrics


@pytest.mark.parametrize("loss_form", ["official", "paper"])
def test_update_is_the_composition_of_the_stages(loss_form):
    cfg = tiny_config(loss_form=loss_form)
    ref = learner.create(cfg, OBS, A, jax.random.PRNGKey(0))
    state = learner.create(cfg, OBS, A, jax.random.PRNGKey(0))
    for i in range(3):  # schedule steps 0, 1, 2: actor and targets run, skip, run
        batch = synthetic_batch(B, OBS, A, seed=i)
        ref, ref_m = compose(ref, batch, i)
        state, m = learner.update(state, batch)
        chex.assert_trees_all_equal(host(state), host(ref))  # bit-equal
        assert set(m) == set(ref_m) | {"alpha", "batch_reward"}
        for k in ref_m:
            np.testing.assert_array_equal(m[k], ref_m[k], err_msg=k)
    assert int(state.step) == 3


@pytest.fixture(scope="module")
def stage_input():
    """A state whose online networks differ from its targets (one update with actor and targets skipped)."""
    cfg = tiny_config()
    state = learner.create(cfg, OBS, A, jax.random.PRNGKey(0))
    state, _ = learner.update(state, synthetic_batch(B, OBS, A, seed=0), 1)
    batch = synthetic_batch(B, OBS, A, seed=1)
    _, keys = learner.split_keys(state.rng)
    return state, learner.make_views(cfg, keys.views, batch), batch, keys


OWNS = {
    "critic": {"encoder.trunk", "encoder.head", "encoder.eta", "critic", "critic_opt"},
    "representation": {"encoder.trunk", "encoder.head", "model", "encoder_opt", "model_opt"},
    "actor": set(learner.ACTOR_FIELDS),
    "target": set(learner.TARGET_FIELDS),
}


@pytest.mark.parametrize("name", list(STAGES))
def test_each_stage_changes_only_its_parts(stage_input, name):
    state, views, batch, keys = stage_input
    new, metrics = JIT[name](state, views, batch, getattr(keys, name))
    chex.assert_trees_all_equal_shapes_and_dtypes(new, state)
    chex.assert_rank(list(metrics.values()), 0)
    assert changed(state, new) == OWNS[name]
    assert "encoder.eta" not in changed(state, new) or name == "critic"  # the representation loss keeps eta
    if name == "actor":
        assert set(metrics) == set(learner.ACTOR_METRICS)
        chex.assert_trees_all_equal(host(new.last_actor_metrics), host(metrics))
    if name == "target":
        assert metrics == {}


def test_representation_step_is_the_identity_without_a_representation_loss():
    cfg = tiny_config(representation="none", split_embedding=False)
    state = learner.create(cfg, OBS, A, jax.random.PRNGKey(0))
    batch = synthetic_batch(B, OBS, A)
    _, keys = learner.split_keys(state.rng)
    new, metrics = learner.representation_step(state, learner.make_views(cfg, keys.views, batch), batch,
                                               keys.representation)
    assert new is state and metrics == {}
