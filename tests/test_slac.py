"""SLAC (ambs_jax/slac): the ELBO terms against float64 NumPy, the posterior's factorisation, shapes at the paper's
sizes, one update, acting with its history, the replay's windows against a brute-force reference, and (slow)
a training run and the benchmark end to end."""
import dataclasses
import json
import math
import re
import types
from functools import partial

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import agents, learner, replay, training
from ambs_jax.config import RunConfig, agent_config
from ambs_jax.logging import read_csv
from ambs_jax.slac import elbo, model
from ambs_jax.slac import learner as slac
from ambs_jax.types import Sequences
from tests import np_ref
from tests.conftest import restore_latest

# tiny widths: the structure is the paper's, sizes are not (16 x 16 frames: four stride-2 convs reach 1 x 1)
TINY = dict(slac_base_depth=4, slac_latent1_dim=4, slac_latent2_dim=8, slac_model_hidden_dim=16, hidden_dim=16,
            slac_image_size=16, slac_sequence_length=3, slac_model_batch_size=2)
OBS, A = (20, 20, 9), 2  # 20 x 20 env frames: the model's input is resized to 16 x 16


@pytest.fixture(scope="module")
def tiny():
    """(config, a fresh TrainState) of the tiny SLAC, created once for the module (don't donate it)."""
    cfg = agent_config("slac", **TINY)
    return cfg, slac.create(cfg, OBS, A, jax.random.PRNGKey(0))


def host(t):
    return jax.tree_util.tree_map(np.asarray, t)


def same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def windows(b=4, L=3, hw=OBS[:2], seed=0) -> Sequences:
    rng = np.random.default_rng(seed)
    return Sequences(frames=jnp.asarray(rng.integers(0, 256, (b, L + 1) + hw + (3,), dtype=np.uint8)),
                     action=jnp.asarray(rng.uniform(-1, 1, (b, L, A)).astype(np.float32)),
                     reward=jnp.asarray(rng.uniform(0, 1, (b, L)).astype(np.float32)))


# ----------------------------------------------------------------------------------------------------------
# the ELBO's terms against float64 NumPy
# ----------------------------------------------------------------------------------------------------------
def test_gaussian_log_prob_and_kl_match_float64_references():
    rng = np.random.default_rng(0)
    x, m, mp = (rng.normal(size=(3, 5)) for _ in range(3))
    s, sp = rng.uniform(0.2, 2.0, (3, 5)), rng.uniform(0.2, 2.0, (3, 5))
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    np.testing.assert_allclose(elbo.gaussian_log_prob(f32(x), f32(m), f32(s)),
                               np_ref.gaussian_log_prob(x, m, s).sum(-1), rtol=1e-5)
    np.testing.assert_allclose(elbo.kl_diag_gaussians(f32(m), f32(s), f32(mp), f32(sp)),
                               np_ref.kl_diag_gaussians(m, s, mp, sp), rtol=1e-5, atol=1e-6)
    # KL(q || q) = 0 and KL >= 0; a Monte Carlo estimate agrees with the analytic value
    np.testing.assert_allclose(elbo.kl_diag_gaussians(f32(m), f32(s), f32(m), f32(s)), 0.0, atol=1e-6)
    assert np.all(np.asarray(elbo.kl_diag_gaussians(f32(m), f32(s), f32(mp), f32(sp))) > 0)
    z = m[0] + s[0] * rng.normal(size=(200_000, 5))
    mc = np.mean(np_ref.gaussian_log_prob(z, m[0], s[0]).sum(-1) - np_ref.gaussian_log_prob(z, mp[0], sp[0]).sum(-1))
    assert abs(mc - np_ref.kl_diag_gaussians(m[0], s[0], mp[0], sp[0])) < 0.05


def test_sequence_elbo_matches_the_loops_on_a_tiny_fixed_example():
    """B = 2 windows of T = 3 frames (2 x 2 pixels), 2 rewards, 2-d z1: elbo_terms' ELBO equals the explicit sum
    over batch, time and pixels; the terms have the per-step shapes."""
    rng = np.random.default_rng(1)
    b, t, d = 2, 3, 2
    frames, x_mean = rng.uniform(0, 1, (b, t, 2, 2, 3)), rng.uniform(0, 1, (b, t, 2, 2, 3))
    rewards, r_mean, r_std = rng.normal(size=(b, t - 1)), rng.normal(size=(b, t - 1)), rng.uniform(0.5, 2, (b, t - 1))
    qm, pm = rng.normal(size=(b, t, d)), rng.normal(size=(b, t, d))
    qs, ps = rng.uniform(0.3, 1.5, (b, t, d)), rng.uniform(0.3, 1.5, (b, t, d))
    pm[:, 0], ps[:, 0] = 0.0, 1.0  # p(z1_1) = N(0, I)
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    post = elbo.Posterior(z1=f32(qm), z2=f32(qm), q_mean=f32(qm), q_std=f32(qs), p_mean=f32(pm), p_std=f32(ps))
    x_std = math.sqrt(0.1)
    terms = elbo.elbo_terms(f32(frames), f32(x_mean), x_std, f32(rewards), f32(r_mean), f32(r_std), post)
    chex.assert_shape([terms.image_ll, terms.kl], (b, t))
    chex.assert_shape(terms.reward_ll, (b, t - 1))
    want = np_ref.slac_elbo(frames, x_mean, x_std, rewards, r_mean, r_std, qm, qs, pm, ps)
    np.testing.assert_allclose(terms.elbo, want, rtol=1e-5)


