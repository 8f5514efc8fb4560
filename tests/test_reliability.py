"""Reliability: interrupted runs resume without loss, bad input is refused clearly, divergence is caught.

Already covered elsewhere (not repeated here): an unknown task lists the valid ones and a resume with another
config names the differing field (test_training.py); a GL backend that cannot start (test_envs.py); background
sources at the library level (test_backgrounds.py).

Tiny runs on the synthetic pixel task: 20 agent steps (40 env steps) an episode, seed_steps 40 agent steps, so
learning starts at agent step 40 = env step 80 with 40 catch-up updates, then one update per agent step. Every
run has the same replay capacity (60), so the jitted update compiles once for the whole file (compiling it is most
of a tiny run's time on a CPU); the killed / stopped child processes stop before their first update.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ambs_jax
from ambs_jax import steps, training
from ambs_jax import checkpoint as checkpoint_mod
from ambs_jax.checkpoint import CheckpointError, Checkpointer
from ambs_jax.config import RunConfig, to_dict
from ambs_jax.envs import pool as env_pool
from ambs_jax.logging import read_csv
from experiments import run
from tests.conftest import restore_latest, state_template, tiny_config

REPO = Path(__file__).resolve().parents[1]
LOSSES = ("critic_loss", "actor_loss", "representation_loss", "model_loss")


def tiny(tmp_path, **kw) -> RunConfig:
    base = dict(task="synthetic", seed=0, env_steps=240, seed_steps=40, batch_size=8, eval_every=0,
                eval_episodes=1, checkpoint_every=80, log_dir=str(tmp_path), run_name="r", episode_agent_steps=20,
                capacity=60, video=False, learner=tiny_config())
    base.update(kw)
    return RunConfig(**base)


def complete_steps(run_dir: Path) -> list[int]:
    """Checkpoint steps orbax has finished (renamed from its temporary directory, commit marker written)."""
    d = run_dir / "checkpoints"
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit() and (p / "commit_success.txt").exists())


def csv_env_steps(path: Path) -> list[int]:
    """env_step of each complete row of a CSV that another process may be appending to."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    lines = text.split("\n")[1:-1]  # drop the header and the (possibly partial) text after the last newline
    return [int(line.split(",", 1)[0]) for line in lines if line]


def restore_final(run_dir: Path, cfg: RunConfig):
    """(latest step, state, loop dict) of the run's latest checkpoint."""
    return restore_latest(run_dir, state_template(cfg.learner))[:3]


# ----------------------------------------------------------------------------------------------------------
# a training process, killed or stopped
# ----------------------------------------------------------------------------------------------------------
DRIVER = """\
import json, sys
from ambs_jax import training
from ambs_jax.config import run_config_from_dict
cfg = run_config_from_dict(json.loads(open(sys.argv[1]).read()))
training.train(cfg, progress=False)
"""


class Driver:
    """`training.train(cfg)` in a child process (the CLI's full-size network is too slow on a CPU)."""

    def __init__(self, tmp_path: Path, cfg: RunConfig):
        (tmp_path / "cfg.json").write_text(json.dumps(to_dict(cfg)))
        (tmp_path / "driver.py").write_text(DRIVER)
        self.log_path = tmp_path / "driver.log"
        self.log = open(self.log_path, "w")
        env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_PYTHON_CLIENT_PREALLOCATE="false", PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
        self.proc = subprocess.Popen([sys.executable, str(tmp_path / "driver.py"), str(tmp_path / "cfg.json")],
                                     cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT, env=env)

    def output(self) -> str:
        self.log.flush()
        return self.log_path.read_text()

    def wait_for(self, cond, what: str, timeout: float = 300.0):
        t0 = time.time()
        while time.time() - t0 < timeout:
            value = cond()
            if value:
                return value
            if self.proc.poll() is not None:
                raise AssertionError(f"training process exited ({self.proc.returncode}) before {what}:\n"
                                     f"{self.output()[-3000:]}")
            time.sleep(0.01)
        raise AssertionError(f"timed out waiting for {what}:\n{self.output()[-3000:]}")

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()


@pytest.fixture
def driver():
    made = []

    def start(tmp_path, cfg):
        made.append(Driver(tmp_path, cfg))
        return made[-1]

    yield start
    for d in made:
        d.close()


