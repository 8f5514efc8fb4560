"""MJX physics for the paper's dm-control tasks: N worlds stepped in one jitted call (issue 11, first part).

The models are dm-control's own XML (``<domain>.get_model_and_assets()``), loaded into MuJoCo and put on the
device with ``mjx.put_model`` (MJX's JAX implementation). MJX cannot simulate with the energy flag that
dm-control's XML enables for its own diagnostics, so it is cleared: energy is never an input to the dynamics.
Reset distributions, rewards (dm-control's ``tolerance`` shapes, `tolerance` below) and the 1,000-step time limit
are written here in JAX from dm-control's task definitions.

One environment step is dm-control's: its control timestep's worth of ``mj_step`` (walker 10, finger 2, the
others 1), followed, as its "legacy" ``physics.step()`` does, by the position and velocity stages at the new state,
so the reward reads the state the step lands in. An agent step repeats the action ``action_repeat`` times and sums
the rewards (as `ambs_jax.envs.dmc.env.DMCEnv`); an episode is 1,000 environment steps.

``MJXEnv(task, physics="warp")`` (``experiments.run --mjx-physics warp``) runs the simulator steps in MuJoCo Warp
instead, the library the renderer already uses; resets (rare) and the kinematics after a step stay in JAX, so a
world's state is the same JAX data either way. (Reacher's per-world target lives in the model, which Warp shares
across worlds; reacher disables contacts, so only its reward and pictures read the target, both in JAX.) The worlds
of one Warp call share one contact buffer: ``MJXEnv(task, physics="warp", worlds=N)`` sizes it for the N worlds
the caller vmaps.

Everything is a pure function of an immutable `EnvState`; batch worlds with ``jax.vmap``:

    env = MJXEnv("cheetah_run")
    states = jax.vmap(env.reset)(jax.random.split(key, 4096))
    states, reward, done = jax.jit(jax.vmap(env.step))(states, actions)        # (4096,) each
    states = jax.jit(jax.vmap(env.auto_reset))(states, done, keys)             # finished worlds start over

``MJXEnv(task, video_frames=T)`` adds the natural-video background's per-world frame counter (`EnvState.bg_frame`)
and loads the XML recoloured as the dm-control backend's ``--background video`` does; `mjx_render.composite_video`
applies the mask to the rendered frames.

Pixels come from MJX's ray tracer (`ambs_jax.envs.mjx.render`), and `ambs_jax.envs.mjx.pool` makes both a
training env pool (`experiments.run --env-backend mjx`). Tasks: the paper's six (cartpole_swingup, cheetah_run,
walker_walk, reacher_easy, finger_spin, ball_in_cup_catch; its string is a spatial tendon, which MJX simulates).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ambs_jax.config import MJX_PHYSICS
from ambs_jax.envs.dmc.gl import ensure_gl_backend
from ambs_jax.envs.tasks import ACTION_REPEAT, DEFAULT_ACTION_REPEAT, SUITE_EPISODE_SIM_STEPS, split_task_name

# MuJoCo Warp's overflow bits (mujoco_warp.OverflowType) that mean it dropped something, and what it dropped: NEFC (1),
# NJMAX_NNZ (2), BROADPHASE (4), NARROWPHASE (8), CCD (16), HFIELD (32), NVMAX (128), EPA_HORIZON (256); not its
# solver's iteration limits (512, 1024), which MuJoCo's C solver reaches too, nor sensor-only overflows
OVERFLOW_NAMES = {1: "constraint rows (njmax)", 2: "constraint Jacobian (njmax_nnz)", 4: "broadphase pairs (naconmax)",
                  8: "contacts (naconmax)", 16: "CCD contacts", 32: "height-field contacts", 128: "island dofs (nvmax)",
                  256: "EPA horizon"}
DROPPED_OVERFLOWS = sum(OVERFLOW_NAMES)  # their mask (distinct bits: the sum is the OR)


# a video background's random start frame is drawn from the reset key folded with this (the physics' draws stay
# those of a clean reset)
VIDEO_KEY_FOLD = 77


def overflow_names(bits: int) -> list[str]:
    """The buffers MuJoCo Warp's overflow bitmask `bits` names (of `DROPPED_OVERFLOWS`)."""
    return [name for bit, name in OVERFLOW_NAMES.items() if int(bits) & bit]


SIGMOIDS = ("gaussian", "hyperbolic", "long_tail", "reciprocal", "cosine", "linear", "quadratic", "tanh_squared")