# ----------------------------------------------------------------------------------------------------------
# the model
# ----------------------------------------------------------------------------------------------------------
def test_posterior_follows_the_papers_factorisation(tiny):
    """q(z1_1 | x_1) against p(z1_1) = N(0, I); for t >= 1 the prior p(z1_{t+1} | z2_t, a_t) and the posterior
    q(z1_{t+1} | x_{t+1}, z2_t, a_t) are those networks at the posterior's own samples; z2 comes from p's
    networks (shared with q): with their std near 0 (a huge negative bias) z2 is their mean."""
    cfg, s = tiny
    nets, params = s.nets, host(s.model)
    for name in ("p_z2_first", "p_z2"):  # std = softplus(-1e4) + 1e-5: z2 = mean to ~1e-5
        params[name]["params"]["std"]["bias"] = np.full_like(params[name]["params"]["std"]["bias"], -1e4)
    b, L = 2, cfg.slac_sequence_length
    rng = np.random.default_rng(3)
    feats = jnp.asarray(rng.normal(size=(b, L + 1, 8 * cfg.slac_base_depth)), jnp.float32)
    acts = jnp.asarray(rng.uniform(-1, 1, (b, L, A)), jnp.float32)
    post = jax.jit(lambda p, f, a, k: elbo.filter_posterior(nets, p, f, a, k))(params, feats, acts,
                                                                             jax.random.PRNGKey(1))
    chex.assert_shape([post.z1, post.q_mean], (b, L + 1, cfg.slac_latent1_dim))
    chex.assert_shape(post.z2, (b, L + 1, cfg.slac_latent2_dim))
    np.testing.assert_array_equal(post.p_mean[:, 0], 0.0)
    np.testing.assert_array_equal(post.p_std[:, 0], 1.0)
    qm0, qs0 = nets.q_z1_first.apply(params["q_z1_first"], feats[:, 0])
    np.testing.assert_allclose(post.q_mean[:, 0], qm0, rtol=1e-6)
    np.testing.assert_allclose(post.z2[:, 0], nets.p_z2_first.apply(params["p_z2_first"], post.z1[:, 0])[0],
                               atol=1e-4)
    for t in range(L):
        pm, ps = nets.p_z1.apply(params["p_z1"], post.z2[:, t], acts[:, t])
        qm, qs = nets.q_z1.apply(params["q_z1"], feats[:, t + 1], post.z2[:, t], acts[:, t])
        np.testing.assert_allclose(post.p_mean[:, t + 1], pm, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(post.p_std[:, t + 1], ps, rtol=1e-5)
        np.testing.assert_allclose(post.q_mean[:, t + 1], qm, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(post.q_std[:, t + 1], qs, rtol=1e-5)
        z2 = nets.p_z2.apply(params["p_z2"], post.z1[:, t + 1], post.z2[:, t], acts[:, t])[0]
        np.testing.assert_allclose(post.z2[:, t + 1], z2, atol=1e-4)


def test_shapes_at_the_papers_sizes():
    """The default config (the paper's App. B) traced, not compiled: 64 x 64 frames -> 256 features, the decoder
    back to 64 x 64 x 3, z = 32 + 256, the actor on 8 features and 7 actions; an update's metrics are scalars."""
    cfg = agent_config("slac")
    sizes = (cfg.slac_sequence_length, cfg.slac_latent1_dim, cfg.slac_latent2_dim, cfg.slac_image_size)
    assert sizes == (8, 32, 256, 64)
    assert (cfg.model_lr, cfg.critic_lr, cfg.actor_lr, cfg.alpha_lr, cfg.critic_tau) == (1e-4, 3e-4, 3e-4, 3e-4, 0.005)
    nets = model.make_networks(cfg, 6)
    s = jax.eval_shape(lambda k: slac.create(cfg, (84, 84, 9), 6, k), jax.random.PRNGKey(0))
    x = jax.ShapeDtypeStruct((2, 9, 64, 64, 3), jnp.float32)
    f = jax.eval_shape(lambda p, x: nets.encoder.apply(p, x), s.model["encoder"], x)
    assert f.shape == (2, 9, 256)
    img = jax.eval_shape(lambda p, z: nets.decoder.apply(p, z), s.model["decoder"],
                         jax.ShapeDtypeStruct((2, 9, 288), jnp.float32))
    assert img.shape == (2, 9, 64, 64, 3)
    assert s.model["encoder"]["params"]["Conv_4"]["kernel"].shape == (4, 4, 256, 256)
    assert s.model["decoder"]["params"]["ConvTranspose_0"]["kernel"].shape == (4, 4, 288, 256)
    assert s.actor["params"]["mlp"]["Dense_0"]["kernel"].shape == (8 * 256 + 7 * 6, 256)
    batch = slac.example_batch(cfg, (84, 84, 9), 6, 4)
    assert batch.frames.shape == (4, 9, 84, 84, 3) and batch.frames.dtype == jnp.uint8
    _, m = jax.eval_shape(slac._update, s, batch)
    assert all(v.shape == () and v.dtype == jnp.float32 for v in m.values())


def test_one_update_changes_every_part_and_stays_finite(tiny):
    cfg, s = tiny
    s0 = host(s)
    s, m = slac.update(jax.tree_util.tree_map(jnp.copy, s), windows())  # a copy: the update donates its state
    s1 = host(s)
    assert int(s1.step) == 1
    for k in ("model_loss", "image_log_lik", "reward_log_lik", "kl_z1", "critic_loss", "actor_loss", "alpha_loss",
              "entropy", "alpha", "q1", "target_q"):
        assert np.isfinite(float(m[k])), k
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(s1))
    for part in model.MODEL_PARTS:  # every network of the latent model learns from the ELBO
        assert not same(s1.model[part], s0.model[part]), part
    assert not same(s1.critic, s0.critic) and not same(s1.actor, s0.actor)
    assert float(s1.log_alpha) != float(s0.log_alpha)
    # the target critic moved tau of the way towards the updated critic (it started equal to the critic)
    for t, c0, c1 in zip(*(jax.tree_util.tree_leaves(x) for x in (s1.target_critic, s0.critic, s1.critic))):
        np.testing.assert_allclose(t, c0 + cfg.critic_tau * (c1 - c0), rtol=1e-5, atol=1e-7)
    # -ELBO per window is the model loss: pixels in [0, 1] with std sqrt(0.1) make it large and positive at init
    assert float(m["model_loss"]) == pytest.approx(-(float(m["image_log_lik"]) + float(m["reward_log_lik"])
                                                     - float(m["kl_z1"])), rel=1e-4)


def test_update_compiles_once_however_the_call_names_its_arguments(tiny):
    """slac.update(s, w, 1), slac.update(s, w, 1, due=None) and slac.update(s, w, schedule_step=1, due=None,
    pse=None) are one program (jax.jit keys its cache on the keywords a call names; as tests/test_learner.py for
    AMBS). The states are all outputs of an update, so only the spelling differs."""
    _, s = tiny
    s, _ = slac.update(jax.tree_util.tree_map(jnp.copy, s), windows(seed=0), 1)
    n = slac.jitted_update._cache_size()
    s, _ = slac.update(s, windows(seed=1), 1, due=None)
    s, _ = slac.update(s, windows(seed=2), schedule_step=1, due=None, pse=None)
    assert slac.jitted_update._cache_size() == n
    assert int(s.step) == 3


def test_pretrain_updates_train_the_model_alone_then_everything(tiny):
    """--slac-pretrain-updates 2: updates 0 and 1 move the latent model only (critic, actor, alpha, target exactly
    as they were; their metrics 0, model_pretraining 1); update 2 trains everything. Without it the default
    update trains everything from the first (test above)."""
    cfg, s = tiny
    cfg2 = dataclasses.replace(cfg, slac_pretrain_updates=2)
    cfg2.validate()
    s = jax.tree_util.tree_map(jnp.copy, s).replace(cfg=cfg2)
    s0 = host(s)
    for i in range(2):
        s, m = slac.update(s, windows(seed=i))
        assert float(m["model_pretraining"]) == 1.0 and float(m["critic_loss"]) == 0.0
        assert np.isfinite(float(m["model_loss"]))
    s2 = host(s)
    assert int(s2.step) == 2
    for part in model.MODEL_PARTS:
        assert not same(s2.model[part], s0.model[part]), part
    for name in ("critic", "actor", "target_critic", "log_alpha", "critic_opt", "actor_opt", "alpha_opt"):
        assert same(getattr(s2, name), getattr(s0, name)), name
    s, m = slac.update(s, windows(seed=2))
    s3 = host(s)
    assert float(m["model_pretraining"]) == 0.0 and float(m["critic_loss"]) > 0.0
    assert not same(s3.critic, s2.critic) and not same(s3.actor, s2.actor) and float(s3.log_alpha) != float(s2.log_alpha)
    with pytest.raises(ValueError, match="--slac-pretrain-updates"):
        dataclasses.replace(cfg, slac_pretrain_updates=-1).validate()


def test_the_released_order_reads_the_state_before_the_update(tiny):
    """slac_update_order "released" (the authors' one gradient tape): the model step is the paper order's (the same
    model after it); the critic's and actor's metrics are critic_step's and actor_step's on latents of the model
    BEFORE its step, the actor's on the critic before its step (stages run by hand from the state before the
    update, with its keys). The paper order's actor-critic reads the updated model and critic: different numbers."""
    cfg, s0 = tiny
    b = windows(seed=5)
    s_rel, m_rel = slac.update(jax.tree_util.tree_map(jnp.copy, s0).replace(
        cfg=dataclasses.replace(cfg, slac_update_order="released")), b)
    s_pap, m_pap = slac.update(jax.tree_util.tree_map(jnp.copy, s0), b)
    assert same(host(s_rel.model), host(s_pap.model))
    _, _, k_latent, k_critic, k_actor = jax.random.split(s0.rng, 5)  # as _update splits the state's key
    lat = slac.latents(s0, slac.model_frames(b.frames, cfg.slac_image_size), b, k_latent)
    ref = {**slac.critic_step(s0, lat, b, k_critic)[1], **slac.actor_step(s0, lat, b, k_actor)[1]}
    for k in ("critic_loss", "q1", "q2", "target_q", "actor_loss", "entropy"):
        np.testing.assert_allclose(float(m_rel[k]), float(ref[k]), rtol=1e-6, err_msg=k)
    for k in ("q1", "actor_loss"):  # the paper order: ~1e-3 away after one update
        assert not np.isclose(float(m_pap[k]), float(ref[k]), rtol=1e-4), k
    with pytest.raises(ValueError, match="--slac-update-order"):
        dataclasses.replace(cfg, slac_update_order="tape").validate()


def test_the_update_has_no_loop_on_the_gpu(tiny):
    """The filter's 8-step scan is unrolled, so the update lowered for CUDA (exported here on the CPU) has no while
    loop: each iteration of one made the host read its predicate back (the SLAC profile's ~2.5 ms gap an update,
    before a `loop_compare` kernel). The rolled scan gave three: the model loss's filter, its gradient, the
    latents' filter. The pre-training switch is a conditional only under the cond schedule (due None); the host's
    two variants (due True / False) and the mask have none."""
    cfg, s = tiny
    for pretrain, due, conds in ((0, None, 0), (2, None, 1), (2, True, 0), (2, False, 0), (2, "mask", 0)):
        s2 = s.replace(cfg=dataclasses.replace(cfg, slac_pretrain_updates=pretrain))
        fn = jax.jit(partial(slac._update, due=due))
        text = jax.export.export(fn, platforms=["cuda"])(s2, windows()).mlir_module()
        assert text.count("stablehlo.while") == 0, (pretrain, due)
        assert text.count("stablehlo.case") == conds, (pretrain, due)


def test_due_for_schedules_only_the_pretraining_switch():
    """slac.due_for: no pre-training -> one program (None) under every schedule; with it, cond -> None, mask ->
    "mask", host -> whether the updates done so far have finished the pre-training (plain bools: static)."""
    cfg = agent_config("slac", **TINY)
    assert [slac.due_for(cfg, x, 5) for x in learner.SCHEDULES] == [None] * 3
    pre = dataclasses.replace(cfg, slac_pretrain_updates=3)
    assert slac.due_for(pre, "cond", 5) is None and slac.due_for(pre, "mask", 5) == "mask"
    assert [slac.due_for(pre, "host", 40, updates_done=n) for n in range(5)] == [False] * 3 + [True] * 2
    assert all(type(slac.due_for(pre, "host", 0, updates_done=n)) is bool for n in (0, 9))
    with pytest.raises(ValueError, match="updates_done"):
        slac.due_for(pre, "host", 40)  # the agent step is not the update count
    with pytest.raises(ValueError, match="unknown update schedule 'auto'"):
        slac.due_for(cfg, "auto", 0)
    with pytest.raises(ValueError, match="due="):
        slac._update(slac.create(cfg, OBS, A, jax.random.PRNGKey(0)), windows(), due="sometimes")


def test_the_pretraining_schedules_give_equal_updates(tiny):
    """2 pre-training updates then 2 full ones, the switch compiled three ways: cond (a lax.cond on state.step),
    the host's two variants, the mask. The host's equal the cond's to the bit; the mask's too but for two
    optimiser moments 1 ulp apart (XLA fuses the selected Adam step differently, at level 2 as at the suite's 1)."""
    cfg, s0 = tiny
    cfg = dataclasses.replace(cfg, slac_pretrain_updates=2)
    runs = {}
    for name, due_of in (("cond", lambda i: None), ("host", lambda i: slac.due_at(cfg, i)),
                         ("mask", lambda i: "mask")):
        s, ms = jax.tree_util.tree_map(jnp.copy, s0).replace(cfg=cfg), []
        for i in range(4):
            s, m = slac.update(s, windows(seed=i), due=due_of(i))
            ms.append(m)
        runs[name] = (host(s), host(ms))
    assert [float(m["model_pretraining"]) for m in runs["cond"][1]] == [1.0, 1.0, 0.0, 0.0]
    assert same(runs["cond"], runs["host"])
    unequal = 0
    for x, y in zip(jax.tree_util.tree_leaves(runs["cond"]), jax.tree_util.tree_leaves(runs["mask"])):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-7)
        unequal += int(np.sum(x != y))
    assert unequal <= 4
    assert same((runs["cond"][0].model, runs["cond"][0].critic, runs["cond"][0].actor),
                (runs["mask"][0].model, runs["mask"][0].critic, runs["mask"][0].actor))