def test_sigkill_mid_run_then_resume_loses_nothing(tmp_path, driver):
    # seed_steps 60: checkpoint at env step 80 (agent step 40), a train.csv row at 120 that no checkpoint holds,
    # then the child starts compiling its first update: the kill lands there, after logged-but-unsaved progress
    cfg = tiny(tmp_path, seed_steps=60)
    d = tmp_path / "r"
    child = driver(tmp_path, cfg)

    def ahead_of_checkpoint():
        steps, rows = complete_steps(d), csv_env_steps(d / "train.csv")
        return bool(steps and rows and rows[-1] > 2 * steps[-1])

    child.wait_for(ahead_of_checkpoint, "a checkpoint and a later train.csv row")
    os.kill(child.proc.pid, signal.SIGKILL)
    assert child.proc.wait(timeout=60) == -signal.SIGKILL
    ckpt_env_step = 2 * complete_steps(d)[-1]
    rows_at_kill = csv_env_steps(d / "train.csv")
    assert rows_at_kill[-1] > ckpt_env_step, (rows_at_kill, ckpt_env_step)

    training.train(cfg, resume=d, progress=False, quiet=True)
    train = read_csv(d / "train.csv")
    # every episode exactly once: no row duplicated by the replayed stretch, none missing
    np.testing.assert_array_equal(train["env_step"], np.arange(40, 241, 40))
    np.testing.assert_array_equal(train["agent_step"], train["env_step"] / 2)
    # training went on after the kill point: updates every episode, finite losses
    after = train["env_step"] > rows_at_kill[-1]
    assert after.any() and np.all(train["n_updates"][after] > 0)
    for col in LOSSES:
        assert np.all(np.isfinite(train[col][after])), col
    # the step counters: final checkpoint at the final agent step, exactly one update per learning agent step
    latest, state, loop = restore_final(d, cfg)
    assert latest == loop["agent_step"] == 120
    assert int(state.step) == 60 + (120 - 61)  # 60 catch-up at agent step 60, then one each for 61..119
    assert sum(train["n_updates"]) == int(state.step)


def test_sigterm_checkpoints_exits_cleanly_and_resumes(tmp_path, driver):
    cfg = tiny(tmp_path, env_steps=200, checkpoint_every=40)
    d = tmp_path / "r"
    child = driver(tmp_path, cfg)
    child.wait_for(lambda: complete_steps(d), "the first checkpoint")  # agent step 20, in the seed phase
    child.proc.send_signal(signal.SIGTERM)
    rc = child.proc.wait(timeout=240)
    out = child.output()
    assert rc == 0, out
    assert "received SIGTERM" in out and f"resume with --resume {d}" in out, out
    stopped_at = complete_steps(d)[-1]
    # the stop waits for the episode's end (20 agent steps an episode): its checkpoint is at one, that episode
    # logged, so no row is lost and no step is counted twice
    assert stopped_at >= 20 and stopped_at % 20 == 0
    rows_at_stop = csv_env_steps(d / "train.csv")
    assert rows_at_stop and rows_at_stop[-1] == 2 * stopped_at
    _, _, loop = restore_final(d, cfg)
    assert loop["agent_step"] == stopped_at and not loop["mid_episode"]
    timing = json.loads((d / "timing.json").read_text())  # a stopped session still says where its time went
    assert timing["agent_steps"] == stopped_at and timing["wall_s"] > 0
    assert timing["env_s"] > 0 and timing["checkpoint_s"] > 0, timing

    training.train(cfg, resume=d, progress=False, quiet=True)
    train = read_csv(d / "train.csv")
    steps = train["env_step"]
    assert list(steps[:len(rows_at_stop)]) == rows_at_stop  # the rows before the stop are kept as they were
    assert np.all(np.diff(steps) > 0) and steps[-1] <= 200  # no duplicates, in order
    # the episodes written after the resume that lie past the seed phase (agent step 40 = env step 80) all updated;
    # a stop at the periodic checkpoint (agent step 20) resumes into the seed phase's second episode, which did not
    after = steps > 2 * max(stopped_at, cfg.seed_steps)
    assert after.any() and np.all(train["n_updates"][after] > 0)
    for col in LOSSES:
        assert np.all(np.isfinite(train[col][after])), col
    latest, state, loop = restore_final(d, cfg)
    assert latest == loop["agent_step"] == 100
    assert int(state.step) == 40 + (100 - 41)  # no update lost or repeated across the stop


class _SignalAtStep:
    """The training env, sending this process SIGTERM right after its `n`-th step."""

    def __init__(self, env, n: int):
        self._env, self._n, self._calls = env, n, 0

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, action):
        out = self._env.step(action)
        self._calls += 1
        if self._calls == self._n:
            signal.raise_signal(signal.SIGTERM)
        return out


