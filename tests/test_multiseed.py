"""Several seeds in one process (vmapped update, stacked replay): seed k behaves as a one-seed run with seed k,
seeds are independent, one diverging seed does not stop the others, worker-process envs, resume."""
import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import rundir, steps, training
from ambs_jax.config import RunConfig
from ambs_jax.envs import pool as env_pool
from ambs_jax.envs.pool import InProcessPool, ProcessPool
from ambs_jax.logging import read_csv
from experiments import run
from tests.conftest import restore_latest, state_template, tiny_config

# one xdist worker runs this module: its tests share the module-scoped runs (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("multiseed")

METRICS = ("critic_loss", "actor_loss", "representation_loss", "model_loss", "q1", "c", "alpha")


def cfg_for(tmp_path, **kw):
    # capacity 60: the one-seed runs' replay shape is that of test_training / test_stops / test_reliability, so
    # their jitted update is compiled once per worker for all of them
    base = dict(task="synthetic", seed=0, env_steps=200, seed_steps=40, catchup_updates=20, batch_size=8,
                eval_every=80, eval_episodes=2, checkpoint_every=0, log_dir=str(tmp_path), run_name="r",
                episode_agent_steps=20, capacity=60, video=False, learner=tiny_config())
    base.update(kw)
    return RunConfig(**base)


def restore(d, cfg):
    """(state, loop dict) of the run's latest checkpoint."""
    return restore_latest(d, state_template(cfg.learner))[1:3]


def assert_same_run(a, b, rtol=2e-3):
    """Same rows; values equal up to float reassociation (vmap over 2 seeds vs 1 batches the convolutions
    differently: ~1e-6 relative per update, ~1e-4 after 80 updates of feedback through the actions)."""
    ta, tb = read_csv(a / "train.csv"), read_csv(b / "train.csv")
    np.testing.assert_array_equal(ta["env_step"], tb["env_step"])
    np.testing.assert_array_equal(ta["n_updates"], tb["n_updates"])
    np.testing.assert_allclose(ta["episode_return"], tb["episode_return"], rtol=1e-2, atol=1e-3)
    for col in METRICS:
        np.testing.assert_allclose(ta[col], tb[col], rtol=rtol, atol=1e-5, err_msg=col)
    ea, eb = read_csv(a / "eval.csv"), read_csv(b / "eval.csv")
    np.testing.assert_array_equal(ea["env_step"], eb["env_step"])
    np.testing.assert_allclose(ea["eval_return_mean"], eb["eval_return_mean"], rtol=2e-2, atol=1e-2)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Seeds 0 and 3 alone, and together (stopped after 120 env steps and resumed from the group directory)."""
    tmp = tmp_path_factory.mktemp("ms")
    single = {s: training.train(cfg_for(tmp, seed=s, run_name=f"single{s}"), progress=False, quiet=True)
              for s in (0, 3)}
    cfg = cfg_for(tmp, run_name="multi")
    dirs = training.train(cfg, seeds=[0, 3], progress=False, quiet=True, stop_after=120)
    assert [d.name for d in dirs] == ["seed0", "seed3"] and dirs[0].parent.name == "multi"
    assert restore(dirs[0], cfg)[1]["agent_step"] == 60
    resumed = training.train(cfg, resume=dirs[0].parent, progress=False, quiet=True)
    assert resumed == dirs
    return cfg, single, dirs


def test_seed_k_of_a_multi_seed_run_matches_a_single_seed_run(runs):
    cfg, single, multi = runs
    assert_same_run(single[0], multi[0])
    assert_same_run(single[3], multi[1])
    for s, d in zip((0, 3), multi):  # each seed directory is a normal run directory with its own seed
        conf = json.loads((d / "config.json").read_text())["run"]
        assert conf["seed"] == s and conf["run_name"] == f"multi/seed{s}"
        assert (d / "timing.json").exists() and list((d / "tb").glob("events.out.tfevents.*"))
        timing = json.loads((d / "timing.json").read_text())
        assert timing["n_seeds"] == 2
    # same parameters as the single-seed runs, up to float reassociation in the vmapped update
    for d_single, d_multi in ((single[0], multi[0]), (single[3], multi[1])):
        a, _ = restore(d_single, cfg)
        b, _ = restore(d_multi, cfg)
        assert int(a.step) == int(b.step) == 20 + (100 - 41)
        for x, y in zip(jax.tree_util.tree_leaves(a.critic), jax.tree_util.tree_leaves(b.critic)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-2, atol=5e-4)  # Adam: lr-sized steps


def test_plot_takes_a_group_directory(runs, tmp_path, capsys):
    from experiments import plot

    _, _, multi = runs
    out = tmp_path / "g.png"
    assert plot.main([str(multi[0].parent), "--out", str(out)]) == 0
    assert out.stat().st_size > 1000


def test_seeds_are_independent(runs):
    cfg, _, multi = runs
    a, _ = restore(multi[0], cfg)
    b, _ = restore(multi[1], cfg)
    leaves = zip(jax.tree_util.tree_leaves(a.encoder), jax.tree_util.tree_leaves(b.encoder))
    assert any(not np.allclose(np.asarray(x), np.asarray(y)) for x, y in leaves)
    ra = read_csv(multi[0] / "train.csv")["critic_loss"]
    rb = read_csv(multi[1] / "train.csv")["critic_loss"]
    assert not np.allclose(ra[2:], rb[2:])


def test_one_seed_of_a_multi_seed_run_resumes_alone(runs, tmp_path):
    """A seed directory of a multi-seed run is an ordinary run directory: --resume extends it alone."""
    import shutil

    cfg, _, multi = runs
    d = tmp_path / "multi" / "seed3"
    shutil.copytree(multi[1], d)
    assert run.main(["--resume", str(d), "--env-steps", "240", "--no-progress"]) == 0
    assert list(read_csv(d / "train.csv")["env_step"]) == [40, 80, 120, 160, 200, 240]


POISON_SEED = 1


@partial(jax.jit, donate_argnums=0)
def _poison(acc, step):
    """Seed POISON_SEED's critic-loss sum becomes NaN from its 30th update on; the other seeds are untouched."""
    bad = (jnp.arange(step.shape[0]) == POISON_SEED) & (step >= 30)
    return dict(acc, critic_loss=acc["critic_loss"] * jnp.where(bad, jnp.nan, 1.0))