def _resized_shapes(jaxpr) -> list:
    """The input shapes of jax.image.resize's calls (its jitted `_resize`) in a jaxpr, nested jaxprs included."""
    from experiments.benchmark import sub_jaxprs

    out = []
    for e in jaxpr.eqns:
        if "resize" in str(e.params.get("name", "")):
            out.append(e.invars[0].aval.shape)
        for j in sub_jaxprs(e):
            out += _resized_shapes(j)
    return out


def test_the_hosts_pretraining_program_resizes_the_models_windows_alone(tiny):
    """The pre-training update reads slac_model_batch_size of the batch's windows; the host's model-only program
    resizes those alone (XLA does not narrow the resize to the slice it is read through: on the GPU the paper-size
    pre-training update resized all 256 windows' frames, 2,304 of them, to use 288). The full update still resizes
    every window once, and the two programs' results are the cond's to the bit (the test above)."""
    cfg, s = tiny
    cfg = dataclasses.replace(cfg, slac_pretrain_updates=2)
    b, L, m = 4, cfg.slac_sequence_length, cfg.slac_model_batch_size

    def resized(due):
        jaxpr = jax.make_jaxpr(partial(slac._update, due=due))(s.replace(cfg=cfg), windows(b=b))
        return _resized_shapes(jaxpr.jaxpr)

    assert m < b
    assert resized(False) == [(m, L + 1) + OBS[:2] + (3,)]
    assert resized(True) == resized(None) == [(b, L + 1) + OBS[:2] + (3,)]


