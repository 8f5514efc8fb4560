"""A tiny end-to-end training run on CPU (synthetic pixel task), resume, and the CLI's errors."""
import json

import jax
import numpy as np
import pytest

from ambs_jax import learner, rundir, training
from ambs_jax.checkpoint import Checkpointer
from ambs_jax.config import RunConfig
from ambs_jax.envs import pool as env_pool
from ambs_jax.logging import read_csv
from experiments import plot, run
from tests.conftest import restore_latest, state_template, tiny_config

# one xdist worker runs this module: its tests share the module-scoped runs (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("training")


def tiny_run(tmp_path, **kw):
    # capacity 60: every run here (and those of test_stops / test_reliability) has the same replay shape, so the
    # jitted update compiles once per worker, not once per budget (its capacity defaults to the run's agent steps)
    base = dict(task="synthetic", seed=0, env_steps=240, seed_steps=40, batch_size=8, eval_every=80,
                eval_episodes=2, checkpoint_every=80, log_dir=str(tmp_path), run_name="run",
                episode_agent_steps=20, capacity=60, learner=tiny_config())
    base.update(kw)
    return RunConfig(**base)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    cfg = tiny_run(tmp)
    return cfg, training.train(cfg, progress=False, quiet=True)


def test_run_writes_everything(finished_run):
    cfg, d = finished_run
    conf = json.loads((d / "config.json").read_text())
    assert conf["run"]["task"] == "synthetic" and conf["run"]["learner"]["loss_form"] == "official"
    train = read_csv(d / "train.csv")
    # synthetic: action repeat 2, 20 agent steps an episode -> 40 env steps an episode, 6 episodes
    np.testing.assert_array_equal(train["env_step"], [40, 80, 120, 160, 200, 240])
    np.testing.assert_array_equal(train["agent_step"], train["env_step"] / 2)
    # seed phase: no updates; at agent step 40 the 40 catch-up updates + 1 per step after
    assert train["n_updates"][0] == 0 and train["n_updates"][1] == 0
    assert train["n_updates"][2] == 40 + 19 + 1 - 1 + 1 - 1 or train["n_updates"][2] > 20
    for col in ("critic_loss", "representation_loss", "model_loss", "actor_loss", "c", "phi_d_norm", "alpha"):
        assert np.all(np.isfinite(train[col][2:])), col
    ev = read_csv(d / "eval.csv")
    np.testing.assert_array_equal(ev["env_step"], [0, 80, 160, 240])
    assert len(list((d / "tb").glob("events.out.tfevents.*"))) == 1
    gifs = sorted(p.name for p in (d / "videos").glob("*.gif"))
    assert gifs == ["eval_00000000.gif", "eval_00000080.gif", "eval_00000160.gif", "eval_00000240.gif"]
    ck = Checkpointer(d / "checkpoints")
    assert ck.latest_step() == 120  # agent steps
    ck.close()


def test_parameters_changed_and_checkpoint_restores(finished_run):
    cfg, d = finished_run
    fresh = learner.create(cfg.learner, (84, 84, 9), 6, jax.random.split(jax.random.PRNGKey(0))[0])
    _, state, loop, _ = restore_latest(d, fresh)
    assert int(state.step) == (120 - 40) + 40 - 1  # catch-up (40) at step 40, then one per agent step 41..119
    assert loop["agent_step"] == 120
    moved = [not np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(state.encoder),
                                                      jax.tree_util.tree_leaves(fresh.encoder))]
    assert all(moved)


def test_resume_continues_at_the_right_step(tmp_path):
    cfg = tiny_run(tmp_path, env_steps=160)
    d = training.train(cfg, progress=False, quiet=True)
    cfg2 = cfg.replace(env_steps=240)
    training.train(cfg2, resume=d, progress=False, quiet=True)
    train = read_csv(d / "train.csv")
    np.testing.assert_array_equal(train["env_step"], [40, 80, 120, 160, 200, 240])  # no duplicates, no gaps
    ev = read_csv(d / "eval.csv")
    np.testing.assert_array_equal(ev["env_step"], [0, 80, 160, 240])
    ck = Checkpointer(d / "checkpoints")
    assert ck.latest_step() == 120
    ck.close()