def test_signal_on_an_episodes_last_step_keeps_that_episode(tmp_path, monkeypatch):
    """A stop request that lands on the step ending an episode logs the episode before checkpointing."""
    real = env_pool.make_envs
    monkeypatch.setattr(env_pool, "make_envs", lambda cfg: (lambda e: (_SignalAtStep(e[0], 40), e[1]))(real(cfg)))
    cfg = tiny(tmp_path, env_steps=120, checkpoint_every=0)
    d = training.train(cfg, progress=False, quiet=True)
    assert csv_env_steps(d / "train.csv") == [40, 80]  # the episode ending at the signal is in the log
    _, _, loop = restore_final(d, cfg)
    assert loop["agent_step"] == 40 and loop["episode"] == 2 and not loop["mid_episode"]
    monkeypatch.setattr(env_pool, "make_envs", real)
    training.train(cfg, resume=d, progress=False, quiet=True)
    assert csv_env_steps(d / "train.csv") == [40, 80, 120]


# ----------------------------------------------------------------------------------------------------------
# divergence
# ----------------------------------------------------------------------------------------------------------
POISON_FROM_UPDATE = 65  # updates 1..59 end by env step 120; the episode ending at env step 160 holds 60..79
REAL_TRAIN_STEP = steps.train_step


@partial(jax.jit, donate_argnums=0)
def _poison(acc, step):
    """Pure and jitted: the critic loss sum becomes NaN from update POISON_FROM_UPDATE on."""
    return dict(acc, critic_loss=acc["critic_loss"] * jnp.where(step >= POISON_FROM_UPDATE, jnp.nan, 1.0))


def poisoned_train_step(state, buffer, acc, schedule_step, batch_size, due=None):
    # the real (already compiled) jitted update, then the jitted poison: no Python state, nothing recompiled
    state, acc = REAL_TRAIN_STEP(state, buffer, acc, schedule_step, batch_size=batch_size, due=due)
    return state, _poison(acc, state.step)


def test_divergence_stops_with_report_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(steps, "train_step", poisoned_train_step)
    cfg = tiny(tmp_path, checkpoint_every=40)  # checkpoints at agent steps 20, 40, 60, ... until the NaN
    d = tmp_path / "r"
    with pytest.raises(training.DivergenceError) as info:
        training.train(cfg, progress=False, quiet=True)
    msg = str(info.value)
    assert "critic_loss" in msg and "env step 160" in msg and "last good checkpoint: agent step 60" in msg, msg
    assert str(d / "divergence.json") in msg
    report = json.loads((d / "divergence.json").read_text())
    assert report["env_step"] == 160 and report["agent_step"] == 80
    assert report["non_finite"] == ["critic_loss"] and report["metrics"]["critic_loss"] == "nan"
    assert np.isfinite(float(report["metrics"]["actor_loss"]))
    assert report["last_checkpoint"] == 60
    # nothing of the diverged stretch was saved: the latest checkpoint is the last good one, and it restores
    assert complete_steps(d)[-1] == 60
    latest, state, loop = restore_final(d, cfg)
    assert latest == loop["agent_step"] == 60 and int(state.step) == 59 < POISON_FROM_UPDATE
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(state.critic))
    assert csv_env_steps(d / "train.csv")[-1] == 160  # the diverged episode is logged (for the post-mortem)


# ----------------------------------------------------------------------------------------------------------
# bad input, refused clearly
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flags, message", [
    (["--eval-episodes", "0"], "eval_episodes=0 must be >= 1"),
    (["--checkpoint-every", "-5"], "checkpoint_every=-5 must be >= 0"),
    (["--eval-every", "-1"], "eval_every=-1 must be >= 0"),
    (["--env-steps", "0"], "env_steps=0 must be >= 1"),
    (["--capacity", "0"], "capacity=0 must be >= 1"),
    (["--seed-steps", "0"], "seed_steps must be >= 1"),
    (["--action-repeat", "0"], "action_repeat=0 must be >= 1"),
])
def test_cli_refuses_out_of_range_values(tmp_path, capsys, flags, message):
    assert run.main(["--task", "synthetic", "--log-dir", str(tmp_path), "--no-progress", *flags]) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything is written


def test_cli_refuses_non_integer_budget(capsys):
    with pytest.raises(SystemExit) as info:
        run.main(["--task", "synthetic", "--env-steps", "1e6"])
    assert info.value.code == 2
    assert "--env-steps: invalid int value: '1e6'" in capsys.readouterr().err