def test_act_reads_the_history_and_the_history_rolls(tiny):
    cfg, s = tiny
    L = cfg.slac_sequence_length
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (2,) + OBS, dtype=np.uint8)
    h = agents.init_history(s, obs)
    chex.assert_shape(h.frames, (2, L) + OBS[:2] + (3,))
    chex.assert_shape(h.actions, (2, L - 1, A))
    assert h.frames.dtype == jnp.uint8
    np.testing.assert_array_equal(h.frames, np.broadcast_to(obs[:, None, ..., -3:], h.frames.shape))
    np.testing.assert_array_equal(h.actions, 0.0)
    obs2 = rng.integers(0, 256, (2,) + OBS, dtype=np.uint8)
    a = rng.uniform(-1, 1, (2, A)).astype(np.float32)
    h2 = agents.push_history(s, h, a, obs2)
    np.testing.assert_array_equal(h2.frames[:, -1], obs2[..., -3:])
    np.testing.assert_array_equal(h2.frames[:, :-1], h.frames[:, 1:])
    np.testing.assert_array_equal(h2.actions[:, -1], a)
    np.testing.assert_array_equal(h2.actions[:, :-1], h.actions[:, 1:])
    act = slac.act(s, h2, jax.random.PRNGKey(1))
    chex.assert_shape(act, (2, A))
    assert np.all(np.abs(np.asarray(act)) <= 1.0)
    one = slac.act(s, jax.tree_util.tree_map(lambda x: x[0], h2), jax.random.PRNGKey(1), deterministic=True)
    chex.assert_shape(one, (A,))
    np.testing.assert_allclose(one, slac.act(s, h2, jax.random.PRNGKey(5), deterministic=True)[0], atol=1e-6)