def test_one_diverging_seed_is_reported_and_the_others_go_on(runs, tmp_path, monkeypatch):
    """Also the vmapped seed update (--seed-update vmap): its healthy seed matches the unrolled run's."""
    real = steps.train_step_vmap

    def poisoned(state, buffer, acc, schedule_step, batch_size, due=None):
        state, acc = real(state, buffer, acc, schedule_step, batch_size=batch_size, due=due)
        return state, _poison(acc, state.step)

    monkeypatch.setattr(steps, "train_step_vmap", poisoned)
    cfg = cfg_for(tmp_path, checkpoint_every=40, env_steps=160)
    dirs = training.train(cfg, seeds=[0, 1], seed_update="vmap", progress=False, quiet=True)
    report = json.loads((dirs[1] / "divergence.json").read_text())
    assert report["seed"] == 1 and report["non_finite"] == ["critic_loss"] and report["env_step"] == 120
    assert not (dirs[0] / "divergence.json").exists()
    tr = read_csv(dirs[0] / "train.csv")  # the healthy seed ran to the end: finite metrics, final checkpoint
    assert list(tr["env_step"]) == [40, 80, 120, 160]
    assert np.all(np.isfinite(tr["critic_loss"][2:]))
    assert restore(dirs[0], cfg)[1]["agent_step"] == 80
    unrolled = read_csv(runs[2][0] / "train.csv")  # same seed, same protocol up to env step 160, unrolled update
    for col in ("episode_return",) + METRICS:
        np.testing.assert_allclose(tr[col][:4], unrolled[col][:4], rtol=2e-3, atol=1e-3, err_msg=col)
    tr = read_csv(dirs[1] / "train.csv")
    assert list(tr["env_step"]) == [40, 80, 120]  # logged up to the diverged episode, then dropped
    assert restore(dirs[1], cfg)[1]["agent_step"] == 40  # its last good checkpoint is kept

    def poison_all(state, buffer, acc, schedule_step, batch_size, due=None):
        state, acc = real(state, buffer, acc, schedule_step, batch_size=batch_size, due=due)
        return state, dict(acc, q1=acc["q1"] * jnp.nan)

    monkeypatch.setattr(steps, "train_step_vmap", poison_all)
    with pytest.raises(training.DivergenceError, match="the last one left"):
        training.train(cfg_for(tmp_path, run_name="all", env_steps=120), seeds=[0, 1], seed_update="vmap",
                       progress=False, quiet=True)