def test_resume_refuses_a_run_of_another_version(tmp_path, capsys):
    # 1 + 1 updates at agent step 59 of 60: the replay's capacity is the file's 60, so the update compiled for the
    # other runs is reused (a 20-agent-step run's capacity of 21 compiled another)
    cfg = tiny(tmp_path, env_steps=120, seed_steps=59, catchup_updates=1, checkpoint_every=120)
    d = training.train(cfg, progress=False, quiet=True)
    conf = json.loads((d / "config.json").read_text())
    assert conf["ambs_jax_version"] == ambs_jax.__version__
    (d / "config.json").write_text(json.dumps(dict(conf, ambs_jax_version="0.0.0")))
    assert run.main(["--resume", str(d)]) == 2
    err = capsys.readouterr().err
    assert f"written by ambs_jax 0.0.0, this is {ambs_jax.__version__}" in err, err
    with pytest.raises(training.ResumeError, match="0.0.0"):
        training.train(cfg, resume=d, progress=False, quiet=True)
    # same version, but a config field this version does not know (a newer run): named
    conf["run"]["learner"]["from_the_future"] = 1
    (d / "config.json").write_text(json.dumps(conf))
    assert run.main(["--resume", str(d)]) == 2
    assert "learner.from_the_future" in capsys.readouterr().err


def test_full_disk_refuses_checkpoint_and_keeps_the_last(tmp_path, monkeypatch, capsys):
    real = checkpoint_mod.shutil.disk_usage
    calls = []

    def disk_usage(path):  # the first checkpoint sees the real disk, later ones a full one
        calls.append(path)
        usage = real(path)
        return usage if len(calls) == 1 else usage._replace(free=0)

    monkeypatch.setattr(checkpoint_mod.shutil, "disk_usage", disk_usage)
    # 40 env steps an episode, checkpoints at agent steps 20 and 40 (where the full disk ends the run); learning
    # would start at agent step 79 of 80 (a seed phase that takes the whole budget is refused), so no update of
    # the CLI's full-size network is compiled
    argv = ["--task", "synthetic", "--env-steps", "160", "--seed-steps", "79", "--batch-size", "8",
            "--checkpoint-every", "40", "--eval-every", "0", "--eval-episodes", "1", "--episode-agent-steps", "20",
            "--log-dir", str(tmp_path), "--run-name", "r", "--no-progress", "--no-video"]
    assert run.main(argv) == 2
    err = capsys.readouterr().err
    assert "only 0.00 GiB free" in err and "--no-save-replay" in err, err
    assert "the last complete checkpoint (step 20) is kept" in err, err
    d = tmp_path / "r"
    assert complete_steps(d) == [20]
    assert [p.name for p in (d / "checkpoints").iterdir()] == ["20"]  # no partial checkpoint left behind
    ck = Checkpointer(d / "checkpoints")
    assert ck.latest_step() == 20
    with pytest.raises(CheckpointError, match=r"only 0\.00 GiB free .* \(step 20\) is kept"):  # the library's error
        ck.save(40, {"w": jnp.zeros(3)}, {"agent_step": 40}, min_free_bytes=1 << 20)
    assert ck.latest_step() == 20
    ck.close()


def test_torn_checkpoint_is_ignored(tmp_path):
    """What a kill during a save leaves (orbax's temporary directory) is never picked, and does not block saving."""
    ck = Checkpointer(tmp_path / "ck")
    state = {"w": jnp.arange(4.0)}
    ck.save(1, state, {"agent_step": 1})
    ck.close()
    import shutil

    shutil.copytree(tmp_path / "ck" / "1", tmp_path / "ck" / "2.orbax-checkpoint-tmp-1765000000000000")
    (tmp_path / "ck" / "2.orbax-checkpoint-tmp-1765000000000000" / "commit_success.txt").unlink()
    ck = Checkpointer(tmp_path / "ck")
    assert ck.latest_step() == 1
    ck.save(2, {"w": jnp.arange(4.0) + 1}, {"agent_step": 2})
    restored, loop, _ = ck.restore(state)
    ck.close()
    assert loop["agent_step"] == 2
    np.testing.assert_array_equal(restored["w"], np.arange(4.0) + 1)