# ----------------------------------------------------------------------------------------------------------
# dm-control's reward shapes, in JAX
# ----------------------------------------------------------------------------------------------------------
def _sigmoid(x, value_at_1: float, sigmoid: str):
    """1 at x = 0, `value_at_1` at |x| = 1, decreasing in |x| (the shapes of dm_control.utils.rewards)."""
    if sigmoid in ("cosine", "linear", "quadratic"):
        if not 0.0 <= value_at_1 < 1.0:
            raise ValueError(f"value_at_margin must lie in [0, 1) for the {sigmoid} shape, got {value_at_1}")
    elif sigmoid in SIGMOIDS:
        if not 0.0 < value_at_1 < 1.0:
            raise ValueError(f"value_at_margin must lie in (0, 1) for the {sigmoid} shape, got {value_at_1}")
    else:
        raise ValueError(f"unknown sigmoid {sigmoid!r}; one of {', '.join(SIGMOIDS)}")
    if sigmoid == "gaussian":
        s = math.sqrt(-2.0 * math.log(value_at_1))
        return jnp.exp(-0.5 * (x * s) ** 2)
    if sigmoid == "hyperbolic":
        return 1.0 / jnp.cosh(x * math.acosh(1.0 / value_at_1))
    if sigmoid == "long_tail":
        return 1.0 / ((x * math.sqrt(1.0 / value_at_1 - 1.0)) ** 2 + 1.0)
    if sigmoid == "reciprocal":
        return 1.0 / (jnp.abs(x) * (1.0 / value_at_1 - 1.0) + 1.0)
    if sigmoid == "tanh_squared":
        return 1.0 - jnp.tanh(x * math.atanh(math.sqrt(1.0 - value_at_1))) ** 2
    if sigmoid == "cosine":
        u = x * (math.acos(2.0 * value_at_1 - 1.0) / math.pi)
        return jnp.where(jnp.abs(u) < 1.0, (1.0 + jnp.cos(math.pi * u)) / 2.0, 0.0)
    if sigmoid == "linear":
        u = x * (1.0 - value_at_1)
        return jnp.where(jnp.abs(u) < 1.0, 1.0 - u, 0.0)
    u = x * math.sqrt(1.0 - value_at_1)  # quadratic
    return jnp.where(jnp.abs(u) < 1.0, 1.0 - u ** 2, 0.0)


def tolerance(x, bounds=(0.0, 0.0), margin: float = 0.0, sigmoid: str = "gaussian", value_at_margin: float = 0.1):
    """1 inside [lower, upper]; outside, `sigmoid` of the distance to the nearer bound in units of `margin`
    (0 outside when margin = 0). dm_control.utils.rewards.tolerance's definition, as a jnp function."""
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"bounds must be (lower, upper) with lower <= upper, got {bounds}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    x = jnp.asarray(x)
    inside = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(inside, 1.0, 0.0).astype(x.dtype)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    return jnp.where(inside, 1.0, _sigmoid(d, value_at_margin, sigmoid)).astype(x.dtype)


# ----------------------------------------------------------------------------------------------------------
# the tasks
# ----------------------------------------------------------------------------------------------------------
def _kinematics(m, d):
    """The position and velocity stages a dm-control reward may read (xpos / xmat, subtree velocities)."""
    from mujoco import mjx

    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    d = mjx.com_vel(m, d)
    return mjx.subtree_vel(m, d)


def _jax_field(d, name: str):
    """A field of MJX data that newer MJX keeps in the JAX backend's `_impl` (contact, subtree_linvel)."""
    impl = getattr(d, "_impl", None)
    return getattr(impl, name) if impl is not None and hasattr(impl, name) else getattr(d, name)


def _cartpole_reset(env: "MJXEnv", d, key):
    """Cart at 0.01 N(0, 1), pole hanging down at pi + 0.01 N(0, 1), velocities 0.01 N(0, 1) (swing-up)."""
    k1, k2 = jax.random.split(key)
    qpos = jnp.array([0.0, math.pi], d.qpos.dtype) + 0.01 * jax.random.normal(k1, (2,), d.qpos.dtype)
    qvel = 0.01 * jax.random.normal(k2, (env.mj_model.nv,), d.qvel.dtype)
    return d.replace(qpos=qpos, qvel=qvel)


