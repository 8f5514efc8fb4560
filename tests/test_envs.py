"""Tests for ambs_jax.envs (few rendered frames: software EGL is slow on CPU hosts)."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from ambs_jax.envs import (
    ACTION_REPEAT,
    DEFAULT_ACTION_REPEAT,
    DMCEnv,
    GLBackendError,
    SyntheticEnv,
    UnknownTaskError,
    ensure_gl_backend,
    make_env,
    valid_tasks,
)
from ambs_jax.envs.dmc import gl as dmc_gl
from ambs_jax.envs.dmc.env import map_action_to_bounds
from ambs_jax.envs.tasks import split_task_name


def _raw_suite():
    ensure_gl_backend()
    from dm_control import suite

    return suite


@pytest.fixture(scope="module")
def cheetah():
    env = DMCEnv("cheetah_run", seed=3)
    yield env
    env.close()


# ---------------------------------------------------------------- presets / names


def test_action_repeat_presets():
    assert ACTION_REPEAT == {
        "cartpole_swingup": 8,
        "finger_spin": 2,
        "cheetah_run": 4,
        "walker_walk": 2,
        "reacher_easy": 4,
        "ball_in_cup_catch": 4,
    }
    assert DEFAULT_ACTION_REPEAT == 2
    env = DMCEnv("cartpole_swingup", seed=0)  # no frame rendered
    assert env.action_repeat == 8 and env.max_episode_agent_steps == 125
    assert DMCEnv("cartpole_swingup", seed=0, action_repeat=3).max_episode_agent_steps == 334


def test_task_name_split_and_valid_tasks():
    assert split_task_name("ball_in_cup_catch") == ("ball_in_cup", "catch")
    assert split_task_name("point_mass_easy") == ("point_mass", "easy")
    assert split_task_name("humanoid_CMU_run") == ("humanoid_CMU", "run")
    names = valid_tasks()
    assert names[:6] == list(ACTION_REPEAT)
    suite = _raw_suite()
    assert {f"{d}_{t}" for d, t in suite.ALL_TASKS} == set(names)
    assert len(names) == len(set(names))
    assert "synthetic" in valid_tasks(include_synthetic=True)


def test_unknown_task_error_lists_names_and_suggests():
    with pytest.raises(UnknownTaskError) as info:
        DMCEnv("cheetah_rn", seed=0)
    assert isinstance(info.value, ValueError)
    msg = str(info.value)
    assert "Did you mean 'cheetah_run'?" in msg
    for name in ACTION_REPEAT:
        assert name in msg
    assert "ALL_TASKS" in msg and "point_mass_easy" in msg and "quadruped_walk" in msg
    # paper tasks are listed before the rest
    assert msg.index("walker_walk") < msg.index("acrobot_swingup")
    with pytest.raises(UnknownTaskError):
        make_env("not_a_domain_at_all", 0)


def test_non_paper_task_uses_default_action_repeat():
    env = make_env("point_mass_easy", seed=1)
    assert isinstance(env, DMCEnv)
    assert env.action_repeat == DEFAULT_ACTION_REPEAT
    assert env.max_episode_agent_steps == 500
    assert env.camera_id == 0
    obs = env.reset()
    assert obs.shape == (84, 84, 9) == env.observation_shape and obs.dtype == np.uint8
    obs, reward, done = env.step(np.zeros(env.action_dim))
    assert obs.shape == (84, 84, 9) and isinstance(reward, float) and 0.0 <= reward <= 2.0 and not done
    env.close()


def test_quadruped_uses_camera_2():
    env = DMCEnv("quadruped_walk", seed=0)  # constructed only, never rendered
    assert env.camera_id == 2
    assert DMCEnv("quadruped_walk", seed=0, camera_id=1).camera_id == 1
    assert DMCEnv("walker_walk", seed=0).camera_id == 0


# ---------------------------------------------------------------- DMC wrapper


def test_wrapper_matches_raw_dm_control(cheetah):
    suite = _raw_suite()
    raw = suite.load("cheetah", "run", task_kwargs={"random": 3})
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(3, 6))

    obs = cheetah.reset()
    raw.reset()
    np.testing.assert_allclose(cheetah.physics.get_state(), raw.physics.get_state())
    assert cheetah.action_repeat == 4 and cheetah.max_episode_agent_steps == 250
    assert obs.shape == (84, 84, 9) == cheetah.observation_shape and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs[..., 0:3], obs[..., 3:6])
    np.testing.assert_array_equal(obs[..., 3:6], obs[..., 6:9])

    for a in actions:
        new_obs, reward, done = cheetah.step(a)
        raw_reward = 0.0
        for _ in range(4):
            ts = raw.step(a)
            raw_reward += ts.reward
        np.testing.assert_allclose(reward, raw_reward, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(cheetah.physics.get_state(), raw.physics.get_state())
        assert not done
        assert new_obs.shape == (84, 84, 9) and new_obs.dtype == np.uint8
        # oldest first: the stack shifts by one frame
        np.testing.assert_array_equal(new_obs[..., 0:3], obs[..., 3:6])
        np.testing.assert_array_equal(new_obs[..., 3:6], obs[..., 6:9])
        assert not np.array_equal(new_obs[..., 6:9], obs[..., 6:9])  # the body moved
        obs = new_obs


def test_renderer_pixels_equal_physics_render(cheetah):
    cheetah.reset()
    ours = cheetah.render(84)
    ref = cheetah.physics.render(84, 84, camera_id=0)
    assert ours.shape == ref.shape == (84, 84, 3) and ours.dtype == np.uint8
    assert np.abs(ours.astype(np.float64) - ref.astype(np.float64)).mean() < 1.0
    assert ours.std() > 1.0  # not a blank image


def test_action_validation_and_mapping(cheetah):
    cheetah.reset()  # the module's env may not have been reset yet: xdist spreads this module's tests over workers
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        cheetah.step(np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        cheetah.step(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        cheetah.step(np.full(6, np.nan))
    fresh = DMCEnv("cheetah_run", seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        fresh.step(np.zeros(6))

    # general affine map [-1, 1] -> [low, high], clipped
    low, high = np.array([0.0, -2.0, -1.0]), np.array([1.0, 2.0, 1.0])
    np.testing.assert_allclose(map_action_to_bounds([-1, 1, 0.5], low, high), [0.0, 2.0, 0.5])
    np.testing.assert_allclose(map_action_to_bounds([0, 0, 0], low, high), [0.5, 0.0, 0.0])
    np.testing.assert_allclose(map_action_to_bounds([5, -5, 3], low, high), [1.0, -2.0, 1.0])
    # huge bounds (lqr uses +-1e10) are treated as unbounded: passthrough
    np.testing.assert_allclose(map_action_to_bounds([0.3], [-1e10], [1e10]), [0.3])

    # and the wrapper really applies it to what dm_control receives
    fresh._action_low = np.zeros(6)
    fresh._action_high = np.full(6, 0.5)
    seen = []
    orig_step = fresh._env.step
    fresh._env.step = lambda a: (seen.append(np.array(a)), orig_step(a))[1]
    fresh.reset()
    fresh.step(np.array([-1.0, 1.0, 0.0, 2.0, -3.0, 0.5]))
    assert len(seen) == 4
    np.testing.assert_allclose(seen[0], [0.0, 0.5, 0.25, 0.5, 0.0, 0.375])
    fresh.close()


def test_make_env_dispatch():
    assert isinstance(make_env("synthetic", 0), SyntheticEnv)
    short = make_env("synthetic_short", 0, action_repeat=3)
    assert isinstance(short, SyntheticEnv) and short.max_episode_agent_steps == 10 and short.action_repeat == 3
    env = make_env("ball_in_cup_catch", 0, frame_stack=2)
    assert isinstance(env, DMCEnv) and env.observation_shape == (84, 84, 6) and env.action_repeat == 4


# ---------------------------------------------------------------- GL backend


def test_gl_backend_failure_is_helpful(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(GLBackendError) as info:
        ensure_gl_backend(candidates=("nonexistent_backend",))
    assert isinstance(info.value, RuntimeError)
    msg = str(info.value)
    assert "nonexistent_backend" in msg
    assert "apt-get install libegl1 libgl1" in msg and "libosmesa6" in msg and "NVIDIA" in msg
    assert "exit code" in msg  # stderr of the failed attempt is included
    assert "MUJOCO_GL" not in os.environ


def test_gl_backend_respects_preset(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(dmc_gl, "_library_loads", lambda name: True)  # whether or not this machine has libOSMesa
    assert ensure_gl_backend(candidates=("nonexistent_backend",)) == "osmesa"


def test_preset_gl_backend_without_its_library_is_one_line(monkeypatch, tmp_path, capsys):
    """MUJOCO_GL=osmesa without libOSMesa: one line naming the package or MUJOCO_GL=egl, not PyOpenGL's
    NullFunctionError at the first render; nothing left in --log-dir."""
    from experiments import run

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(dmc_gl, "_library_loads", lambda name: name != "OSMesa")  # libOSMesa not installed
    with pytest.raises(GLBackendError) as info:
        ensure_gl_backend()
    msg = str(info.value)
    assert msg.startswith("MUJOCO_GL=osmesa needs the libOSMesa library") and "\n" not in msg, msg
    assert "apt-get install libosmesa6" in msg and "MUJOCO_GL=egl" in msg, msg
    assert run.main(["--task", "cheetah_run", "--env-steps", "100", "--log-dir", str(tmp_path), "--no-progress",
                     "--compile-cache", "off"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {msg}\n", err
    assert not any(tmp_path.iterdir())
    monkeypatch.setenv("MUJOCO_GL", "egl")  # the other way round: libEGL missing names its package
    monkeypatch.setattr(dmc_gl, "_library_loads", lambda name: name != "EGL")
    with pytest.raises(GLBackendError, match=r"apt-get install libegl1\), or set MUJOCO_GL=osmesa"):
        ensure_gl_backend()


def test_library_check_finds_a_library_that_exists():
    assert dmc_gl._library_loads("c") and not dmc_gl._library_loads("surely_not_a_library_ambs_jax")


def test_renderer_gl_failure_is_one_line(cheetah, monkeypatch):
    """An OpenGL error creating the renderer (PyOpenGL's NullFunctionError, say) becomes one GLBackendError."""
    import mujoco

    class NullFunctionError(Exception):
        pass

    NullFunctionError.__module__ = "OpenGL.error"

    def broken(*a, **k):
        raise NullFunctionError("Attempt to call an undefined function OSMesaCreateContextExt\nmore")

    monkeypatch.setattr(mujoco, "Renderer", broken)
    with pytest.raises(GLBackendError) as info:
        cheetah.render(17)  # a size not rendered before: a new renderer
    msg = str(info.value)
    assert "MuJoCo cannot create an OpenGL renderer (NullFunctionError: Attempt to call" in msg and "\n" not in msg
    def too_big(*a, **k):
        raise ValueError("size too big")

    monkeypatch.setattr(mujoco, "Renderer", too_big)
    with pytest.raises(ValueError, match="size too big"):  # not a GL problem: left as it is
        cheetah.render(18)


# ---------------------------------------------------------------- synthetic


def test_synthetic_interface_and_done():
    env = SyntheticEnv(seed=0, episode_agent_steps=7)
    assert env.action_repeat == 2 and env.action_dim == 6
    assert env.frame_shape == (84, 84, 3) and env.observation_shape == (84, 84, 9)
    obs = env.reset()
    assert obs.shape == (84, 84, 9) and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs[..., 0:3], obs[..., 6:9])
    rng = np.random.default_rng(1)
    for t in range(env.max_episode_agent_steps):
        new_obs, reward, done = env.step(rng.uniform(-1, 1, 6))
        assert 0.0 <= reward <= env.action_repeat
        assert done == (t == env.max_episode_agent_steps - 1)
        np.testing.assert_array_equal(new_obs[..., 0:6], obs[..., 3:9])
        assert not np.array_equal(new_obs[..., 6:9], obs[..., 6:9])
        obs = new_obs
    with pytest.raises(RuntimeError):
        env.step(np.zeros(6))
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))
    assert env.render(64).shape == (64, 64, 3)
    assert SyntheticEnv().max_episode_agent_steps == 50


