"""The update's every-2nd actor / target schedule compiled three ways (learner.SCHEDULES): a lax.cond on the traced
step, two host-chosen variants (learner.due_at), and masked arithmetic. They are the same maths: 20 updates give
bit-equal parameters and metrics on the CPU, and a training run under the host schedule equals one under the cond.
Also the flat optimisers (LearnerConfig.flat_optimizers): the same maths to float32 rounding.
"""
from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import learner, steps, training
from ambs_jax.config import RunConfig
from ambs_jax.logging import read_csv
from tests.conftest import assert_equal_but_rounding, restore_latest, state_template, synthetic_batch, tiny_config


def _run_updates(cfg, due_of, n=20, schedule_step=None):
    """n jitted updates from one fresh state; due_of(i) is the `due` of update i. Returns (state, metrics list)."""
    state = learner.create(cfg, (84, 84, 9), 6, jax.random.PRNGKey(0))
    metrics = []
    for i in range(n):
        step = i if schedule_step is None else schedule_step
        state, m = learner.update(state, synthetic_batch(8, seed=i), step, due=due_of(i))
        metrics.append(m)
    return state, metrics


def _assert_bit_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_due_at_follows_the_every_k_schedule():
    cfg = tiny_config(actor_update_every=2, target_update_every=3)
    assert [learner.due_at(cfg, s) for s in range(4)] == [(True, True), (False, False), (True, False),
                                                          (False, True)]
    assert all(type(x) is bool for x in learner.due_at(cfg, 7))  # static arguments: plain, hashable bools


def test_due_for_maps_every_schedule_name_to_the_update_argument():
    """One mapping (learner.due_for) serves the loop, the benchmark, the profiler and the GPU parity script."""
    cfg = tiny_config(actor_update_every=2, target_update_every=3)
    assert [learner.due_for(cfg, "host", s) for s in range(3)] == [learner.due_at(cfg, s) for s in range(3)]
    assert learner.due_for(cfg, "cond", 5) is None and learner.due_for(cfg, "mask", 5) == "mask"
    with pytest.raises(ValueError, match="unknown update schedule 'auto'"):
        learner.due_for(cfg, "auto", 0)  # the loop resolves auto first (steps.resolve_update_schedule)


def test_the_three_schedules_give_bit_equal_updates():
    """20 updates (actor and targets on every 2nd): cond, host-chosen variants and mask agree to the bit."""
    cfg = tiny_config()
    ref_state, ref_metrics = _run_updates(cfg, lambda i: None)
    host_state, host_metrics = _run_updates(cfg, lambda i: learner.due_at(cfg, i))
    mask_state, mask_metrics = _run_updates(cfg, lambda i: "mask")
    assert int(ref_state.step) == 20
    for state, metrics in ((host_state, host_metrics), (mask_state, mask_metrics)):
        _assert_bit_equal(ref_state, state)
        _assert_bit_equal(ref_metrics, metrics)
    # the skipped updates really skipped the actor: its metrics repeat the previous update's
    assert float(ref_metrics[1]["actor_loss"]) == float(ref_metrics[0]["actor_loss"])
    assert float(ref_metrics[2]["actor_loss"]) != float(ref_metrics[1]["actor_loss"])


def test_bad_schedule_names_the_flag():
    with pytest.raises(ValueError, match="--update-schedule"):
        steps.resolve_update_schedule("branchless")
    assert steps.resolve_update_schedule("auto") == ("host" if jax.default_backend() == "gpu" else "cond")
    with pytest.raises(ValueError, match="due="):
        learner._update(learner.create(tiny_config(), (84, 84, 9), 6, jax.random.PRNGKey(0)), synthetic_batch(2),
                        due="sometimes")