def test_the_agent_chooses_its_learner():
    assert agents.learner_module(agent_config("slac")) is slac
    for a in ("ambs", "sac", "drq", "dbc", "dbc_drq"):
        assert agents.learner_module(agent_config(a)) is learner
    with pytest.raises(ValueError, match="own learner"):
        learner.create(agent_config("slac"), OBS, A, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="multiple of 16"):
        agent_config("slac", slac_image_size=40)
    obs, sac = np.zeros((3,) + OBS, np.uint8), types.SimpleNamespace(cfg=agent_config("sac"))
    assert agents.init_history(sac, obs) is obs  # AMBS's history is its frame stack itself
    assert agents.push_history(sac, obs, np.zeros((3, A)), obs[:1]) is not obs


def test_the_whole_input_layers_are_the_convolutions_they_replace():
    """The encoder's last layer (a VALID k x k conv of a k x k input) and the decoder's first (a VALID transposed conv
    of a 1 x 1 input) are matmuls: with the same parameters they give nn.Conv's and nn.ConvTranspose's outputs and
    a float64 NumPy reference's, and only the other eight layers stay convolutions."""
    rng = np.random.default_rng(0)
    x, z = rng.normal(size=(5, 4, 4, 6)), rng.normal(size=(5, 1, 1, 6))
    for mine, flax_layer, inp in ((model.WholeInputConv(7, 4), nn.Conv(7, (4, 4), padding="VALID"), x),
                                  (model.PointConvTranspose(7, 4), nn.ConvTranspose(7, (4, 4), padding="VALID"), z)):
        p = mine.init(jax.random.PRNGKey(1), jnp.asarray(inp, jnp.float32))
        p = jax.tree_util.tree_map(lambda a: a + 0.1, p)  # a non-zero bias
        assert jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(
            flax_layer.init(jax.random.PRNGKey(1), jnp.asarray(inp, jnp.float32)))
        got = np.asarray(mine.apply(p, jnp.asarray(inp, jnp.float32)))
        np.testing.assert_allclose(got, flax_layer.apply(p, jnp.asarray(inp, jnp.float32)), rtol=1e-5, atol=1e-5)
        k, b = (np.asarray(p["params"][n], np.float64) for n in ("kernel", "bias"))
        ref = (np.einsum("nijc,ijcf->nf", inp, k)[:, None, None] if inp is x
               else np.einsum("nc,ijcf->nijf", inp[:, 0, 0], k[::-1, ::-1])) + b
        chex.assert_shape(got, ref.shape)
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    cfg = agent_config("slac", **TINY)
    nets, s = model.make_networks(cfg, A), slac.create(cfg, OBS, A, jax.random.PRNGKey(0))
    for net, arg in ((nets.encoder, jnp.zeros((2, 16, 16, 3))), (nets.decoder, jnp.zeros((2, 12)))):
        assert len(_conv_dtypes(lambda p, a: net.apply(p, a), s.model[type(net).__name__.lower()], arg)) == 4


