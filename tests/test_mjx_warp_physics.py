"""`--mjx-physics warp` (issue 11): the mjx backend's simulator steps in MuJoCo Warp (on its CPU device here)
instead of MJX's JAX implementation. Resets and the kinematics a reward reads stay in JAX, so only the steps are
checked: the same random-action rollouts against dm-control as tests/test_mjx_env.py, with its horizons and
tolerances (Warp's float32 stays closer to MuJoCo than JAX's: 1e-6 to 4e-6 in qpos over these horizons). Reacher's
target, which dm-control moves in the model every episode, is read only by the reward and the pictures (reacher
disables contacts), both computed in JAX with the world's own model, so its rollout checks that too."""
import warnings
from types import SimpleNamespace

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax.envs.mjx import env as mjx_env
from tests.test_mjx_env import HORIZON, assert_rollout_matches_dm_control

# one worker compiles Warp's physics kernels for all of these (~20 s on a CPU, then ~10 s per model)
pytestmark = pytest.mark.xdist_group("warp_physics")
# sub-steps and contacts (with the batched check), and the model-state target; the other four tasks' Warp steps
# ran the same check by hand (cartpole / cheetah / finger / ball_in_cup: qpos within 1e-6 / 4e-6 / 3e-7 / 1e-6)
WARP_TASKS = ["walker_walk", "reacher_easy"]


@pytest.mark.parametrize("task", WARP_TASKS)
def test_warp_physics_rollout_matches_dm_control(task):
    n = 32  # batched walker worlds below; the Warp call's contact buffer is sized for them
    env = mjx_env.MJXEnv(task, physics="warp", worlds=n)
    step = jax.jit(env.step)
    state = assert_rollout_matches_dm_control(env, step, HORIZON[task])
    if task == "walker_walk":  # batched worlds, from the rollout's last state: each as it would be alone
        # (with the one-world buffer MJX makes by default, 32 walkers overflow Warp's broadphase and worlds 16 and
        # 31 land 0.22 and 0.34 away in qpos after this one agent step)
        states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), state)
        actions = jnp.linspace(-1.0, 1.0, n)[:, None] * jnp.ones((n, env.action_dim))
        batched, rewards, _ = jax.jit(jax.vmap(env.step))(states, actions)
        chex.assert_shape([batched.data.qpos, rewards], [(n, env.mj_model.nq), (n,)])
        for i in (2, n - 1):
            one, r1, _ = step(jax.tree_util.tree_map(lambda x: x[i], states), actions[i])
            np.testing.assert_allclose(np.asarray(one.data.qpos), np.asarray(batched.data.qpos[i]), atol=1e-6)
            np.testing.assert_allclose(float(r1), float(rewards[i]), atol=1e-6)
        assert not np.allclose(np.asarray(batched.data.qpos[0]), np.asarray(batched.data.qpos[3]))
        chex.assert_trees_all_equal(batched.overflow, jnp.zeros((n,), jnp.int32))
        # the same call with the one-world buffer: Warp's broadphase overflow reaches the worlds' states
        small = mjx_env.MJXEnv(task, physics="warp", worlds=1)
        flagged = jax.jit(jax.vmap(small.step))(states, actions)[0].overflow
        chex.assert_shape(flagged, (n,))
        assert mjx_env.overflow_names(np.bitwise_or.reduce(np.asarray(flagged))) == ["broadphase pairs (naconmax)"]
    with pytest.raises(ValueError, match="worlds must be >= 1"):
        mjx_env.MJXEnv(task, physics="warp", worlds=0)


def test_warp_physics_is_chosen_and_refused_clearly(tmp_path):
    from ambs_jax.config import RunConfig
    from ambs_jax.envs.mjx.pool import MJXPool, programs

    cfg = RunConfig(task="cartpole_swingup", env_backend="mjx", mjx_physics="warp", log_dir=str(tmp_path))
    pool = MJXPool([cfg.validate(), cfg.replace(seed=1).validate()])
    assert pool.env.physics == "warp" and pool.env.worlds == 2  # the training worlds' contact buffer holds both
    eval_env = programs(cfg.task, cfg.action_repeat, 2 * cfg.eval_episodes, pool.k, pool.render_config, "warp")[0]
    assert eval_env.worlds == 2 * cfg.eval_episodes  # (cached: the pool's own evaluation programs)
    # an episode whose worlds Warp flagged is named once per kind of world, with the buffer it dropped
    with pytest.warns(RuntimeWarning, match=r"dropped broadphase pairs \(naconmax\) stepping the 4 evaluation"):
        pool._check_overflow(SimpleNamespace(overflow=np.array([0, 0, 4, 4 | 512])), "evaluation")  # seed 1's
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pool._check_overflow(SimpleNamespace(overflow=np.array([8, 0, 0, 0])), "evaluation")  # warned already
        pool._check_overflow(SimpleNamespace(overflow=np.array([0, 512])), "training")  # solver limits only
    # each seed's timing.json counts its own evaluations and training episodes that dropped something
    for k, dropped in enumerate([["contacts (naconmax)"], ["broadphase pairs (naconmax)"]]):
        assert pool.env_report(k) == {"physics": "warp", "warp_overflow": {
            "training_episodes": 0, "evaluations": 1, "training_dropped": [], "evaluation_dropped": dropped}}
    with pytest.raises(ValueError, match="needs --env-backend mjx"):
        cfg.replace(env_backend="dmc").validate()
    with pytest.raises(ValueError, match="must be one of auto, jax, warp"):
        cfg.replace(mjx_physics="mujoco").validate()
    cfg.replace(env_backend="dmc", mjx_physics="auto").validate()  # the default: nothing to choose for dmc
    cfg.replace(env_backend="dmc", mjx_physics="jax").validate()  # what dm-control runs' config.json held
    assert MJXPool([cfg.replace(task="reacher_easy")]).env.physics == "warp"  # its target: reward + pictures only
    with pytest.raises(ValueError, match="unknown mjx physics"):
        mjx_env.MJXEnv("cheetah_run", physics="c")


def test_dropped_overflow_bits_are_mujoco_warps():
    from ambs_jax.envs import ensure_gl_backend

    ensure_gl_backend()  # before mujoco's first import, as every test: else later renders in this worker fail
    from mujoco.mjx.warp import mujoco_warp as mjwp

    kinds = mjwp.OverflowType
    dropped = [kinds.NEFC, kinds.NJMAX_NNZ, kinds.BROADPHASE, kinds.NARROWPHASE, kinds.CCD, kinds.HFIELD,
               kinds.NVMAX, kinds.EPA_HORIZON]
    assert mjx_env.DROPPED_OVERFLOWS == int(np.bitwise_or.reduce([int(k) for k in dropped]))
    assert set(mjx_env.OVERFLOW_NAMES) == {int(k) for k in dropped}
    assert not mjx_env.DROPPED_OVERFLOWS & (int(kinds.ITERATIONS) | int(kinds.LS_ITERATIONS))


def test_auto_physics_is_warp_on_a_gpu_only():
    from ambs_jax.config import resolve_mjx_physics

    assert [resolve_mjx_physics("auto", p) for p in ("gpu", "cpu", "tpu")] == ["warp", "jax", "jax"]
    assert resolve_mjx_physics("jax", "gpu") == "jax" and resolve_mjx_physics("warp", "cpu") == "warp"
    assert resolve_mjx_physics("auto") == ("warp" if jax.default_backend() == "gpu" else "jax")
    with pytest.raises(ValueError, match="must be one of auto, jax, warp"):
        resolve_mjx_physics("mjwarp", "gpu")