def test_worker_processes_step_the_same_envs(tmp_path):
    cfgs = rundir.seed_configs(cfg_for(tmp_path), [0, 1])
    local = env_pool.make_pool(cfgs, workers=False)
    remote = env_pool.make_pool(cfgs, workers=True)
    try:
        assert isinstance(local, InProcessPool) and isinstance(remote, ProcessPool)
        assert local.spaces() == remote.spaces()
        np.testing.assert_array_equal(local.reset(), remote.reset())
        rng = np.random.default_rng(0)
        for _ in range(3):
            a = rng.uniform(-1, 1, (2, 6)).astype(np.float32)
            for x, y in zip(local.step(a), remote.step(a)):
                np.testing.assert_array_equal(x, y)
        obs_l, obs_r = local.eval_reset(), remote.eval_reset()
        np.testing.assert_array_equal(obs_l, obs_r)
        a = rng.uniform(-1, 1, (2, 2, 6)).astype(np.float32)
        active = np.array([[True, False], [True, True]])
        for x, y in zip(local.eval_step(obs_l, a, active), remote.eval_step(obs_r, a, active)):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(obs_l, obs_r)
        assert str(local.get_rng_states()) == str(remote.get_rng_states())
    finally:
        local.close()
        remote.close()


def test_worker_errors_reach_the_parent_with_their_type(tmp_path):
    bad = cfg_for(tmp_path, background="video")  # refused by make_envs: the synthetic task has no background
    with pytest.raises(ValueError, match="backgrounds need a dm-control task"):
        ProcessPool([bad])


def test_cli_seeds(tmp_path, capsys):
    assert run.parse_seeds("3") == 3 and run.parse_seeds("0,2,5") == [0, 2, 5]
    # stopped at env step 80, in the seed phase (learning would start at agent step 79 of 80): both seeds' runs
    # without compiling the two-seed update of the CLI's full-size network (24 s on a CPU)
    args = ["--task", "synthetic", "--log-dir", str(tmp_path), "--no-progress", "--env-steps", "160",
            "--seed-steps", "79", "--stop-after", "80", "--batch-size", "8", "--eval-every", "0", "--eval-episodes",
            "1", "--no-video", "--run-name", "g", "--episode-agent-steps", "20"]
    assert run.main(args + ["--seed", "4", "--seeds", "2"]) == 0
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == ["seed4", "seed5"]
    assert run.main(args + ["--seeds", "1,1"]) == 2
    assert "repeat a seed" in capsys.readouterr().err


def test_workers_outlive_a_signal_to_the_process_group(tmp_path):
    """Ctrl-C / `timeout` signal the whole group: the workers keep serving until the parent has checkpointed."""
    import os
    import signal

    pool = env_pool.make_pool(rundir.seed_configs(cfg_for(tmp_path), [0, 1]), workers=True)
    try:
        for p in pool._procs:
            os.kill(p.pid, signal.SIGTERM)
            os.kill(p.pid, signal.SIGINT)
        obs = pool.reset()
        assert obs.shape[0] == 2 and all(p.is_alive() for p in pool._procs)
        assert len(pool.get_rng_states()) == 2
    finally:
        pool.close()
    assert not any(p.is_alive() for p in pool._procs) if pool._procs else True