def _conv_transpose_ref(x, k, dy):
    """Float64 NumPy: nn.ConvTranspose(SAME, stride 2, transpose_kernel=False) of x (N, n, n, I) with kernel k
    (k, k, I, O) by its definition (x dilated by 2 and padded (ceil(k/2), k - ceil(k/2)), correlated with k), and the
    gradients of <dy, y> with respect to x and k."""
    (nb, n, _, ci), size = x.shape, k.shape[0]
    pa, m = -(-size // 2), 2 * n
    xd = np.zeros((nb, m - 1 + size, m - 1 + size, ci))
    xd[:, pa:pa + m - 1:2, pa:pa + m - 1:2] = x
    y = sum(np.einsum("nhwi,io->nhwo", xd[:, i:i + m, j:j + m], k[i, j]) for i in range(size) for j in range(size))
    dk = np.stack([np.stack([np.einsum("nhwi,nhwo->io", xd[:, i:i + m, j:j + m], dy) for j in range(size)])
                   for i in range(size)])
    dxd = np.zeros_like(xd)
    for i in range(size):
        for j in range(size):
            dxd[:, i:i + m, j:j + m] += np.einsum("nhwo,io->nhwi", dy, k[i, j])
    return y, dxd[:, pa:pa + m - 1:2, pa:pa + m - 1:2], dk


def _lhs_dilated_conv_outputs(jaxpr) -> list:
    """The output shapes of the convolutions with an input (lhs) dilation in a jaxpr, nested jaxprs included."""
    from experiments.benchmark import sub_jaxprs

    out = []
    for e in jaxpr.eqns:
        if e.primitive.name == "conv_general_dilated" and tuple(e.params["lhs_dilation"]) != (1, 1):
            out.append(e.outvars[0].aval.shape)
        for j in sub_jaxprs(e):
            out += _lhs_dilated_conv_outputs(j)
    return out


def test_strided_transposed_convs_are_nn_conv_transpose_with_a_strided_kernel_gradient():
    """The decoder's stride-2 transposed convolutions (model.StridedConvTranspose) have nn.ConvTranspose's
    parameters and forward, and gradients equal to a float64 NumPy reference's and autodiff's; in the decoder's
    gradient no input-dilated convolution computes a kernel gradient (the form XLA's GPU backend ran as FFTs)."""
    rng = np.random.default_rng(0)
    for n, ci, co, size in ((3, 4, 2, 3), (4, 5, 3, 5)):
        x, dy = rng.normal(size=(2, n, n, ci)), rng.normal(size=(2, 2 * n, 2 * n, co))
        mine, ref = model.StridedConvTranspose(co, size), nn.ConvTranspose(co, (size, size), strides=(2, 2),
                                                                           padding="SAME", kernel_init=model.glorot)
        x32 = jnp.asarray(x, jnp.float32)
        p = mine.init(jax.random.PRNGKey(1), x32)
        assert same(p, ref.init(jax.random.PRNGKey(1), x32))  # names, shapes and initial values
        p = jax.tree_util.tree_map(lambda a: a + 0.1, p)
        assert np.array_equal(mine.apply(p, x32), ref.apply(p, x32))  # the same forward computation

        def grads(layer):
            return jax.grad(lambda p, x: jnp.sum(layer.apply(p, x) * jnp.asarray(dy, jnp.float32)), (0, 1))(p, x32)

        (gp, gx), (rp, rx) = grads(mine), grads(ref)
        k, b = (np.asarray(p["params"][name], np.float64) for name in ("kernel", "bias"))
        y_ref, dx_ref, dk_ref = _conv_transpose_ref(x, k, dy)
        np.testing.assert_allclose(mine.apply(p, x32), y_ref + b, rtol=1e-5, atol=1e-5)
        chex.assert_trees_all_equal_shapes_and_dtypes(gp, rp)
        for got, want in ((gx, dx_ref), (gp["params"]["kernel"], dk_ref), (gp["params"]["bias"], dy.sum((0, 1, 2)))):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(gp["params"]["kernel"], rp["params"]["kernel"], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(gx, rx)
    with pytest.raises(ValueError, match="stride 2"):
        model.StridedConvTranspose(3, 2).init(jax.random.PRNGKey(0), jnp.zeros((1, 2, 2, 1)))
    cfg = agent_config("slac", **TINY)
    dec, params = model.make_networks(cfg, A).decoder, slac.create(cfg, OBS, A, jax.random.PRNGKey(0)).model
    z = jnp.zeros((7, TINY["slac_latent1_dim"] + TINY["slac_latent2_dim"]))
    jx = jax.make_jaxpr(jax.grad(lambda p: jnp.sum(dec.apply(p, z))))(params["decoder"])
    outs = _lhs_dilated_conv_outputs(jx.jaxpr)
    assert len(outs) == 4 and all(s[0] == 7 for s in outs), outs  # the four forwards; no kernel gradient


def _dilated_conv_kernels(jaxpr) -> list:
    """For each input-dilated convolution in a jaxpr (nested jaxprs included): the primitives that made its kernel,
    nearest first (up to two producers back)."""
    from experiments.benchmark import sub_jaxprs

    made = {v: e for e in jaxpr.eqns for v in e.outvars}
    out = []
    for e in jaxpr.eqns:
        if e.primitive.name == "conv_general_dilated" and tuple(e.params["lhs_dilation"]) != (1, 1):
            chain, v = [], e.invars[1]
            while v in made and len(chain) < 2:
                chain.append(made[v].primitive.name)
                v = made[v].invars[0]
            out.append(tuple(chain))
        for j in sub_jaxprs(e):
            out += _dilated_conv_kernels(j)
    return out


def test_the_decoders_transposed_convs_take_a_reversed_kernel():
    """XLA's GPU backend hands cuDNN an input-dilated convolution as a backward-data convolution (the stride's zeros
    skipped) only when its kernel is a reverse op; otherwise it convolves the zero-stuffed input, 4x the work at
    stride 2. The decoder's four transposed convolutions take `model.backward_data_kernel(kernel)`: reversed, behind
    an optimization barrier, reversed back, so XLA cannot fold the two reverses away. Forward and gradients stay
    nn.ConvTranspose's (the test above). Also in the whole update lowered for CUDA: every input-dilated
    convolution's kernel is a reverse."""
    cfg = agent_config("slac", **TINY)
    dec, params = model.make_networks(cfg, A).decoder, slac.create(cfg, OBS, A, jax.random.PRNGKey(0)).model
    z = jnp.zeros((7, TINY["slac_latent1_dim"] + TINY["slac_latent2_dim"]))
    chains = _dilated_conv_kernels(jax.make_jaxpr(lambda p: dec.apply(p, z))(params["decoder"]).jaxpr)
    assert chains == [("rev", "optimization_barrier")] * 4, chains
    k = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3, 2, 4)), jnp.float32)
    assert np.array_equal(jax.jit(model.backward_data_kernel)(k), k)
    s = slac.create(cfg, OBS, A, jax.random.PRNGKey(0))
    text = jax.export.export(jax.jit(slac._update), platforms=["cuda"])(s, windows()).mlir_module()
    convs = [line for line in text.splitlines() if "stablehlo.convolution" in line and "lhs_dilate = [2, 2]" in line]
    reversed_ = {line.split(" = ")[0].strip() for line in text.splitlines() if "stablehlo.reverse" in line}
    assert len(convs) >= 4, len(convs)
    assert all(line.split("convolution(")[1].split(")")[0].split(", ")[1] in reversed_ for line in convs), convs


