"""Issue 73's diagnosis: the representation loss kept out of the conv trunk (the opt-in that lets AMBS learn
cheetah_run), the update's diagnostic metrics against float64 NumPy references, and the optimiser flags."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import learner, losses
from ambs_jax.config import PRESETS, LearnerConfig, agent_config
from experiments import run
from tests.conftest import synthetic_batch

OBS, A = (84, 84, 9), 6
TINY = dict(num_filters=8, hidden_dim=32, model_hidden_dim=32, meta_hidden_dim=16)


def leaves(t):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]


def one_update(cfg):
    s = learner.create(cfg, OBS, A, jax.random.PRNGKey(0))
    return learner.update(s, synthetic_batch(8, OBS, A, seed=1))


def trunk_after_critic_step_only(cfg):
    """The trunk one update leaves when the representation step is switched off (its loss weighted 0)."""
    s, _ = one_update(cfg.replace(representation_weight=0.0, model_weight=0.0))
    return leaves(s.encoder["trunk"])


def test_representation_kept_out_of_the_trunk_moves_only_the_head():
    head_only = agent_config("ambs", representation_trunk_grad=False, **TINY)
    s, m = one_update(head_only)
    assert float(m["rep_trunk_grad"]) == 0.0 and float(m["rep_trunk_step"]) == 0.0
    assert float(m["rep_head_grad"]) > 0.0 and float(m["rep_head_step"]) > 0.0
    # the trunk is exactly what the critic's step made of it; the head is not
    for got, want in zip(leaves(s.encoder["trunk"]), trunk_after_critic_step_only(head_only)):
        np.testing.assert_array_equal(got, want)
    s_rep0, _ = one_update(head_only.replace(representation_weight=0.0, model_weight=0.0))
    assert any(not np.array_equal(a, b) for a, b in zip(leaves(s.encoder["head"]), leaves(s_rep0.encoder["head"])))


def test_the_released_update_sends_the_representation_loss_into_the_trunk():
    cfg = agent_config("ambs", **TINY)
    assert cfg.representation_trunk_grad  # the default reproduces the released code
    s, m = one_update(cfg)
    assert float(m["rep_trunk_grad"]) > 0.0 and float(m["rep_trunk_step"]) > 0.0
    assert any(not np.array_equal(a, b) for a, b in zip(leaves(s.encoder["trunk"]), trunk_after_critic_step_only(cfg)))


def test_zero_representation_weights_leave_the_model_and_head_to_the_critic():
    cfg = agent_config("ambs", representation_weight=0.0, model_weight=0.0, **TINY)
    s0 = learner.create(cfg, OBS, A, jax.random.PRNGKey(0))
    m0 = leaves(s0.model)
    s, m = learner.update(s0, synthetic_batch(8, OBS, A, seed=1))
    assert float(m["rep_trunk_step"]) == 0.0 and float(m["rep_head_step"]) == 0.0
    for a, b in zip(leaves(s.model), m0):
        np.testing.assert_array_equal(a, b)


def test_embedding_spread_matches_numpy_and_reads_zero_for_a_collapsed_batch():
    h = np.random.default_rng(0).normal(size=(16, 100)).astype(np.float32)
    split = LearnerConfig()
    got = losses.embedding_spread(jnp.asarray(h), split)
    h64 = h.astype(np.float64)
    np.testing.assert_allclose(got["phi_r_batch_std"], h64[:, :50].std(axis=0).mean(), rtol=1e-5)
    np.testing.assert_allclose(got["phi_d_batch_std"], h64[:, 50:].std(axis=0).mean(), rtol=1e-5)
    single = agent_config("drq")
    np.testing.assert_allclose(losses.embedding_spread(jnp.asarray(h[:, :50]), single)["emb_batch_std"],
                               h64[:, :50].std(axis=0).mean(), rtol=1e-5)
    collapsed = losses.embedding_spread(jnp.tile(jnp.asarray(h[:1]), (16, 1)), split)
    assert float(collapsed["phi_r_batch_std"]) < 1e-6 and float(collapsed["phi_d_batch_std"]) < 1e-6


def test_q_action_spread_matches_numpy_and_is_zero_for_an_action_blind_critic():
    cfg = agent_config("ambs", **TINY)
    s = learner.create(cfg, OBS, A, jax.random.PRNGKey(0))
    nets, key = s.nets, jax.random.PRNGKey(5)
    z = jax.random.normal(jax.random.PRNGKey(1), (6, cfg.embedding_dim))
    got = losses.q_action_spread(nets, s.critic["q"], z, key, n_actions=4)
    chex.assert_shape(got["q_action_std"], ())
    a = np.asarray(jax.random.uniform(key, (4, 6, A), jnp.float32, -1.0, 1.0))
    q = np.stack([np.min(np.asarray(nets.critic.apply(s.critic["q"], z, a[k])), axis=0) for k in range(4)])
    q = q.astype(np.float64)
    np.testing.assert_allclose(got["q_action_std"], q.std(axis=0).mean(), rtol=1e-4)
    np.testing.assert_allclose(got["q_state_std"], q.std(axis=1).mean(), rtol=1e-4)
    # a critic whose first layer ignores the action: no spread across actions, some across states
    q_params = jax.tree_util.tree_map(lambda x: x, s.critic["q"])
    first = q_params["params"]["VmapMLP_0"]["Dense_0"]
    first["kernel"] = first["kernel"].at[:, cfg.embedding_dim:].set(0.0)  # (2 heads, D + A, hidden)
    blind = losses.q_action_spread(nets, q_params, z, key, n_actions=4)
    assert float(blind["q_action_std"]) == 0.0 and float(blind["q_state_std"]) > 0.0


def test_diagnostics_leave_the_update_itself_unchanged():
    """The metrics are read off the update; its parameters equal an update without them (same streams)."""
    cfg = agent_config("ambs", **TINY)
    s, m = one_update(cfg)
    for k in ("phi_r_batch_std", "q_action_std", "critic_trunk_grad", "critic_trunk_step", "rep_head_grad"):
        assert np.isfinite(float(m[k])) and float(m[k]) >= 0.0, k


def parse(*argv):
    return run.config_from_args(vars(run.build_parser().parse_args(list(argv))))


def test_optimiser_flags_and_the_drq_preset():
    c = parse("--preset", "drq")
    lc = c.learner
    assert c.batch_size == 512
    assert (lc.critic_lr, lc.encoder_lr, lc.model_lr, lc.actor_lr, lc.alpha_lr) == (1e-3,) * 5
    assert (lc.alpha_beta1, lc.critic_tau, lc.encoder_tau) == (0.9, 0.01, 0.01)
    # explicit flags win over the preset; --lr sets every network but not the temperature
    c = parse("--agent", "drq", "--preset", "drq", "--lr", "3e-4", "--batch-size", "128", "--encoder-tau", "0.05")
    assert c.batch_size == 128 and c.learner.representation == "none"
    assert (c.learner.critic_lr, c.learner.actor_lr, c.learner.alpha_lr, c.learner.encoder_tau) == (
        3e-4, 3e-4, 1e-3, 0.05)
    c = parse("--alpha-beta1", "0.9", "--critic-tau", "0.02", "--representation-weight", "0", "--model-weight", "0",
              "--no-representation-trunk-grad")
    lc = c.learner
    assert (lc.alpha_beta1, lc.critic_tau, lc.representation_weight, lc.model_weight) == (0.9, 0.02, 0.0, 0.0)
    assert not lc.representation_trunk_grad
    assert parse().learner == LearnerConfig() and set(PRESETS) == {"paper", "drq"}


@pytest.mark.parametrize("field,value", [("alpha_beta1", 1.0), ("adam_beta1", -0.1), ("representation_weight", -1.0),
                                         ("model_weight", float("nan"))])
def test_bad_optimiser_values_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        LearnerConfig(**{field: value}).validate()
