"""Stops (SIGTERM / SIGINT, --stop-after) anywhere in a run resume exactly: a stop waits for the episode's end, or
lands between the catch-up updates that begin an episode; the resumed run's logs and parameters equal an
uninterrupted run's. Also: a seed phase that takes the whole budget is refused, and the progress bar's phases.

Tiny runs on the synthetic pixel task (action repeat 2, 20 agent steps = 40 env steps an episode). The signals
are real ones (`signal.raise_signal`, so the loop's handler runs), raised from inside the env's step or the
update at chosen points of a session.
"""
from __future__ import annotations

import io
import json
import signal

import jax
import numpy as np
import pytest

from ambs_jax import steps, training
from ambs_jax.config import RunConfig
from ambs_jax.envs import pool as env_pool
from ambs_jax.logging import read_csv
from experiments import run
from tests.conftest import restore_latest, state_template, tiny_config

TIMING_COLUMNS = {"fps", "env_ms", "learner_ms", "wall_time"}  # host timings: differ between any two runs


def tiny(tmp_path, name, **kw) -> RunConfig:
    base = dict(task="synthetic", seed=0, env_steps=240, seed_steps=30, catchup_updates=10, batch_size=8,
                eval_every=80, eval_episodes=1, checkpoint_every=0, log_dir=str(tmp_path), run_name=name,
                episode_agent_steps=20, capacity=60, video=False, learner=tiny_config())
    base.update(kw)
    return RunConfig(**base)


class _SignalAtSteps:
    """The training env, sending this process SIGTERM right after its n-th step of this session, each n given."""

    def __init__(self, env, at):
        self._env, self._at, self._calls = env, set(at), 0

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, action):
        out = self._env.step(action)
        self._calls += 1
        if self._calls in self._at:
            signal.raise_signal(signal.SIGTERM)
        return out


REAL_MAKE_ENVS = env_pool.make_envs


def signal_env_at(monkeypatch, at):
    real = REAL_MAKE_ENVS
    monkeypatch.setattr(env_pool, "make_envs", lambda cfg: (lambda e: (_SignalAtSteps(e[0], at), e[1]))(real(cfg)))


def rows(path):
    """A CSV's rows as text, timing columns dropped: what must be equal to the character."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    keep = [i for i, h in enumerate(header) if h not in TIMING_COLUMNS]
    return [[line.split(",")[i] for i in keep] for line in lines]


def assert_same_run(d, ref, cfg):
    assert rows(d / "train.csv") == rows(ref / "train.csv")
    assert rows(d / "eval.csv") == rows(ref / "eval.csv")
    _, s, loop, _ = restore_latest(d, state_template(cfg.learner))
    _, s_ref, loop_ref, _ = restore_latest(ref, state_template(cfg.learner))
    assert loop["agent_step"] == loop_ref["agent_step"] and loop["episode"] == loop_ref["episode"]
    for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(s_ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # bit-equal on the CPU


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    cfg = tiny(tmp, "ref")
    return cfg, training.train(cfg, progress=False, quiet=True)


def test_signals_mid_episode_twice_resume_as_if_never_stopped(tmp_path, monkeypatch, reference, capsys):
    """SIGTERM at agent step 13 (seed phase, mid-episode) and, after the resume, at agent step 20 + 12 = 32 (two
    steps into learning, mid-episode; the catch-up began mid-episode at agent step 30): each session stops at its
    episode's end, logs it, and the three sessions together equal the uninterrupted run, rows and parameters."""
    cfg_ref, ref = reference
    cfg = tiny(tmp_path, "r")
    d = tmp_path / "r"
    signal_env_at(monkeypatch, [13])
    training.train(cfg, progress=False)
    out = capsys.readouterr().out
    assert "received SIGTERM" in out and "stopping at this episode's end, 7 agent steps (14 env steps) away" in out
    assert [int(x) for x in read_csv(d / "train.csv")["env_step"]] == [40]  # the episode in progress was logged
    _, _, loop, _ = restore_latest(d, state_template(cfg.learner))
    assert loop["agent_step"] == 20 and not loop["mid_episode"]
    timing = json.loads((d / "timing.json").read_text())
    assert timing["agent_steps"] == 20
    for key in ("env_s", "learner_wait_s", "eval_s", "checkpoint_s"):  # the eval at env step 0 included
        assert timing[key] > 0, (key, timing)

    signal_env_at(monkeypatch, [12])
    training.train(cfg, resume=d, progress=False, quiet=True)
    assert [int(x) for x in read_csv(d / "train.csv")["env_step"]] == [40, 80]
    timing = json.loads((d / "timing.json").read_text())
    assert timing["agent_steps"] == 20 and timing["env_s"] > 0 and timing["learner_wait_s"] > 0
    assert timing["eval_s"] > 0 and timing["checkpoint_s"] > 0  # eval at env step 80, the stop's checkpoint

    monkeypatch.setattr(env_pool, "make_envs", REAL_MAKE_ENVS)
    training.train(cfg, resume=d, progress=False, quiet=True)
    assert_same_run(d, ref, cfg_ref)


def test_stop_after_mid_episode_lands_on_the_episode_end(tmp_path, reference):
    cfg_ref, ref = reference
    cfg = tiny(tmp_path, "r")
    d = training.train(cfg, progress=False, quiet=True, stop_after=50)  # env step 50: inside the second episode
    assert [int(x) for x in read_csv(d / "train.csv")["env_step"]] == [40, 80]
    d = training.train(cfg, resume=d, progress=False, quiet=True, stop_after=130)
    assert [int(x) for x in read_csv(d / "train.csv")["env_step"]] == [40, 80, 120, 160]
    training.train(cfg, resume=d, progress=False, quiet=True)
    assert_same_run(d, ref, cfg_ref)