def _conv_dtypes(fn, *args) -> list:
    """The result dtype of each convolution in fn's printed jaxpr (nested jaxprs included); a convolution's result
    has its operands' dtype."""
    return re.findall(r":(\w+)\[[^\]]*\] = conv_general_dilated", str(jax.make_jaxpr(fn)(*args)))


def test_bfloat16_convs_compute_in_bfloat16_and_stay_float32_outside(tiny):
    """conv_dtype='bfloat16' (--conv-dtype): the encoder's and decoder's convolutions take bfloat16 operands, while
    the parameters (the same as float32's, same key), features, frames' means, the update's metrics and the new
    state stay float32 and close to float32's; float32 (the default) has no bfloat16 anywhere."""
    cfg32, s32 = tiny
    cfg16 = agent_config("slac", **TINY, conv_dtype="bfloat16")
    s16 = slac.create(cfg16, OBS, A, jax.random.PRNGKey(0))
    assert same(host(s16), host(s32))  # the dtype changes compute only
    n32, n16 = model.make_networks(cfg32, A), model.make_networks(cfg16, A)
    x = jax.random.uniform(jax.random.PRNGKey(1), (2, 3, 16, 16, 3))
    z = jax.random.normal(jax.random.PRNGKey(2), (2, 3, TINY["slac_latent1_dim"] + TINY["slac_latent2_dim"]))
    enc, dec = s32.model["encoder"], s32.model["decoder"]
    assert set(_conv_dtypes(lambda p, x: n16.encoder.apply(p, x), enc, x)) == {"bf16"}
    assert set(_conv_dtypes(lambda p, z: n16.decoder.apply(p, z), dec, z)) == {"bf16"}
    assert set(_conv_dtypes(lambda p, x: n32.encoder.apply(p, x), enc, x)) == {"f32"}
    for f32, f16 in ((n32.encoder.apply(enc, x), n16.encoder.apply(enc, x)),
                     (n32.decoder.apply(dec, z), n16.decoder.apply(dec, z))):
        chex.assert_trees_all_equal_shapes_and_dtypes(f16, f32)
        chex.assert_type(f16, jnp.float32)
        np.testing.assert_allclose(f16, f32, rtol=0.05, atol=0.02 * float(jnp.abs(f32).max()))
    w = windows()
    t32, m32 = slac.update(jax.tree_util.tree_map(jnp.copy, s32), w)
    t16, m16 = slac.update(jax.tree_util.tree_map(jnp.copy, s16), w)
    leaves16, leaves32 = jax.tree_util.tree_leaves(t16), jax.tree_util.tree_leaves(t32)  # cfg differs: not trees
    chex.assert_trees_all_equal_shapes_and_dtypes(leaves16, leaves32)
    for k in ("model_loss", "image_log_lik", "kl_z1", "critic_loss"):
        assert m16[k].dtype == jnp.float32
        assert float(m16[k]) == pytest.approx(float(m32[k]), rel=0.02), k
    with pytest.raises(ValueError, match="drop --conv-impl"):
        agent_config("slac", conv_impl="pallas").validate()


# ----------------------------------------------------------------------------------------------------------
# windows from the replay, against a brute-force reference
# ----------------------------------------------------------------------------------------------------------
FRAME = (2, 2, 3)


def filled_buffer(stride, lengths, capacity=40):
    """A replay (capacity 40, wrapped) and the record of every transition by absolute index: (episode, t, action,
    reward, frame value before, frame value after); each frame is one distinct value."""
    buf = replay.init(capacity, FRAME, A, min_episode_length=5, frame_stack=3, check_memory=False, stride=stride)
    rec, value, episode = [], [1], 0
    rng = np.random.default_rng(0)

    def frames():
        v = np.arange(value[0], value[0] + stride) % 251
        value[0] += stride
        return v

    for n in lengths:
        one = (lambda x: x[0]) if stride == 1 else (lambda x: x)  # noqa: E731  (one world: no world axis)
        prev = frames()
        buf = replay.start_episode(buf, one(np.stack([np.full(FRAME, v, np.uint8) for v in prev])))
        for t in range(n):
            a = rng.uniform(-1, 1, (stride, A)).astype(np.float32)
            r = rng.uniform(0, 1, (stride,)).astype(np.float32)
            nxt = frames()
            buf = replay.add(buf, one(a), one(r), one(np.stack([np.full(FRAME, v, np.uint8) for v in nxt])))
            rec += [(episode + w, t, a[w], r[w], prev[w], nxt[w]) for w in range(stride)]
            prev = nxt
        episode += stride
    return buf, rec


