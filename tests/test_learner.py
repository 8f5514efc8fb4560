"""The TrainState, the one jitted update, and the gradient structure of docs/SPEC.md §3."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import learner, losses
from tests.conftest import synthetic_batch, tiny_config

OBS = (84, 84, 9)
A = 6


def leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


@pytest.fixture(scope="module")
def state0():
    return learner.create(tiny_config(), OBS, A, jax.random.PRNGKey(0))


def test_create_structure(state0):
    s = state0
    assert s.step.dtype == jnp.int32 and int(s.step) == 0
    assert set(s.encoder) == {"trunk", "head", "eta"}
    np.testing.assert_array_equal(s.encoder["eta"], np.zeros(2))
    assert set(s.model) == {"f_r", "f_d", "dyn", "decoder"}
    assert float(jnp.exp(s.log_alpha)) == pytest.approx(0.1)
    assert leaves_equal(s.target_encoder, s.encoder) and leaves_equal(s.target_critic, s.critic)
    chex.assert_trees_all_equal_shapes(s.target_encoder, s.encoder)
    assert s.target_entropy == -6.0
    # default config carries the released code's hyperparameters
    d = learner.LearnerConfig()
    assert (d.loss_form, d.critic_lr, d.alpha_lr, d.critic_tau, d.encoder_tau, d.init_temperature) == (
        "official", 5e-4, 1e-4, 0.01, 0.05, 0.1)


def test_act_shapes(state0):
    obs = synthetic_batch(3, OBS, A).obs
    a = learner.act(state0, obs, jax.random.PRNGKey(1))
    chex.assert_shape(a, (3, A))
    a1 = learner.act(state0, obs[0], jax.random.PRNGKey(1), deterministic=True)
    chex.assert_shape(a1, (A,))
    assert np.all(np.abs(np.asarray(a)) <= 1)
    np.testing.assert_array_equal(a1, learner.act(state0, obs[0], jax.random.PRNGKey(2), deterministic=True))


def test_actor_loss_leaves_conv_unchanged_and_critic_loss_moves_eta(state0):
    s, nets, cfg = state0, state0.nets, state0.cfg
    batch = synthetic_batch(4, OBS, A)
    # actor loss: gradients only w.r.t. the actor's own params; the conv output is stopped inside
    def actor_obj(enc, actor):
        conv, h = losses.encode(nets, enc, batch.obs)
        z, _ = losses.critic_input(h, enc["eta"], cfg)
        return losses.actor_loss(actor, nets, cfg, conv, z, s.critic["q"], s.log_alpha, jax.random.PRNGKey(0))[0]

    g_enc, g_actor = jax.jit(jax.grad(actor_obj, argnums=(0, 1)))(s.encoder, s.actor)  # jit: one program, not op by op
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(g_enc))
    assert any(float(jnp.abs(x).max()) > 0.0 for x in jax.tree_util.tree_leaves(g_actor))
    # critic loss: eta gets a gradient
    views = jnp.stack([batch.obs, batch.obs])
    g = jax.jit(jax.grad(lambda p: losses.critic_loss(p, nets, cfg, views, batch.action, batch.reward)[0]))(
        {"encoder": s.encoder, "q": s.critic["q"]})
    assert float(jnp.abs(g["encoder"]["eta"]).max()) > 0


def test_update_order_targets_and_optimiser_states():
    s = learner.create(tiny_config(), OBS, A, jax.random.PRNGKey(0))
    before = host(s)
    batch = synthetic_batch(8, OBS, A)
    s1, m = learner.update(s, batch)  # schedule step 0: actor + targets update
    after = host(s1)
    assert int(s1.step) == 1
    # the representation loss never moves eta; only the critic loss does (and it did)
    assert not np.array_equal(after.encoder["eta"], before.encoder["eta"])
    # targets: exactly (1 - tau) old + tau new, for the encoder (tau 0.05, incl. eta) and Q heads (tau 0.01)
    for t_new, t_old, online in zip(jax.tree_util.tree_leaves(after.target_encoder),
                                    jax.tree_util.tree_leaves(before.target_encoder),
                                    jax.tree_util.tree_leaves(after.encoder)):
        np.testing.assert_allclose(t_new, 0.95 * t_old + 0.05 * online, rtol=1e-5, atol=1e-7)
    for t_new, t_old, online in zip(jax.tree_util.tree_leaves(after.target_critic),
                                    jax.tree_util.tree_leaves(before.target_critic),
                                    jax.tree_util.tree_leaves(after.critic)):
        np.testing.assert_allclose(t_new, 0.99 * t_old + 0.01 * online, rtol=1e-5, atol=1e-7)
    assert not leaves_equal(after.actor, before.actor)
    # the encoder's two Adam states are separate and differ
    mu_critic = s1.critic_opt[1][0].mu["encoder"]["trunk"]
    mu_rep = s1.encoder_opt[0].mu["trunk"]
    assert not leaves_equal(mu_critic, mu_rep)
    assert any(float(jnp.abs(x).max()) > 0 for x in jax.tree_util.tree_leaves(mu_rep))

    # schedule step 1: neither the actor nor the targets move; the critic and encoder still do
    s2, m2 = learner.update(s1, batch)
    after2 = host(s2)
    assert leaves_equal(after2.target_encoder, after.target_encoder)
    assert leaves_equal(after2.target_critic, after.target_critic)
    assert leaves_equal(after2.actor, after.actor)
    assert float(after2.log_alpha) == float(after.log_alpha)
    assert not leaves_equal(after2.encoder["trunk"], after.encoder["trunk"])
    assert not leaves_equal(after2.model, after.model)
    # the actor metrics of the skipped step are the last actor update's
    assert float(m2["actor_loss"]) == float(m["actor_loss"])


def test_representation_step_leaves_eta_unchanged():
    """Isolate step 3: gradients of the representation loss have no eta leaf, and its update keeps eta."""
    s = learner.create(tiny_config(), OBS, A, jax.random.PRNGKey(0))
    batch = synthetic_batch(8, OBS, A)
    rep_params = {"encoder": {"trunk": s.encoder["trunk"], "head": s.encoder["head"]}, "model": s.model}
    views = jnp.stack([batch.obs, batch.obs])
    eta = jnp.array([0.2, -0.1])
    g_eta = jax.jit(jax.grad(lambda e: losses.representation_loss(
        rep_params, s.nets, s.cfg, losses.RepresentationInputs(e, s.actor, views, batch.next_obs, batch.action,
                                                               batch.reward, jnp.arange(8)[::-1]),
        jax.random.PRNGKey(0))[0]))(eta)
    np.testing.assert_array_equal(g_eta, np.zeros(2))


def test_schedule_step_controls_actor_and_targets():
    s = learner.create(tiny_config(), OBS, A, jax.random.PRNGKey(0))
    before = host(s)
    s1, _ = learner.update(s, synthetic_batch(8, OBS, A), 1001)  # odd agent step: no actor, no targets
    after = host(s1)
    assert leaves_equal(after.actor, before.actor) and leaves_equal(after.target_critic, before.target_critic)


def test_update_compiles_once_however_the_call_names_its_arguments(tiny_cfg):
    """update(s, b, 1), update(s, b, 1, due=None) and update(s, b, schedule_step=1, due=None, pse=None) are one
    program: jax.jit keys its cache on the keywords a call names, and the second spelling used to compile the same
    program again. The states are all outputs of an update (committed arrays), so only the spelling differs."""
    s = learner.create(tiny_cfg, (84, 84, 9), 6, jax.random.PRNGKey(0))
    s, _ = learner.update(s, synthetic_batch(8, seed=0), 1)
    n = learner.jitted_update._cache_size()
    s, _ = learner.update(s, synthetic_batch(8, seed=1), 1, due=None)
    s, _ = learner.update(s, synthetic_batch(8, seed=2), schedule_step=1, due=None, pse=None)
    assert learner.jitted_update._cache_size() == n
    assert int(s.step) == 3


@pytest.mark.parametrize("form", ["official", "paper"])
def test_twenty_updates_compile_once_finite_and_deterministic(form):
    cfg = tiny_config(loss_form=form)
    batches = [synthetic_batch(8, OBS, A, seed=i) for i in range(20)]

    def run():
        s = learner.create(cfg, OBS, A, jax.random.PRNGKey(42))
        start = host(s.encoder)
        ms = []
        for b in batches:
            s, m = learner.update(s, b)
            ms.append(m)
        return s, host(ms), start

    n_before = learner.jitted_update._cache_size()
    s_a, ms_a, start = run()
    assert learner.jitted_update._cache_size() - n_before <= 1  # one compilation for 20 calls
    s_b, ms_b, _ = run()
    assert learner.jitted_update._cache_size() - n_before <= 1
    assert int(s_a.step) == 20
    expected = {"critic_loss", "actor_loss", "alpha_loss", "representation_loss", "model_loss", "alpha", "c",
                "phi_r_norm", "phi_d_norm", "q1", "q2", "batch_reward", "entropy"}
    assert expected <= set(ms_a[-1])
    for m in ms_a:
        for k, v in m.items():
            assert np.isfinite(v), (k, v)
    for ma, mb in zip(ms_a, ms_b):  # same key, same batches -> same metrics, bit for bit
        for k in ma:
            assert ma[k] == mb[k], k
    assert not leaves_equal(host(s_a.encoder), start)  # parameters actually moved


def test_update_many_matches_sequential_updates():
    cfg = tiny_config()
    batches = [synthetic_batch(4, OBS, A, seed=i) for i in range(3)]
    s = learner.create(cfg, OBS, A, jax.random.PRNGKey(5))
    for b in batches:
        s, m = learner.update(s, b)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *batches)
    s2, ms = learner.update_many(learner.create(cfg, OBS, A, jax.random.PRNGKey(5)), stacked)
    chex.assert_shape(ms["critic_loss"], (3,))
    chex.assert_trees_all_close(host(s.encoder), host(s2.encoder), rtol=1e-3, atol=1e-5)  # float reassociation
    np.testing.assert_allclose(ms["critic_loss"][-1], m["critic_loss"], rtol=1e-4)


def test_bfloat16_conv_trunk_keeps_float32_params_and_tracks_float32():
    """conv_dtype='bfloat16': the trunk computes in bf16 but params, features, metrics stay float32, close to the
    float32 trunk's; an update runs, is finite and moves the params."""
    cfg32, cfg16 = tiny_config(), tiny_config(conv_dtype="bfloat16")
    s32 = learner.create(cfg32, OBS, A, jax.random.PRNGKey(3))
    s16 = learner.create(cfg16, OBS, A, jax.random.PRNGKey(3))
    assert leaves_equal(s32.encoder, s16.encoder)  # the dtype changes compute only, not the init
    batch = synthetic_batch(4, OBS, A, seed=5)
    f32, h32 = losses.encode(s32.nets, s32.encoder, batch.obs)
    f16, h16 = losses.encode(s16.nets, s16.encoder, batch.obs)
    chex.assert_type(f16, jnp.float32)
    chex.assert_equal_shape([f16, f32])
    chex.assert_type(h16, jnp.float32)
    np.testing.assert_allclose(np.asarray(f16), np.asarray(f32), rtol=0.05, atol=0.02)
    np.testing.assert_allclose(np.asarray(h16), np.asarray(h32), rtol=0.05, atol=0.05)
    enc0 = host(s16.encoder)
    s1, m = learner.update(s16, batch)  # donates s16
    for leaf in jax.tree_util.tree_leaves((s1.encoder, s1.critic, s1.actor, s1.model)):
        chex.assert_type(leaf, jnp.float32)
    assert all(np.isfinite(v) for v in host(m).values())
    assert not leaves_equal(host(s1.encoder), enc0)
    with pytest.raises(ValueError, match="conv_dtype"):
        tiny_config(conv_dtype="float16").validate()
