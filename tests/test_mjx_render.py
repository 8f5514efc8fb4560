"""The MJX backend's pixels (issue 11): Warp ray tracing (on its CPU device here) against dm-control's OpenGL,
batched rendering, the device-side env pool, and a short training run on the mjx backend."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax.envs import ensure_gl_backend
from ambs_jax.envs.mjx import env as mjx_env
from ambs_jax.envs.tasks import split_task_name

from ambs_jax.envs.mjx.render import MJXRenderer, RenderConfig, filtered_textures, light_poses, render_config

# mean |difference| per pixel against dm-control's 84 x 84 camera-0 frame of the same state, in [0, 1]. The
# issue's bound is 12/255 = 0.047; measured (CPU; the same to 4 digits with mujoco-mjx 3.17 + warp-lang 1.18 and
# mujoco-mjx 4.1 + warp-lang 1.19): cheetah 0.008, cartpole 0.007, walker 0.015,
# reacher 0.037 (seen from above: its floor's reflection and OpenGL's darker reflective floor), finger 0.007,
# ball_in_cup 0.006 (its string is not drawn)
IMAGE_BOUND = {"cheetah_run": 0.015, "cartpole_swingup": 0.015, "walker_walk": 0.025, "reacher_easy": 12 / 255,
               "finger_spin": 0.015, "ball_in_cup_catch": 0.015}


def _one(state):
    return jax.tree_util.tree_map(lambda x: x[None], state)


@pytest.fixture(scope="module")
def dm_frames():
    ensure_gl_backend()
    from dm_control import suite

    out = {}
    for task in IMAGE_BOUND:
        dm = suite.load(*split_task_name(task), task_kwargs={"random": 0})
        dm.reset()
        out[task] = dm
    return out


@pytest.mark.parametrize("task", list(IMAGE_BOUND))
def test_frame_matches_dm_control(task, dm_frames):
    dm = dm_frames[task]
    env = mjx_env.MJXEnv(task)
    ref = dm.physics.render(84, 84, camera_id=0).astype(np.float64)
    img = jax.jit(MJXRenderer(env, 1))(_one(env.from_dm_control(dm.physics)))
    assert img.shape == (1, 84, 84, 3) and img.dtype == jnp.uint8
    diff = np.abs(np.asarray(img[0], np.float64) - ref).mean() / 255.0
    assert diff < IMAGE_BOUND[task], (task, diff)


def test_batched_worlds_render_independently():
    env = mjx_env.MJXEnv("cartpole_swingup")
    cfg = RenderConfig(samples_per_pixel=1)

    @jax.jit
    def three_carts(key):  # reset worlds with the cart moved to -1, 0, +1
        states = jax.vmap(env.reset)(jax.random.split(key, 3))
        states = states.replace(data=states.data.replace(qpos=states.data.qpos.at[:, 0].set(jnp.array([-1.0, 0, 1]))))
        return jax.vmap(lambda s: s.replace(data=mjx_env._kinematics(env.model, s.data)))(states)

    states = three_carts(jax.random.key(0))
    many = np.asarray(jax.jit(MJXRenderer(env, 3, cfg))(states))
    one = jax.jit(MJXRenderer(env, 1, cfg))
    for k in range(3):
        np.testing.assert_array_equal(np.asarray(one(jax.tree_util.tree_map(lambda x: x[k:k + 1], states)))[0], many[k])
    assert np.abs(many[0].astype(int) - many[2]).mean() > 1.0  # the cart at -1 and at +1 look different
    with pytest.raises(ValueError, match="built for 3 worlds, got a batch of 1"):
        MJXRenderer(env, 3, cfg)(jax.tree_util.tree_map(lambda x: x[:1], states))


def test_light_poses_follow_mujoco():
    """Light positions / directions as MuJoCo's own camlight stage computes them (fixed and trackcom lights)."""
    import mujoco

    for task in ("cheetah_run", "cartpole_swingup"):
        env = mjx_env.MJXEnv(task)
        mm = env.mj_model
        d = mujoco.MjData(mm)
        d.qpos[:] = mm.qpos0 + 0.1
        mujoco.mj_forward(mm, d)
        from mujoco import mjx

        # jitted: op by op, the kinematics were some 500 small compilations (25 s on a CPU)
        pos, dirs = jax.jit(lambda data: light_poses(mm, mjx_env._kinematics(env.model, data)))(mjx.put_data(mm, d))
        assert pos.shape == (mm.nlight, 3) and pos.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(pos), d.light_xpos, atol=1e-5)
        np.testing.assert_allclose(np.asarray(dirs), d.light_xdir, atol=1e-5)