def test_a_training_run_under_the_host_schedule_equals_the_cond_one(tmp_path):
    """The loop picks the variant by the agent step (catch-up updates included, all at one step): its logs and
    final parameters equal the cond schedule's (to level 1's rounding: see conftest.assert_equal_but_rounding)."""
    base = dict(task="synthetic", seed=0, env_steps=120, seed_steps=20, catchup_updates=5, batch_size=8,
                eval_every=0, eval_episodes=1, checkpoint_every=0, log_dir=str(tmp_path), episode_agent_steps=20,
                capacity=60, video=False, learner=tiny_config())
    dirs = {}
    for schedule in ("cond", "host"):
        cfg = RunConfig(run_name=schedule, **base)
        dirs[schedule] = training.train(cfg, progress=False, quiet=True, update_schedule=schedule)
    drop = {"fps", "env_ms", "learner_ms", "wall_time"}  # host timings: differ between any two runs
    logs = {k: read_csv(d / "train.csv") for k, d in dirs.items()}
    assert set(logs["cond"]) == set(logs["host"]) and len(logs["cond"]["episode"]) == 3
    for col in set(logs["cond"]) - drop:
        np.testing.assert_allclose(logs["cond"][col], logs["host"][col], rtol=1e-6, err_msg=col)
    finals = {k: restore_latest(d, state_template(tiny_config()))[1] for k, d in dirs.items()}
    assert int(finals["host"].step) == sum(logs["host"]["n_updates"]) > 5  # the catch-up's 5, then one a step
    assert_equal_but_rounding(finals["cond"], finals["host"])


def test_flat_optimizers_are_the_per_array_ones_to_float32_rounding():
    """Adam and the soft targets on one raveled vector: after 2 updates (one with actor and targets) every
    parameter, target and metric equals the per-array optimisers' to float32 rounding (XLA rounds a fused vector's
    division / square root differently, so not bit-equal). Adam divides by sqrt(v): where a gradient is ~eps a
    rounding difference moves that element by up to one step (lr), so: all within 2 lr, and all but 0.01 %
    within 1e-6; the optimiser state holds flat vectors."""
    lr = tiny_config().critic_lr
    ref, ref_m = _run_updates(tiny_config(), lambda i: None, n=2)
    flat, flat_m = _run_updates(tiny_config(flat_optimizers=True), lambda i: None, n=2)
    names = ("encoder", "critic", "actor", "model", "log_alpha", "target_encoder", "target_critic")
    diffs = np.concatenate([np.abs(np.asarray(x) - np.asarray(y)).ravel() for name in names for x, y in
                            zip(jax.tree_util.tree_leaves(getattr(ref, name)),
                                jax.tree_util.tree_leaves(getattr(flat, name)))])
    assert diffs.size > 1e6 and diffs.max() <= 2 * lr and np.mean(diffs > 1e-6) < 1e-4
    for a, b in zip(ref_m, flat_m):
        for k in a:
            np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=1e-3, atol=1e-6, err_msg=k)
    # per array: moments per parameter array; flat: one vector for the whole encoder + Q heads
    assert len(jax.tree_util.tree_leaves(flat.critic_opt)) < len(jax.tree_util.tree_leaves(ref.critic_opt)) / 5


def test_the_loops_step_counts_updates_from_the_states_step(monkeypatch):
    """steps.make_step_fn gives due_for the updates done so far: the states' step, read once at the first call
    (a fresh or a restored run), then counted on the host; the agent step is passed beside it unchanged."""
    seen = []

    class Module:
        @staticmethod
        def due_for(cfg, schedule, schedule_step, updates_done=None):
            seen.append((schedule, schedule_step, updates_done))
            return None

    monkeypatch.setattr(steps, "_jitted_step", lambda placement, seed_update: (
        lambda st, bu, ac, sc, batch_size, due: (st, ac)))
    monkeypatch.setattr(steps.agents, "of", lambda states: Module)
    states = types.SimpleNamespace(step=jnp.array([7, 7], jnp.int32), cfg=None)
    fn = steps.make_step_fn(None, "unroll", "host")
    for agent_step in (40, 40, 41):
        fn(states, None, None, agent_step, batch_size=2)
    assert seen == [("host", 40, 7), ("host", 40, 8), ("host", 41, 9)]