def valid_starts(buf, rec, L):
    s = buf.stride
    lo, hi = (int(x) for x in replay.sample_range(buf))
    ok = []
    for g in range(lo, hi):
        idx = [g + k * s for k in range(L)]
        if idx[-1] < hi and all(rec[i][0] == rec[g][0] and rec[i][1] == rec[g][1] + k for k, i in enumerate(idx)):
            ok.append(g)
    return ok, lo, hi


@pytest.mark.parametrize("stride", [1, 2])
def test_windows_match_a_brute_force_reference(stride):
    L = 3
    buf, rec = filled_buffer(stride, [6, 7, 5, 8, 6, 9, 7] if stride == 1 else [6, 7, 5, 8])
    assert int(buf.count) > buf.capacity  # the ring has wrapped
    ok, lo, hi = valid_starts(buf, rec, L)
    cand = jnp.arange(lo, hi - (L - 1) * stride, dtype=jnp.int32)
    np.testing.assert_array_equal(np.flatnonzero(replay.window_valid(buf, cand, L)) + lo, ok)
    w = replay.gather_windows(buf, jnp.asarray(ok, jnp.int32), L)
    chex.assert_shape(w.frames, (len(ok), L + 1) + FRAME)
    for j, g in enumerate(ok):
        idx = [g + k * stride for k in range(L)]
        want = [rec[g][4]] + [rec[i][5] for i in idx]  # the frame before the first transition, then each after
        np.testing.assert_array_equal(np.asarray(w.frames[j])[:, 0, 0, 0], want)
        np.testing.assert_array_equal(w.action[j], np.stack([rec[i][2] for i in idx]))
        np.testing.assert_array_equal(w.reward[j], np.array([rec[i][3] for i in idx]))
    # sampled starts are valid windows, every valid window is drawn, about uniformly
    starts = np.asarray(replay.window_starts(buf, jax.random.PRNGKey(0), 4000, L))
    assert set(starts) == set(ok)
    counts = np.bincount(starts - lo)[np.asarray(ok) - lo]
    assert counts.min() > 0.6 * counts.mean() and counts.max() < 1.4 * counts.mean()
    # one try only: the invalid candidates are moved onto valid windows
    assert set(np.asarray(replay.window_starts(buf, jax.random.PRNGKey(1), 500, L, tries=1))) <= set(ok)
    seq = replay.sample_windows(buf, jax.random.PRNGKey(2), 5, L)
    chex.assert_shape(seq.frames, (5, L + 1) + FRAME)
    chex.assert_shape(seq.action, (5, L, A))


# ----------------------------------------------------------------------------------------------------------
# end to end (slow: a training run, the benchmark)
# ----------------------------------------------------------------------------------------------------------
def test_slac_training_run_end_to_end(tmp_path):
    """A run under the host schedule with 45 pre-training updates, stopped at 80 env steps and resumed: the
    catch-up's 20 at agent step 20 and 19 per-step ones before the stop, 6 more after it (the loop counts updates,
    not agent steps, for SLAC's switch, from the restored state's step)."""
    lc = agent_config("slac", slac_pretrain_updates=45, **TINY)
    cfg = RunConfig(task="synthetic", seed=0, env_steps=120, seed_steps=20, batch_size=4, eval_every=40,
                    eval_episodes=1, checkpoint_every=80, log_dir=str(tmp_path), run_name="slac",
                    episode_agent_steps=20, capacity=60, video=False, learner=lc)
    d = training.train(cfg, progress=False, quiet=True, update_schedule="host", stop_after=80)
    training.train(cfg, resume=d, progress=False, quiet=True, update_schedule="host")
    train = read_csv(d / "train.csv")
    np.testing.assert_array_equal(train["env_step"], [40, 80, 120])
    assert train["n_updates"][0] == 0 and train["n_updates"][1] == 20 + 19  # catch-up 20 at step 20, then 1 a step
    np.testing.assert_allclose(train["model_pretraining"][1:], [1.0, 6 / 20], rtol=1e-6)
    for col in ("model_loss", "kl_z1", "critic_loss", "actor_loss", "alpha"):
        assert np.all(np.isfinite(train[col][1:])), col
    assert list(read_csv(d / "eval.csv")["env_step"]) == [0, 40, 80, 120]
    _, state, loop, _ = restore_latest(d, slac.create(lc, (84, 84, 9), 6, jax.random.PRNGKey(0)))
    assert loop["agent_step"] == 60 and int(state.step) == 20 + 39
    conf = json.loads((d / "config.json").read_text())
    assert conf["run"]["learner"]["agent"] == "slac"


def test_benchmark_times_the_slac_update(tmp_path):
    from experiments import benchmark

    out = tmp_path / "b.json"
    rc = benchmark.main(["--agent", "slac", "--quick", "--tiny-net", "--iters", "2", "--windows", "2", "--warmup",
                         "1", "--replay-capacity", "0", "--out", str(out), "--plot", "none"])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["config"]["agent"] == "slac" and r["complete"]
    rec = r["records"][0]
    assert rec["metrics_finite"] and rec["ms_per_update"] > 0 and rec["programs"] == 1