def test_resume_is_exact(tmp_path, finished_run):
    """Stop at 160 env steps, resume to 240: identical CSV rows to the uninterrupted run (same RNG streams)."""
    _, ref_dir = finished_run
    cfg = tiny_run(tmp_path)
    d = training.train(cfg, progress=False, quiet=True, stop_after=160)
    assert read_csv(d / "train.csv")["env_step"][-1] == 160
    training.train(cfg, resume=d, progress=False, quiet=True)
    a, b = read_csv(ref_dir / "train.csv"), read_csv(d / "train.csv")
    for col in ("episode_return", "critic_loss", "actor_loss", "c"):
        np.testing.assert_allclose(b[col], a[col], rtol=1e-4, err_msg=col)
    np.testing.assert_allclose(read_csv(d / "eval.csv")["eval_return_mean"],
                               read_csv(ref_dir / "eval.csv")["eval_return_mean"], rtol=1e-4)


def test_several_worlds_per_seed(tmp_path):
    """Two worlds per seed (synthetic): each agent step adds both worlds' transitions, env steps count both, one
    update per transition by default (updates_per_step 1 halves it); stop + resume is exact."""
    from ambs_jax import replay

    cfg = tiny_run(tmp_path, worlds_per_seed=2, env_steps=160, seed_steps=20, catchup_updates=5,
                   checkpoint_every=0, eval_every=0, eval_episodes=1, capacity=1_000_000)  # default: the run's
    d = training.train(cfg, progress=False, quiet=True)
    train = read_csv(d / "train.csv")
    # action repeat 2 x 2 worlds = 4 env steps per agent step; 20 agent steps an episode
    np.testing.assert_array_equal(train["env_step"], [80, 160])
    np.testing.assert_array_equal(train["agent_step"], [20, 40])
    np.testing.assert_array_equal(train["episode"], [0, 2])  # episodes finished before the row (both worlds)
    # seed phase: 20 transitions = 10 agent steps; then the 5 catch-up updates and 2 per agent step
    np.testing.assert_array_equal(train["n_updates"], [5 + 2 * 9, 2 * 20])
    timing = json.loads((d / "timing.json").read_text())
    assert timing["worlds_per_seed"] == 2 and timing["env_steps"] == 160 and timing["steady_state"]["episodes"] == 1
    capacity = json.loads((d / "config.json").read_text())["replay_capacity"]
    assert capacity == 40 * 2 + 1  # the run's transitions (both worlds) + 1
    abstract = jax.eval_shape(lambda: replay.init(capacity, (84, 84, 3), 6, 20, stride=2, check_memory=False))
    _, state, loop, buf = restore_latest(d, state_template(cfg.learner), abstract)
    assert int(state.step) == 5 + 2 * 29 and loop["agent_step"] == 40
    assert int(buf.count) == 80 and int(buf.episodes) == 2 * 3 and buf.stride == 2  # 2 episodes + the next reset
    # the two worlds are different environments (own seeds): their streams differ
    frames = np.asarray(buf.frames[:80]).reshape(40, 2, -1)
    assert not np.array_equal(frames[:, 0], frames[:, 1])

    half = cfg.replace(run_name="half", updates_per_step=1)
    d2 = training.train(half, progress=False, quiet=True, stop_after=80)
    training.train(half, resume=d2, progress=False, quiet=True)
    t2 = read_csv(d2 / "train.csv")
    np.testing.assert_array_equal(t2["n_updates"], [5 + 9, 20])
    ref = training.train(half.replace(run_name="half_ref"), progress=False, quiet=True)
    for col in ("episode_return", "critic_loss", "actor_loss"):
        np.testing.assert_allclose(t2[col], read_csv(ref / "train.csv")[col], rtol=1e-4, err_msg=col)
    with pytest.raises(ValueError, match="clean backgrounds only"):
        cfg.replace(task="cheetah_run", background="video", episode_agent_steps=None).validate()


def test_resume_refuses_other_config(finished_run):
    cfg, d = finished_run
    with pytest.raises(training.ResumeError, match="seed: run has 0, you asked for 5"):
        training.train(cfg.replace(seed=5), resume=d, progress=False, quiet=True)