def test_texture_filter_smooths_only_a_copy():
    env = mjx_env.MJXEnv("cheetah_run")
    before = env.mj_model.tex_data.copy()
    m = filtered_textures(env.mj_model, 5)
    np.testing.assert_array_equal(env.mj_model.tex_data, before)
    assert m.tex_data.shape == before.shape and m.tex_data.dtype == np.uint8
    assert np.abs(np.diff(m.tex_data.astype(int))).mean() < np.abs(np.diff(before.astype(int))).mean()
    assert render_config("reacher_easy").specular is False and render_config("cheetah_run").specular is True


def test_a_mismatched_mujoco_and_mjx_are_refused_clearly(monkeypatch, capsys, tmp_path):
    from ambs_jax.envs.mjx import render as mjx_render

    ok = [("4.1.0", "4.1.0"), ("4.1.2", "4.1.0"), ("4.0.1", "3.17.0"), ("3.17.0", "3.17.0"), ("4.2.0.dev1", "4.2.0")]
    assert [mjx_render.version_pair_error(a, b) for a, b in ok] == [None] * len(ok)
    assert mjx_render.version_pair_error("weird", "4.1.0") is None  # unreadable: MJX decides
    # mujoco 4.2.0 with mujoco-mjx 4.1.0 is what pip gave while mjx 4.2.0[warp] pinned a warp-lang PyPI lacked
    msg = mjx_render.version_pair_error("4.2.0", "4.1.0")
    assert "mujoco 4.2.0 and mujoco-mjx 4.1.0 do not match" in msg and "pip install 'mujoco==4.1.0'" in msg
    assert mjx_render.version_pair_error("4.1.0", "3.17.0") and mjx_render.version_pair_error("4.0.1", "4.1.0")
    mjx_render.require_warp()  # the installed pair
    monkeypatch.setattr(mjx_render, "_installed_versions", lambda: ("4.2.0", "4.1.0"))
    with pytest.raises(ImportError, match="do not match"):
        mjx_render.require_warp()
    assert "do not match" in mjx_render.warp_error()  # what experiments/bench_env.py prints
    with pytest.raises(mjx_render.WarpUnavailableError, match="do not match"):  # before MJX's put_model fails
        mjx_env.MJXEnv("cartpole_swingup", physics="warp")
    from experiments import run

    log_dir = tmp_path / "runs"
    assert run.main(["--task", "cartpole_swingup", "--env-backend", "mjx", "--log-dir", str(log_dir)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: mujoco 4.2.0 and mujoco-mjx 4.1.0 do not match") and "Traceback" not in err
    assert not log_dir.exists() or not any(p.is_file() for p in log_dir.rglob("*"))  # refused before writing


def test_mjx_training_run_writes_everything(tmp_path):
    """`--env-backend mjx`: one 1,000-env-step cartpole episode on CPU (action repeat 25 = 40 agent steps, to keep
    it short) with the tiny learner: logs, evaluation, gif, checkpoint, updates with finite losses; the pool's
    frames are device arrays, its frame stack moves, and its RNG state (JSON) restores its resets."""
    from ambs_jax import training
    from ambs_jax.checkpoint import Checkpointer
    from ambs_jax.config import RunConfig
    from ambs_jax.envs.mjx.pool import MJXPool
    from tests.conftest import tiny_config

    cfg = RunConfig(task="cartpole_swingup", env_backend="mjx", env_steps=1000, action_repeat=25, seed_steps=20,
                    batch_size=8,
                    eval_every=0, eval_episodes=1, checkpoint_every=0, log_dir=str(tmp_path), run_name="m",
                    learner=tiny_config())
    pool = MJXPool([cfg])
    obs = pool.reset()
    assert isinstance(obs, jax.Array) and obs.shape == (1, 84, 84, 9) and obs.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(obs[..., :3]), np.asarray(obs[..., 6:]))  # reset: one frame x 3
    obs2, r, done = pool.step(np.zeros((1, 1), np.float32))
    assert r.shape == (1,) and done.shape == (1,) and not done[0]
    np.testing.assert_array_equal(np.asarray(obs2[..., :6]), np.asarray(obs[..., 3:]))  # the stack moved on
    rng = pool.get_rng_states()
    json.dumps(rng)  # a checkpoint keeps it as JSON
    again = pool.reset()
    pool.set_rng_state(0, rng[0])
    np.testing.assert_array_equal(np.asarray(pool.reset()), np.asarray(again))

    # step_on_device (the loop's call): the same episode as step, rewards left on the device, dones counted on
    # the host (True at the 40th agent step only, where the simulator's time limit agrees)
    twin = MJXPool([cfg])
    pool.set_rng_state(0, rng[0])
    twin.set_rng_state(0, rng[0])
    np.testing.assert_array_equal(np.asarray(pool.reset()), np.asarray(twin.reset()))
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 1, 1)).astype(np.float32)
    for i, a in enumerate(actions):
        o_host, r_host, d_host = pool.step(a)
        o_dev, r_dev, d_dev = twin.step_on_device(jnp.asarray(a))
        assert isinstance(r_dev, jax.Array) and r_dev.dtype == jnp.float32 and r_dev.shape == (1,)
        assert isinstance(d_dev, np.ndarray) and d_dev.shape == (1,) and d_dev[0] == (i == 39)
        np.testing.assert_array_equal(d_dev, d_host)
        np.testing.assert_allclose(np.asarray(r_dev), r_host, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(o_dev), np.asarray(o_host))
    twin.reset()
    twin._t = 39  # a count out of step with the simulator is caught at the episode's end
    with pytest.raises(RuntimeError, match="did not end at agent step 40"):
        twin.step_on_device(jnp.zeros((1, 1)))

    d = training.train(cfg, progress=False, quiet=True)
    train = (d / "train.csv").read_text().splitlines()
    assert len(train) == 2 and train[1].startswith("1000,40,0,")
    ev = (d / "eval.csv").read_text().splitlines()
    assert len(ev) == 2 and ev[1].startswith("1000,")
    assert (d / "videos" / "eval_00001000.gif").stat().st_size > 1000
    saved = json.loads((d / "config.json").read_text())["run"]
    assert saved["env_backend"] == "mjx"
    assert cfg.mjx_physics == "auto" and saved["mjx_physics"] == "jax"  # auto, resolved on the CPU
    assert pool.env.physics == "jax"
    timing = json.loads((d / "timing.json").read_text())  # what the simulator was, and that it dropped nothing
    assert timing["physics"] == "jax" and timing["warp_overflow"] == {
        "training_episodes": 0, "evaluations": 0, "training_dropped": [], "evaluation_dropped": []}
    assert Checkpointer(d / "checkpoints").latest_step() == 40
    cols = train[0].split(",")
    row = dict(zip(cols, train[1].split(",")))
    assert int(row["n_updates"]) >= 20 and np.isfinite(float(row["critic_loss"]))

    assert pool.render_config.samples_per_pixel == 3
    assert MJXPool([cfg.replace(mjx_spp=1, eval_episodes=2)]).render_config.samples_per_pixel == 1  # --mjx-spp
    with pytest.raises(ValueError, match="needs --env-backend mjx"):
        cfg.replace(env_backend="dmc", mjx_spp=1).validate()
    two = MJXPool([cfg.replace(worlds_per_seed=2)])  # several worlds per seed: (seeds, worlds, ...)
    obs = two.reset()
    assert obs.shape == (1, 2, 84, 84, 9)
    qpos = np.asarray(two._train[0].data.qpos)
    assert qpos.shape == (2, 2) and not np.array_equal(qpos[0], qpos[1])  # each world its own reset
    obs2, r, done = two.step(np.zeros((1, 2, 1), np.float32))
    assert obs2.shape == (1, 2, 84, 84, 9) and r.shape == (1, 2) and done.shape == (1, 2)
    np.testing.assert_array_equal(np.asarray(obs2[..., :6]), np.asarray(obs[..., 3:]))