def _rollout(seed, n=20):
    env = SyntheticEnv(seed=seed, action_dim=4, frame_stack=2, image_size=32)
    obs = [env.reset()]
    rewards = []
    rng = np.random.default_rng(42)
    for _ in range(n):
        o, r, _ = env.step(rng.uniform(-1, 1, 4))
        obs.append(o)
        rewards.append(r)
    return np.stack(obs), np.array(rewards)


def test_synthetic_determinism_and_signal():
    o1, r1 = _rollout(5)
    o2, r2 = _rollout(5)
    o3, _ = _rollout(6)
    assert o1.shape == (21, 32, 32, 6)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(o1[0], o3[0])
    # the reward depends on the action (same state, different actions)
    a, b = SyntheticEnv(seed=9), SyntheticEnv(seed=9)
    a.reset(), b.reset()
    assert a.step(np.zeros(6))[1] != b.step(np.ones(6))[1]


def test_synthetic_is_fast():
    env = SyntheticEnv(seed=0, episode_agent_steps=10**6)
    env.reset()
    action = np.zeros(6)
    n = 500
    t0 = time.perf_counter()
    for _ in range(n):
        env.step(action)
    per_step = (time.perf_counter() - t0) / n
    assert per_step < 2e-3, per_step  # ~0.1 ms here; loose bound against CI noise