def test_background_source_without_frames_is_refused(tmp_path, capsys):
    base = ["--task", "cheetah_run", "--background", "video", "--env-steps", "100", "--log-dir", str(tmp_path),
            "--no-progress", "--no-video"]
    assert run.main(base + ["--background-source", "/nonexistent/*.mp4",
                            "--eval-background-source", "/nonexistent/*.mp4"]) == 2
    err = capsys.readouterr().err
    assert "matched no files" in err and "/nonexistent" in err, err
    # a folder of frames that holds no frames
    empty = tmp_path / "frames"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    assert run.main(base + ["--background-source", str(empty), "--eval-background-source", str(empty),
                            "--allow-background-overlap"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(empty) in err, err
    assert [p.name for p in tmp_path.iterdir()] == ["frames"]  # refused runs leave no run directories


def test_missing_eval_background_source_names_the_flag_after_the_training_source(tmp_path, capsys):
    """A glob of training clips without held-out ones: the error names --eval-background-source, and comes only
    once the training glob itself has been checked (a glob matching nothing is named as such first)."""
    base = ["--task", "cheetah_run", "--background", "video", "--env-steps", "100", "--log-dir", str(tmp_path / "runs"),
            "--no-progress", "--no-video", "--compile-cache", "off"]
    assert run.main(base + ["--background-source", str(tmp_path / "nonexistent" / "*.mp4")]) == 2
    err = capsys.readouterr().err
    assert "matched no files" in err and "--eval-background-source" not in err, err
    clips = tmp_path / "clips"
    clips.mkdir()
    for name in ("a", "b"):
        (clips / f"{name}.mp4").write_bytes(b"")  # listed, never decoded: the refusal comes first
    assert run.main(base + ["--background-source", str(clips / "*.mp4")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --eval-background-source is required with --background-source") and \
        str(clips / "*.mp4") in err and "2 training clips" in err, err
    assert err.count("\n") == 1 and "eval_source is required" not in err, err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_log_dir_that_cannot_be_created_is_one_line_naming_the_flag(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    argv = ["--task", "synthetic", "--no-progress", "--compile-cache", "off"]
    assert run.main(argv + ["--log-dir", str(blocker / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --log-dir {blocker / 'runs'}: cannot create the run directory") and \
        err.count("\n") == 1 and "give a --log-dir you can write to" in err, err
    # a read-only --log-dir (emulated: these tests may run as root, whom permissions do not stop)
    real_mkdir = Path.mkdir

    def read_only_mkdir(self, *a, **k):
        if tmp_path / "ro" in (self, *self.parents):
            raise PermissionError(13, "Permission denied", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", read_only_mkdir)
    assert run.main(argv + ["--log-dir", str(tmp_path / "ro"), "--run-name", "r"]) == 2
    err = capsys.readouterr().err
    ro = tmp_path / "ro"
    assert err.startswith(f"error: --log-dir {ro}: cannot create the run directory {ro / 'r'}"), err
    assert "Permission denied" in err and err.count("\n") == 1 and "Traceback" not in err, err


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A run stopped at env step 80 (--stop-after) with its checkpoints at agent steps 20 and 40, in the seed
    phase: nothing compiled. Tests damage copies of it."""
    tmp = tmp_path_factory.mktemp("stopped")
    cfg = tiny(tmp, checkpoint_every=40)
    d = training.train(cfg, progress=False, quiet=True, stop_after=80)
    assert complete_steps(d) == [20, 40]
    return d


def _copy_run(src: Path, tmp_path: Path) -> Path:
    import shutil

    dst = tmp_path / "r"
    shutil.copytree(src, dst)
    return dst


def _largest_file(d: Path) -> Path:
    return max((p for p in d.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _truncate(p: Path) -> None:
    os.truncate(p, p.stat().st_size // 2)


DAMAGES = {  # name -> (what it does to checkpoint 40, what the error must say)
    "truncated_data": (lambda s: _truncate(_largest_file(s / "state")), "is truncated"),
    "truncated_replay": (lambda s: _truncate(_largest_file(s / "replay" / "ocdbt.process_0")), "is truncated"),
    "deleted_metadata": (lambda s: (s / "state" / "_METADATA").unlink(), "is missing its metadata"),
    "truncated_loop": (lambda s: _truncate(s / "loop" / "metadata"), "is truncated"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_resume_refuses_a_damaged_checkpoint_before_writing(stopped_run, tmp_path, capsys, damage):
    """One line naming the checkpoint, what is wrong and the way on; config.json untouched; following the way on
    (moving the damaged step aside) resumes from the previous checkpoint."""
    d = _copy_run(stopped_run, tmp_path)
    step_dir = d / "checkpoints" / "40"
    harm, says = DAMAGES[damage]
    harm(step_dir)
    config_before = (d / "config.json").read_bytes()
    argv = ["--resume", str(d), "--env-steps", "120", "--no-progress"]
    assert run.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: checkpoint {step_dir} {says}") and err.count("\n") == 1, err
    assert "Traceback" not in err and "parameter shapes" not in err, err
    assert "previous checkpoint (step 20)" in err and f"mv {step_dir} " in err and "start afresh" in err, err
    assert (d / "config.json").read_bytes() == config_before  # nothing written before the inputs are checked
    moved = Path(err.split(f"mv {step_dir} ")[1].split(")")[0])
    assert moved.parent == d
    step_dir.rename(moved)  # the fix the message gives
    assert run.main(["--resume", str(d), "--stop-after", "80", "--no-progress"]) == 0
    _, _, loop = restore_final(d, tiny(tmp_path))
    assert loop["agent_step"] == 40 and complete_steps(d) == [20, 40]
    assert "resumed from" in capsys.readouterr().out


def test_resume_refuses_a_budget_below_the_steps_done(stopped_run, tmp_path, capsys):
    d = _copy_run(stopped_run, tmp_path)
    config_before = (d / "config.json").read_bytes()
    assert run.main(["--resume", str(d), "--env-steps", "60", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --env-steps 60 is below what {d} has already done: 80 env steps (agent step 40")
    assert "pass --env-steps 80 or more" in err and err.count("\n") == 1, err
    assert (d / "config.json").read_bytes() == config_before
    # the budget it has done exactly is fine (the run just finishes: final eval and checkpoint)
    assert run.main(["--resume", str(d), "--env-steps", "80", "--no-progress"]) == 0
    assert json.loads((d / "config.json").read_text())["run"]["env_steps"] == 80


def test_damaged_checkpoint_without_an_earlier_one_says_start_afresh(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    state = {"w": jnp.arange(4.0)}
    ck.save(1, state, {"agent_step": 1})
    ck.close()
    (tmp_path / "ck" / "1" / "state" / "_METADATA").unlink()
    ck = Checkpointer(tmp_path / "ck")
    with pytest.raises(CheckpointError) as info:
        ck.restore(state)
    ck.close()
    msg = str(info.value)
    assert msg.startswith(f"checkpoint {tmp_path / 'ck' / '1'} is missing its metadata") and "\n" not in msg, msg
    assert "no earlier checkpoint is kept: start afresh" in msg, msg


def test_signal_during_the_catch_up_is_honoured_and_resume_finishes_it(tmp_path, monkeypatch):
    """A SIGTERM in the middle of the 1,000-style catch-up stops within CATCHUP_POLL updates; the resumed run
    does the remaining catch-up updates, so the total update count is the uninterrupted one (exactness of the
    logs and parameters: tests/test_stops.py)."""
    import signal as _signal

    from ambs_jax import training as T
    from ambs_jax.config import LearnerConfig, RunConfig

    stops = []
    orig_enter = T._Stop.__enter__

    def enter(self):
        stops.append(self)
        return orig_enter(self)

    calls = {"n": 0}
    orig_step = steps.train_step

    def counting_step(*a, **k):
        calls["n"] += 1
        if calls["n"] == 60 and stops:
            stops[-1].signal = _signal.SIGTERM
        return orig_step(*a, **k)

    monkeypatch.setattr(T._Stop, "__enter__", enter)
    monkeypatch.setattr(steps, "train_step", counting_step)
    lc = LearnerConfig(num_filters=8, hidden_dim=32, model_hidden_dim=32, meta_hidden_dim=16)
    cfg = RunConfig(task="synthetic", env_steps=120, seed_steps=20, catchup_updates=200, batch_size=8,
                    eval_every=0, eval_episodes=1, checkpoint_every=0, log_dir=str(tmp_path), run_name="r",
                    episode_agent_steps=20, capacity=60, video=False, learner=lc)  # the file's update program
    d = T.train(cfg, progress=False, quiet=True)
    assert calls["n"] <= 60 + T.CATCHUP_POLL  # stopped well before the 200 catch-up updates
    monkeypatch.setattr(steps, "train_step", orig_step)
    T.train(cfg, resume=d, progress=False, quiet=True)
    _, state, _ = restore_final(d, cfg)
    # uninterrupted: 200 catch-up updates at agent step 20, then one per agent step 21..59
    assert int(state.step) == 200 + (60 - 21)