def _cartpole_reward(env: "MJXEnv", d):
    """The smooth swing-up reward: upright * centred * small control * small angular velocity."""
    upright = (d.xmat[2, 2, 2] + 1.0) / 2.0  # the pole's zz: cosine of its angle from vertical
    centred = (1.0 + tolerance(d.qpos[0], margin=2.0)) / 2.0
    small_control = (4.0 + tolerance(d.ctrl[0], margin=1.0, value_at_margin=0.0, sigmoid="quadratic")) / 5.0
    small_velocity = (1.0 + tolerance(d.qvel[1], margin=5.0)) / 2.0
    return upright * small_control * small_velocity * centred


CHEETAH_RUN_SPEED = 10.0


CHEETAH_SETTLE_STEPS = 200


def _cheetah_reset(env: "MJXEnv", d, key):
    """Limited joints uniform in their ranges, then 200 passive simulator steps to settle; time back to 0."""
    lo, hi = env.joint_ranges
    u = jax.random.uniform(key, (len(env.limited_joints),), d.qpos.dtype)
    return cheetah_settle(env, d, lo + (hi - lo) * u)


def _legacy_step2(m, d):
    """MuJoCo's mj_step2 (actuation, acceleration, constraint solve, Euler) on whatever position / velocity
    stage `d` holds, possibly stale: what dm-control's legacy `physics.step()` starts with."""
    from mujoco import mjx

    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    d = mjx.solve(m, d)
    return mjx.euler(m, d)


def cheetah_settle(env: "MJXEnv", d, joint_sample):
    """dm-control's Cheetah.initialize_episode from a sample of the limited joints, faithfully: its reset()
    ran mj_forward at qpos0, the task then writes the joints and calls physics.step(nstep=200), whose legacy
    step begins with mj_step2 on the stage computed at qpos0 (stale: mass matrix, contacts) before 199 ordinary
    steps; time is set back to 0. (Settling from a fresh mj_forward instead lands up to 7e-3 away in qpos.)"""
    from mujoco import mjx

    if env.mj_model.opt.integrator != 0:
        raise NotImplementedError("the legacy first step is emulated for the Euler integrator only")
    m = env.model
    d = mjx.forward(m, d.replace(ctrl=jnp.zeros_like(d.ctrl)))  # Physics.reset(): forward, no actuation
    d = d.replace(qpos=d.qpos.at[np.asarray(env.limited_joints, np.int32)].set(joint_sample.astype(d.qpos.dtype)))
    d = _legacy_step2(m, d)
    d = jax.lax.fori_loop(0, CHEETAH_SETTLE_STEPS - 1, lambda _, x: mjx.step(m, x), d)
    return d.replace(time=jnp.zeros_like(d.time))


def _cheetah_reward(env: "MJXEnv", d):
    """tolerance(forward speed of the torso subtree, (10, inf), margin 10, linear, 0 at the margin)."""
    speed = _jax_field(d, "subtree_linvel")[env.torso_body, 0]
    return tolerance(speed, bounds=(CHEETAH_RUN_SPEED, float("inf")), margin=CHEETAH_RUN_SPEED,
                     value_at_margin=0.0, sigmoid="linear")


WALKER_STAND_HEIGHT = 1.2
WALKER_WALK_SPEED = 1.0


def _randomize_limited_and_rotational(env: "MJXEnv", d, key):
    """dm-control's randomize_limited_and_rotational_joints for hinge / slide models: limited joints uniform in
    their range, unlimited hinges uniform in [-pi, pi], unlimited slides left at qpos0."""
    lo, hi = env.random_joint_bounds
    u = jax.random.uniform(key, lo.shape, d.qpos.dtype)
    return d.replace(qpos=d.qpos.at[env.random_joint_qpos].set(lo + (hi - lo) * u))


def _walker_reward(env: "MJXEnv", d):
    """stand * (5 move + 1) / 6: stand = (3 tolerance(torso height, (1.2, inf), margin 0.6) + upright) / 4,
    move = tolerance(forward speed, (1, inf), margin 0.5, linear, 0.5 at the margin)."""
    torso = env.torso_body
    standing = tolerance(d.xpos[torso, 2], bounds=(WALKER_STAND_HEIGHT, float("inf")), margin=WALKER_STAND_HEIGHT / 2)
    upright = (1.0 + d.xmat[torso, 2, 2]) / 2.0
    stand = (3.0 * standing + upright) / 4.0
    move = tolerance(_jax_field(d, "subtree_linvel")[torso, 0], bounds=(WALKER_WALK_SPEED, float("inf")),
                     margin=WALKER_WALK_SPEED / 2, value_at_margin=0.5, sigmoid="linear")
    return stand * (5.0 * move + 1.0) / 6.0