def test_cli_errors(tmp_path, capsys):
    assert run.main(["--task", "cheetah_rn"]) == 2
    err = capsys.readouterr().err
    assert "cheetah_run" in err and "Did you mean" in err
    assert run.main(["--task", "synthetic", "--batch-size", "0"]) == 2
    assert "batch_size=0 must be >= 1" in capsys.readouterr().err
    # --episode-agent-steps shortens only the synthetic task's episodes; on a dm-control task it was ignored
    assert run.main(["--task", "cheetah_run", "--episode-agent-steps", "50", "--log-dir", str(tmp_path)]) == 2
    assert "drop --episode-agent-steps" in capsys.readouterr().err and not list(tmp_path.iterdir())
    assert run.main(["--resume", str(tmp_path / "nope")]) == 2
    assert "no config.json" in capsys.readouterr().err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    assert run.main(["--resume", str(tmp_path / "bad")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run.main(["--loss-form", "nope"])


def test_resume_reads_an_old_dmc_episode_length_as_unset(tmp_path, capsys):
    """Runs made before --episode-agent-steps became an error on dm-control tasks may have the (then ignored) field
    in config.json: a resume reads it as unset, says so once, and the config then validates."""
    import json

    import ambs_jax
    from ambs_jax.config import RunConfig, to_dict

    old = RunConfig(task="cheetah_run", episode_agent_steps=50)
    (tmp_path / "config.json").write_text(json.dumps({"ambs_jax_version": ambs_jax.__version__, "run": to_dict(old)}))
    cfg = rundir.load_run_config(tmp_path)
    assert cfg.episode_agent_steps is None and cfg.task == "cheetah_run"
    cfg.validate()
    rundir.load_run_config(tmp_path)
    err = capsys.readouterr().err
    assert err.count("episode_agent_steps=50") == 1 and "reading it as unset" in err


def test_temperature_flags_reach_the_learner():
    """--alpha-lr / --init-temperature override the paper's 1e-4 / 0.1, with or without an --agent preset; a
    non-positive value is a clear error (the cheetah_run runs of results/README.md session 21 use --alpha-lr)."""
    parse = lambda *argv: run.config_from_args(vars(run.build_parser().parse_args(list(argv))))  # noqa: E731
    d = parse("--task", "cheetah_run").learner
    assert (d.alpha_lr, d.init_temperature) == (1e-4, 0.1)
    c = parse("--task", "cheetah_run", "--alpha-lr", "1e-3").learner
    assert (c.alpha_lr, c.init_temperature, c.agent) == (1e-3, 0.1, "ambs")
    c = parse("--agent", "drq", "--alpha-lr", "2e-4", "--init-temperature", "0.05").learner
    assert (c.alpha_lr, c.init_temperature, c.agent, c.representation) == (2e-4, 0.05, "drq", "none")
    with pytest.raises(ValueError, match="alpha_lr=0.0 must be > 0"):
        parse("--alpha-lr", "0").learner.validate()
    assert run.main(["--task", "synthetic", "--init-temperature", "-1"]) == 2


def test_compile_cache_flag(tmp_path, capsys):
    """--compile-cache DIR points JAX's persistent cache there (default: $JAX_COMPILATION_CACHE_DIR); 'off' turns it
    off; a path that cannot be a directory is a clear error naming the fix. The config changes run in a child
    process, so this worker's own cache stays as conftest set it."""
    import subprocess
    import sys

    code = f"""
import os, jax
from experiments import run
assert run.set_compile_cache({str(tmp_path / "c")!r}) == {str(tmp_path / "c")!r}
assert os.path.isdir({str(tmp_path / "c")!r}) and jax.config.jax_compilation_cache_dir == {str(tmp_path / "c")!r}
os.environ["JAX_COMPILATION_CACHE_DIR"] = {str(tmp_path / "env")!r}
assert run.set_compile_cache(None) == {str(tmp_path / "env")!r}
assert run.set_compile_cache("off") is None and not jax.config.jax_enable_compilation_cache
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="'off'"):
        run.set_compile_cache(str(tmp_path / "file" / "sub"))  # fails before touching jax's config
    assert run.main(["--task", "synthetic", "--compile-cache", str(tmp_path / "file" / "sub")]) == 2
    assert "--compile-cache" in capsys.readouterr().err


def test_the_suite_writes_no_compile_cache():
    """tests/conftest.py turns JAX's persistent compilation cache off (serializing a CPU executable into it has
    killed xdist workers with a segfault): a fresh program compiles and runs, and its directory gains nothing."""
    import os

    import jax.numpy as jnp

    assert os.environ["JAX_ENABLE_COMPILATION_CACHE"] == "false" and not jax.config.jax_enable_compilation_cache
    cache_dir = os.environ["JAX_COMPILATION_CACHE_DIR"]
    listing = lambda: set(os.listdir(cache_dir)) if os.path.isdir(cache_dir) else set()  # noqa: E731
    before = listing()
    np.testing.assert_array_equal(jax.jit(lambda x: x * 3.0 + 1.0)(jnp.arange(13.0)), np.arange(13.0) * 3 + 1)
    assert listing() == before


def test_cli_help_documents_flags(capsys):
    with pytest.raises(SystemExit):
        run.main(["--help"])
    out = capsys.readouterr().out
    for flag in ("--task", "--seed", "--env-steps", "--loss-form", "--conv-dtype", "--batch-size", "--capacity",
                 "--log-dir", "--eval-every", "--resume", "--compile-cache", "--alpha-lr", "--init-temperature"):
        assert flag in out


def test_plot_makes_png(finished_run, tmp_path):
    _, d = finished_run
    out = tmp_path / "c.png"
    assert plot.main([str(d), str(d), "--label", "twice", "--reference", "10:DrQ", "--reference", "5",
                      "--out", str(out)]) == 0
    # two groups, runs after a --label (the usage --help shows): one curve each
    assert plot.parse_groups([("run", "a"), ("label", "A"), ("run", "b"), ("label", "B")]) == [
        ("A", ["a"]), ("B", ["b"])]
    assert plot.main([str(d), "--label", "one", str(d), "--label", "again", "--out", str(tmp_path / "g.png")]) == 0
    assert out.stat().st_size > 5000
    assert plot.parse_reference("759:DrQ 100K") == (759.0, "DrQ 100K") and plot.parse_reference("5") == (5.0, None)
    assert plot.main([str(d), "--metrics", "c,phi_d_norm", "--out", str(tmp_path / "m.png")]) == 0
    assert plot.main([str(tmp_path / "none"), "--out", str(tmp_path / "x.png")]) == 2


def test_evaluate_cli_scores_a_checkpoint(finished_run, capsys):
    from experiments import evaluate

    _, d = finished_run
    assert evaluate.main(["--checkpoint", str(d), "--episodes", "2", "--video"]) == 0
    out = json.loads((d / "evaluate_none_120.json").read_text())
    assert out["episodes"] == 2 and len(out["returns"]) == 2 and np.isfinite(out["mean"])
    assert (d / "evaluate_none_120.gif").exists()
    assert evaluate.main(["--checkpoint", str(d / "nope")]) == 2
    assert "no config.json" in capsys.readouterr().err


def test_background_runs_train_and_evaluate_on_disjoint_clips():
    cfg = RunConfig(task="cheetah_run", background="video", eval_episodes=2)
    env, evals = env_pool.make_envs(cfg)
    try:
        train_keys = {c.key for c in env.background.clips}
        for e in evals:
            assert e.background.split == "eval"
            assert train_keys.isdisjoint({c.key for c in e.background.clips})
        assert evals[0].background.seed != evals[1].background.seed
        obs = env.reset()
        assert obs.shape == (84, 84, 9)
        state = env.get_rng_state()
        assert "background" in state  # playback position is part of the resumable state
    finally:
        for e in [env, *evals]:
            e.close()
    with pytest.raises(ValueError, match="synthetic"):
        env_pool.make_envs(RunConfig(task="synthetic", background="video"))


def test_metric_names_traces_the_update_once_per_config(monkeypatch):
    """Every session's start asks for the update's metric names (jax.eval_shape of the whole update): a resume or a
    second run of the same config in one process gets them from JAX's trace cache instead of tracing it again."""
    from ambs_jax import steps
    from ambs_jax.placement import stack

    cfg = tiny_config()
    states = stack([learner.create(cfg, (84, 84, 9), 6, jax.random.PRNGKey(0))])
    calls, real = [], steps.seed_slice
    monkeypatch.setattr(steps, "seed_slice", lambda *a: calls.append(1) or real(*a))
    first = steps.metric_names(states, (84, 84, 9), 6)  # traced here, or by an earlier test of this process
    assert "critic_loss" in first, first
    calls.clear()
    again = stack([learner.create(cfg, (84, 84, 9), 6, jax.random.PRNGKey(1))])  # another seed's state, same shapes
    assert steps.metric_names(again, (84, 84, 9), 6) == first and not calls