def test_signals_inside_the_catch_up_stop_between_updates_and_resume_exactly(tmp_path, monkeypatch):
    """The catch-up begins an episode (seed_steps 20): a SIGTERM at its 12th update stops within CATCHUP_POLL
    updates with a checkpoint of agent step 20 that holds the updates done; the resumed session is stopped
    again inside the catch-up (the checkpoint of the same step is replaced), and the third session finishes
    it: logs and parameters equal the uninterrupted run's."""
    cfg = tiny(tmp_path, "ref", seed_steps=20, catchup_updates=60, env_steps=120, eval_every=40)
    ref = training.train(cfg, progress=False, quiet=True)
    cfg = cfg.replace(run_name="r")
    d = tmp_path / "r"
    real_step = steps.train_step
    calls = {"n": 0, "at": None}

    def signalling_step(*a, **k):
        calls["n"] += 1
        if calls["n"] == calls["at"]:
            signal.raise_signal(signal.SIGTERM)
        return real_step(*a, **k)

    monkeypatch.setattr(steps, "train_step", signalling_step)
    done = 0
    for session, at in enumerate((12, 9)):
        calls.update(n=0, at=at)
        training.train(cfg, resume=d if session else None, progress=False, quiet=True)
        assert calls["n"] < at + training.CATCHUP_POLL  # stopped well before the 60 catch-up updates
        _, state, loop, _ = restore_latest(d, state_template(cfg.learner))
        assert loop["agent_step"] == 20 and loop["catchup"]["done"] == int(state.step) == done + calls["n"]
        done = int(state.step)
        assert [int(x) for x in read_csv(d / "train.csv")["env_step"]] == [40]
    calls["at"] = None
    training.train(cfg, resume=d, progress=False, quiet=True)
    assert_same_run(d, ref, cfg)


def test_second_signal_stops_at_once_keeping_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    cfg = tiny(tmp_path, "r", checkpoint_every=40, eval_every=0)
    signal_env_at(monkeypatch, [25, 26])  # both inside the second episode
    with pytest.raises(KeyboardInterrupt):
        training.train(cfg, progress=False, quiet=True)
    assert "received a second SIGTERM: stopping at once; the last checkpoint is kept" in capsys.readouterr().out
    _, _, loop, _ = restore_latest(tmp_path / "r", state_template(cfg.learner))
    assert loop["agent_step"] == 20  # the periodic checkpoint at env step 40: the stop wrote none
    assert [int(x) for x in read_csv(tmp_path / "r" / "train.csv")["env_step"]] == [40]


def test_a_seed_phase_that_takes_the_whole_budget_is_refused(tmp_path, capsys):
    with pytest.raises(ValueError) as info:
        RunConfig(task="cartpole_swingup", env_steps=3000, seed_steps=1000).check_seed_phase(8)
    msg = str(info.value)
    assert msg == ("--seed-steps 1,000 agent steps x action repeat 8 = 8,000 env steps of random actions >= "
                   "--env-steps 3,000: no update would run; pass --seed-steps 374 or fewer, or --env-steps above "
                   "8,000"), msg
    RunConfig(env_steps=3000, seed_steps=374).check_seed_phase(8)  # 374 x 8 = 2,992: one agent step learns
    RunConfig(env_steps=8001, seed_steps=1000).check_seed_phase(8)
    argv = ["--task", "synthetic", "--env-steps", "80", "--seed-steps", "40", "--log-dir", str(tmp_path),
            "--no-progress", "--compile-cache", "off"]
    assert run.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --seed-steps 40 agent steps x action repeat 2 = 80 env steps") and \
        "--env-steps 80" in err and err.count("\n") == 1, err
    assert not any(tmp_path.iterdir())  # no run directory left
    help_text = " ".join(run.build_parser().format_help().split())  # argparse wraps lines
    assert "AGENT steps, not env steps" in help_text and "4,000 env steps on cheetah_run" in help_text


def test_progress_bar_shows_the_phase_and_restarts_its_rate():
    out = io.StringIO()
    bar = training._Progress(True, 1000, 0, "t", file=out)
    bar.set_phase("seed")
    assert bar.bar.bar_format == training._Progress.NO_ETA and "phase=seed" in str(bar.bar)
    bar.bar._ema_dn(100), bar.bar._ema_dt(0.01)  # a fast seed phase's rate
    bar.advance(100)
    bar.set_phase("catch-up", "catch-up 3/10 (1.2 s/update)")
    assert "catch-up 3/10" in str(bar.bar) and not bar.bar._ema_dt()  # its rate restarted
    bar.bar._ema_dn(100), bar.bar._ema_dt(0.01)
    bar.set_phase("learning")
    assert bar.bar.bar_format is None and not bar.bar._ema_dt() and bar.bar.initial == 100
    assert "phase=learning" in str(bar.bar) and "?" in str(bar.bar)  # no rate (and ETA) until learning has one
    bar.bar._ema_dn(10), bar.bar._ema_dt(1.0)
    bar.set_phase("eval")  # eval keeps the learning phase's rate
    assert "phase=eval" in str(bar.bar) and bar.bar._ema_dt()
    bar.set_stats(ret="5")
    assert "phase=learning" in str(bar.bar) and "ret=5" in str(bar.bar)
    bar.close()