REACHER_EASY_TARGET_SIZE = 0.05


def _geom(m, name: str) -> int:
    import mujoco

    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def _reacher_easy_edits(mm):
    """Reacher(target_size=.05).initialize_episode sets the target's radius (every episode, the same)."""
    mm.geom_size[_geom(mm, "target"), 0] = REACHER_EASY_TARGET_SIZE


def _reacher_target(env: "MJXEnv", key):
    """The target's (x, y) = radius (sin angle, cos angle), angle ~ U(0, 2 pi), radius ~ U(.05, .20): dm-control
    writes it into the model (geom_pos), so here it is per-world state."""
    ka, kr = jax.random.split(key)
    angle = jax.random.uniform(ka, (), jnp.float32, 0.0, 2.0 * math.pi)
    radius = jax.random.uniform(kr, (), jnp.float32, 0.05, 0.20)
    return jnp.stack([radius * jnp.sin(angle), radius * jnp.cos(angle)])


def _reacher_world(env: "MJXEnv", target):
    g = _geom(env.mj_model, "target")
    return env.model.replace(geom_pos=env.model.geom_pos.at[g, :2].set(target))


def _reacher_reward(env: "MJXEnv", d):
    """1 when the finger touches the target (centre distance in the plane <= the sum of their radii), else 0."""
    mm = env.mj_model
    t, f = _geom(mm, "target"), _geom(mm, "finger")
    dist = jnp.linalg.norm(d.geom_xpos[t, :2] - d.geom_xpos[f, :2])
    return tolerance(dist, bounds=(0.0, float(mm.geom_size[t, 0] + mm.geom_size[f, 0])))


FINGER_SPIN_VELOCITY = 15.0
FINGER_MAX_ATTEMPTS = 1000


def _finger_spin_edits(mm):
    """Spin.initialize_episode's constant edits: the target and tip sites hidden, the hinge's damping .03."""
    import mujoco

    for site in ("target", "tip"):
        mm.site_rgba[mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_SITE, site), 3] = 0.0
    hinge = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_JOINT, "hinge")
    mm.dof_damping[mm.jnt_dofadr[hinge]] = 0.03


def _redraw_until_contact_free(env: "MJXEnv", draw_qpos, d, key, max_attempts: int):
    """`draw_qpos(d, key)` -> data, redrawn until the collision pass finds no contact (penetration), at most
    `max_attempts` draws (the last one stays). dm-control's tasks loop the same way on `ncon > 0` after a forward
    pass; only the kinematics and the collision pass decide it, so only those run here."""
    from mujoco import mjx

    m = env.model

    def draw(k):
        dd = draw_qpos(d, k)
        return dd, jnp.any(_jax_field(mjx.collision(m, mjx.kinematics(m, dd)), "contact").dist < 0)

    def body(carry):
        k, _, n, _ = carry
        k, sub = jax.random.split(k)
        dd, bad = draw(sub)
        return k, dd, n + 1, bad

    k0, sub = jax.random.split(key)
    d0, bad0 = draw(sub)
    _, dd, _, _ = jax.lax.while_loop(lambda c: c[3] & (c[2] < max_attempts), body, (k0, d0, jnp.int32(1), bad0))
    return dd


def _finger_reset(env: "MJXEnv", d, key):
    """dm-control's _set_random_joint_angles: randomize_limited_and_rotational_joints, redrawn until the
    forward pass finds no contact (at most 1,000 draws, as dm-control, which then raises; here the last draw
    stays)."""
    return _redraw_until_contact_free(env, lambda dd, k: _randomize_limited_and_rotational(env, dd, k), d, key,
                                      FINGER_MAX_ATTEMPTS)


def _finger_spin_reward(env: "MJXEnv", d):
    """1 while the spinner turns at <= -15 rad/s (the hinge's joint velocity sensor), else 0."""
    return jnp.where(d.qvel[env.finger_hinge_dof] <= -FINGER_SPIN_VELOCITY, 1.0, 0.0).astype(jnp.float32)


BALL_X_RANGE = (-0.2, 0.2)
BALL_Z_RANGE = (0.2, 0.5)
BALL_MAX_ATTEMPTS = 1000


def _ball_in_cup_reset(env: "MJXEnv", d, key):
    """BallInCup.initialize_episode: the ball's slide joints ball_x ~ U(-.2, .2), ball_z ~ U(.2, .5) (the cup at
    qpos0), redrawn until nothing penetrates (dm-control loops without a bound; here at most 1,000 draws)."""
    ix, iz = env.ball_qpos

    def draw(dd, k):
        kx, kz = jax.random.split(k)
        x = jax.random.uniform(kx, (), dd.qpos.dtype, *BALL_X_RANGE)
        z = jax.random.uniform(kz, (), dd.qpos.dtype, *BALL_Z_RANGE)
        return dd.replace(qpos=dd.qpos.at[ix].set(x).at[iz].set(z))

    return _redraw_until_contact_free(env, draw, d, key, BALL_MAX_ATTEMPTS)


def _ball_in_cup_reward(env: "MJXEnv", d):
    """1 while the ball's centre is inside the (invisible) target box in the cup's x-z plane, shrunk by the ball's
    radius on every side (Physics.in_target), else 0."""
    target_site, ball_body, half_size = env.ball_in_cup_geometry
    gap = jnp.abs(d.site_xpos[target_site, jnp.array([0, 2])] - d.xpos[ball_body, jnp.array([0, 2])])
    return jnp.all(gap < half_size).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class TaskDef:
    domain: str
    reset: Callable  # (env, data at qpos0 / qvel 0, key) -> data
    reward: Callable  # (env, data after a legacy step) -> scalar
    model_kwargs: dict = dataclasses.field(default_factory=dict)
    sample_task_state: Callable | None = None  # (env, key) -> (k,): what the task randomises in the model
    world_model: Callable | None = None  # (env, task_state) -> mjx model of that world
    model_edits: Callable | None = None  # (MjModel) -> None: constant edits the task makes (reacher's size)
    task_state_of: Callable | None = None  # (MjModel) -> (k,): the task state a dm-control model holds


TASKS = {
    "cartpole_swingup": TaskDef("cartpole", _cartpole_reset, _cartpole_reward, {"num_poles": 1}),
    "cheetah_run": TaskDef("cheetah", _cheetah_reset, _cheetah_reward),
    "walker_walk": TaskDef("walker", _randomize_limited_and_rotational, _walker_reward),
    "finger_spin": TaskDef("finger", _finger_reset, _finger_spin_reward, model_edits=_finger_spin_edits),
    "reacher_easy": TaskDef("reacher", _randomize_limited_and_rotational, _reacher_reward,
                            sample_task_state=_reacher_target, world_model=_reacher_world,
                            model_edits=_reacher_easy_edits,
                            task_state_of=lambda mm: mm.geom_pos[_geom(mm, "target"), :2]),
    "ball_in_cup_catch": TaskDef("ball_in_cup", _ball_in_cup_reset, _ball_in_cup_reward),
}


def check_task(task: str) -> None:
    """ValueError naming the tasks this backend has (and the way out) unless `task` is one of them."""
    if task not in TASKS:
        raise ValueError(f"the mjx backend has no task {task!r} yet; it has {', '.join(sorted(TASKS))} "
                         "(--env-backend dmc runs the others)")


def load_model(task: str, recolour: bool = False):
    """dm-control's MjModel of `task`, energy flag cleared (MJX refuses it; it never enters the dynamics).
    `recolour`: the XML first goes through `backgrounds.recolour_model_xml`, the recolouring the dm-control
    backend's ``--background video`` loads (blue sky without stars, floor grey or bluer, blue body colours made
    orange), so the B > G and B > R mask takes the same pixels; colours only, the dynamics are unchanged."""
    import importlib

    ensure_gl_backend()  # dm-control reads MUJOCO_GL when first imported: choose it before mujoco / dm_control come in
    import mujoco

    check_task(task)
    module = importlib.import_module(f"dm_control.suite.{TASKS[task].domain}")
    xml, assets = module.get_model_and_assets(**TASKS[task].model_kwargs)
    if recolour:
        from ambs_jax.envs.dmc.backgrounds import recolour_model_xml

        xml, assets = recolour_model_xml(xml, assets, TASKS[task].domain)
    model = mujoco.MjModel.from_xml_string(xml.decode() if isinstance(xml, bytes) else xml, assets)
    model.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    if TASKS[task].model_edits:
        TASKS[task].model_edits(model)
    return model


def has_contacts(model) -> bool:
    """Whether an MjModel simulates contacts (cartpole and reacher disable them), i.e. whether MuJoCo Warp's
    contact buffer, which the worlds of one call share, matters for it."""
    import mujoco

    return not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT


def control_sub_steps(task: str) -> int:
    """Simulator steps per dm-control environment step (its control timestep / the model timestep)."""
    from dm_control import suite

    env = suite.load(*split_task_name(task))
    return int(env._n_sub_steps)  # noqa: SLF001  (dm-control keeps it private; set by its control_timestep)


class EnvState(struct.PyTreeNode):
    """One world: its MJX data (position / velocity stages current), env steps into the episode, and what the
    task randomises in the MODEL at reset, kept as state (reacher: the target's x, y; else empty)."""

    data: object
    t: jax.Array  # int32: environment (control) steps into the episode
    task_state: jax.Array  # float32 (k,)
    # int32: MuJoCo Warp's overflow bits that dropped something (contacts, constraint rows) this episode, OR-ed
    # over its steps (`DROPPED_OVERFLOWS`; always 0 with MJX's JAX physics)
    overflow: jax.Array
    # int32: the natural-video background's frame index of this world (`MJXEnv(video_frames=T)`; None without
    # one): drawn at random in [0, T) at the world's first reset, one on per agent step and per reset, wrapping
    # at T, never rewound at an episode's end (dm-control's `NaturalVideoBackground.index`)
    bg_frame: jax.Array | None = None


class MJXEnv:
    """N-world-ready MJX version of a dm-control task (pure `reset` / `step` / `auto_reset`; vmap for N)."""

    def __init__(self, task: str, action_repeat: int | None = None, physics: str = "jax", worlds: int = 1,
                 video_frames: int = 0, recolour: bool | None = None):
        """`worlds`: the most worlds one call steps together (the size of the caller's vmap). Warp physics only:
        the worlds of one Warp call share one contact buffer, so it is sized for this many (MJX's default holds
        one world's contacts; 32 cheetah worlds stepped with it drop contacts and leave the dynamics within 25
        agent steps). MJX's JAX physics keeps each world's contacts with the world and ignores it.

        `video_frames`: T > 0 gives every world a natural-video frame counter (`EnvState.bg_frame`, wrapping at
        T, the length of the clip `mjx_render.composite_video` indexes) and, unless `recolour` says otherwise,
        loads the model recoloured for the mask as the dm-control backend's ``--background video`` does."""
        ensure_gl_backend()  # before the first mujoco import (see load_model)
        import mujoco
        from mujoco import mjx

        if physics not in MJX_PHYSICS:
            raise ValueError(f"unknown mjx physics {physics!r}; one of {', '.join(MJX_PHYSICS)}")
        if int(worlds) < 1:
            raise ValueError(f"worlds must be >= 1, got {worlds}")
        self.task, self.physics, self.worlds = task, physics, int(worlds)
        self._state_of_data_jit = None  # from_dm_control's kinematics, jitted on first use
        if int(video_frames) < 0:
            raise ValueError(f"video_frames must be >= 0, got {video_frames}")
        self.video_frames = int(video_frames)
        self.recolour = self.video_frames > 0 if recolour is None else bool(recolour)
        self.mj_model = load_model(task, self.recolour)  # refuses tasks without a definition here
        self.taskdef = TASKS[task]
        self.n_sub_steps = control_sub_steps(task)
        self.model = mjx.put_model(self.mj_model)
        if physics == "warp":  # the simulator steps run in MuJoCo Warp; resets and kinematics stay in JAX
            from ambs_jax.envs.mjx.render import require_warp

            require_warp()
            if self.taskdef.world_model and has_contacts(self.mj_model):
                # Warp steps every world with the shared model; reacher's per-world target (model state) is safe
                # only because reacher disables contacts, so nothing but its reward and pictures read it
                raise ValueError(f"{task} keeps per-world state in its model and has contacts, which the Warp "
                                 "physics here steps with one shared model; use --mjx-physics jax")
            self.warp_model = mjx.put_model(self.mj_model, impl="warp")
            # contact buffer for `worlds` worlds: MJX's default for one world (the contacts and broadphase pairs
            # MuJoCo Warp would give it) times the worlds; constraint rows are per world already
            per_world = int(mjx.make_data(self.mj_model, impl="warp")._impl.naconmax)
            self.warp_template = mjx.make_data(self.mj_model, impl="warp", naconmax=per_world * self.worlds)
        self.action_repeat = int(action_repeat or ACTION_REPEAT.get(task, DEFAULT_ACTION_REPEAT))
        if self.action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        self.episode_env_steps = SUITE_EPISODE_SIM_STEPS
        self.episode_agent_steps = math.ceil(self.episode_env_steps / self.action_repeat)
        self.action_dim = int(self.mj_model.nu)
        mm = self.mj_model
        # qpos indices of the limited joints (dm-control's cheetah reset assumes one dof per joint)
        self.limited_joints = tuple(int(mm.jnt_qposadr[j]) for j in range(mm.njnt) if mm.jnt_limited[j])
        lim = [j for j in range(mm.njnt) if mm.jnt_limited[j]]
        self.joint_ranges = (jnp.asarray(mm.jnt_range[lim, 0], jnp.float32),
                             jnp.asarray(mm.jnt_range[lim, 1], jnp.float32))
        self.torso_body = max(0, mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_BODY, "torso"))
        hinge_joint = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_JOINT, "hinge")
        self.finger_hinge_dof = int(mm.jnt_dofadr[hinge_joint]) if hinge_joint >= 0 else -1
        if task == "ball_in_cup_catch":  # qpos of the ball's slides; the target site, ball body, in-target bound
            jnt = lambda n: int(mm.jnt_qposadr[mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_JOINT, n)])  # noqa: E731
            self.ball_qpos = (jnt("ball_x"), jnt("ball_z"))
            site = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_SITE, "target")
            ball = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_BODY, "ball")
            self.ball_in_cup_geometry = (site, ball, jnp.asarray(mm.site_size[site, [0, 2]] - mm.geom_size[
                _geom(mm, "ball"), 0], jnp.float32))
        # joints randomize_limited_and_rotational_joints draws, in its order (hinge / slide only here)
        hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
        rand = [(j, tuple(mm.jnt_range[j]) if mm.jnt_limited[j] else (-math.pi, math.pi)) for j in range(mm.njnt)
                if mm.jnt_type[j] in (hinge, slide) and (mm.jnt_limited[j] or mm.jnt_type[j] == hinge)]
        self.random_joint_qpos = np.asarray([mm.jnt_qposadr[j] for j, _ in rand], np.int32)
        self.random_joint_bounds = (jnp.asarray([b[0] for _, b in rand], jnp.float32),
                                    jnp.asarray([b[1] for _, b in rand], jnp.float32))

    # -- pure functions ------------------------------------------------------------------------------------
    def reset(self, key, bg_frame=None) -> EnvState:
        """A fresh episode from the task's reset distribution (dm-control: mj_resetData, the task's
        initialize_episode, then mj_forward).

        With a video background (`video_frames` T > 0) the world's frame counter: `bg_frame` None or < 0 draws
        a random start in [0, T) (from `key` folded, so the physics' draws are those of a clean reset); a
        counter >= 0 (the world's previous episode) moves on one frame, mod T, as dm-control's reset does."""
        from mujoco import mjx

        d = mjx.make_data(self.model)
        k_joints, k_task = jax.random.split(key)
        d = self.taskdef.reset(self, d, k_joints)
        ts = (self.taskdef.sample_task_state(self, k_task) if self.taskdef.sample_task_state
              else jnp.zeros((0,), jnp.float32))
        return EnvState(data=mjx.forward(self.world_model(ts), d), t=jnp.zeros((), jnp.int32), task_state=ts,
                        overflow=jnp.zeros((), jnp.int32), bg_frame=self._reset_bg_frame(key, bg_frame))

    def _reset_bg_frame(self, key, bg_frame):
        if not self.video_frames:
            return None
        start = jax.random.randint(jax.random.fold_in(key, VIDEO_KEY_FOLD), (), 0, self.video_frames, jnp.int32)
        if bg_frame is None:
            return start
        bg_frame = jnp.asarray(bg_frame, jnp.int32)
        return jnp.where(bg_frame < 0, start, self.advance_bg_frame(bg_frame))

    def advance_bg_frame(self, bg_frame):
        """The counter one frame on, wrapping at `video_frames` (None stays None: no video)."""
        if bg_frame is None or not self.video_frames:
            return bg_frame
        return (bg_frame + 1) % self.video_frames

    def from_dm_control(self, physics, bg_frame: int = 0) -> EnvState:
        """The EnvState of a dm-control physics of the same task (its data, and the task state its model holds),
        e.g. to continue one of its episodes in MJX; with a video background, at frame `bg_frame` (e.g. the
        dm-control env's ``background.index``). Host-side, not jittable; the kinematics run as one jitted program
        (compiled once per env: op by op they were some 250 small compilations a model on a CPU), so every array
        of the state is committed to the device, as a jitted step's outputs are (a mix recompiles the step)."""
        from mujoco import mjx

        ts = (jnp.asarray(self.taskdef.task_state_of(physics.model.ptr), jnp.float32) if self.taskdef.task_state_of
              else jnp.zeros((0,), jnp.float32))
        if self._state_of_data_jit is None:
            self._state_of_data_jit = jax.jit(self.state_of_data)
        return self._state_of_data_jit(mjx.put_data(self.mj_model, physics.data.ptr), ts, jnp.int32(bg_frame))

    def state_of_data(self, d, task_state, bg_frame=0) -> EnvState:
        """The EnvState of MJX data `d` (e.g. `mjx.put_data` of a dm-control physics) with its task state: the
        position / velocity stages computed, t = 0 (and with a video background, frame counter `bg_frame`).
        Jittable and vmappable (`from_dm_control` is its host-side front end)."""
        return EnvState(data=_kinematics(self.world_model(task_state), d), t=jnp.int32(0), task_state=task_state,
                        overflow=jnp.int32(0),
                        bg_frame=jnp.asarray(bg_frame, jnp.int32) % self.video_frames if self.video_frames else None)

    def world_model(self, task_state):
        """The MJX model of one world: the shared model with its task state written in (reacher's target)."""
        return self.taskdef.world_model(self, task_state) if self.taskdef.world_model else self.model

    def control_step(self, d, action, m):
        """One dm-control environment step (legacy physics.step): `n_sub_steps` mj_steps with ctrl = action
        (walker: 10 of 2.5 ms each; cartpole, cheetah: 1), then the position / velocity stages. Returns (data,
        the dropped-buffer overflow bits of its Warp steps: int32, 0 with JAX physics)."""
        from mujoco import mjx

        d = d.replace(ctrl=action.astype(d.ctrl.dtype))
        if self.physics == "warp":
            sub_step = self._warp_step
        else:
            sub_step = lambda x: (mjx.step(m, x), jnp.int32(0))  # noqa: E731
        if self.n_sub_steps == 1:
            d, bits = sub_step(d)
        else:
            def body(_, carry):
                x, b = carry
                x, b_new = sub_step(x)
                return x, b | b_new

            d, bits = jax.lax.fori_loop(0, self.n_sub_steps, body, (d, jnp.int32(0)))
        return _kinematics(m, d), bits

    def _warp_step(self, d):
        """One mj_step of JAX data `d` in MuJoCo Warp. mj_step reads only the physics state (time, qpos, qvel, act,
        ctrl, the solver's warm start; no mocap bodies or applied forces in these tasks), so the step starts from
        the Warp template with that state written in and hands the same fields back. Warp's per-world fields must
        not gain a batch axis they do not have, so nothing else of its data is carried."""
        from mujoco import mjx

        w = self.warp_template.replace(time=d.time, qpos=d.qpos, qvel=d.qvel, act=d.act,
                                       qacc_warmstart=d.qacc_warmstart, ctrl=d.ctrl)
        w = mjx.step(self.warp_model, w)
        bits = jnp.asarray(w._impl.overflow, jnp.int32).reshape(()) & DROPPED_OVERFLOWS
        return d.replace(time=w.time, qpos=w.qpos, qvel=w.qvel, act=w.act, qacc_warmstart=w.qacc_warmstart), bits

    def step(self, state: EnvState, action) -> tuple[EnvState, jax.Array, jax.Array]:
        """One agent step: `action_repeat` environment steps (stopping at the time limit), rewards summed.
        Returns (state, reward, done); done = the 1,000-step time limit (no early termination in these tasks)."""
        action = jnp.clip(action, -1.0, 1.0)
        m = self.world_model(state.task_state)

        def body(carry, _):
            d, t, total, overflow = carry
            live = t < self.episode_env_steps
            d_new, bits = self.control_step(d, action, m)
            d = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), d_new, d)
            total = total + jnp.where(live, self.taskdef.reward(self, d_new), 0.0)
            return (d, t + live.astype(jnp.int32), total, overflow | jnp.where(live, bits, 0)), None

        carry = (state.data, state.t, jnp.zeros((), jnp.float32), state.overflow)
        (d, t, reward, overflow), _ = jax.lax.scan(body, carry, None, length=self.action_repeat)
        return (state.replace(data=d, t=t, overflow=overflow, bg_frame=self.advance_bg_frame(state.bg_frame)),
                reward, t >= self.episode_env_steps)

    def auto_reset(self, state: EnvState, done, key) -> EnvState:
        """`state` where not done, else a fresh episode drawn with `key` (its video frame counter goes on from
        `state`'s, one frame further, not rewound)."""
        fresh = self.reset(key, state.bg_frame)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, state)
