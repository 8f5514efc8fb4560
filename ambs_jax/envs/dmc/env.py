"""DeepMind Control Suite pixel environments (host-side numpy code).

`DMCEnv` wraps a `dm_control.suite` task into the pixel-based interface used by
the AMBS agent:

* observations are ``(image_size, image_size, 3 * frame_stack)`` uint8 arrays,
  channels last, the oldest frame first (``obs[..., -3:]`` is the newest frame);
* actions from the agent are always in ``[-1, 1]`` and are mapped affinely onto
  the task's action bounds;
* each agent step repeats the action ``action_repeat`` times and sums rewards.

Frames are rendered with ``mujoco.Renderer`` (one per env and image size),
which gives the same pixels as ``physics.render`` but is about 3x faster.

Rendering needs an OpenGL backend chosen *before* ``mujoco`` / ``dm_control``
are imported (both read ``MUJOCO_GL`` at import time). `ensure_gl_backend` does
that, and this module imports ``mujoco`` and ``dm_control`` lazily, after it.
"""
from __future__ import annotations

import math

import numpy as np

from ambs_jax.envs.framestack import pushed, repeated
from ambs_jax.envs.dmc.gl import renderer_error
from ambs_jax.envs.tasks import ACTION_REPEAT, DEFAULT_ACTION_REPEAT, SUITE_EPISODE_SIM_STEPS, split_task_name, suite_module


# Domains rendered from camera 2 instead of camera 0 (PlaNet / DrQ convention).
_CAMERA_2_DOMAINS = ("quadruped",)

# Bounds larger than this (or non-finite) are treated as "unbounded" in
# `map_action_to_bounds` (e.g. lqr uses +-1e10).
_UNBOUNDED = 1e6


# --------------------------------------------------------------------------
# Actions
# --------------------------------------------------------------------------


def map_action_to_bounds(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map an agent action in [-1, 1] affinely onto [low, high] and clip.

    Dimensions whose bounds are non-finite or huge (> 1e6 in magnitude, e.g. lqr)
    are treated as unbounded: the action is passed through (clipped to [-1, 1]).
    """
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    low = np.broadcast_to(np.asarray(low, dtype=np.float64), a.shape)
    high = np.broadcast_to(np.asarray(high, dtype=np.float64), a.shape)
    bounded = np.isfinite(low) & np.isfinite(high) & (np.abs(low) < _UNBOUNDED) & (np.abs(high) < _UNBOUNDED)
    lo = np.where(bounded, low, -1.0)
    hi = np.where(bounded, high, 1.0)
    out = lo + (a + 1.0) * 0.5 * (hi - lo)
    return np.clip(out, lo, hi)


# --------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------


class DMCEnv:
    """A dm_control suite task with pixel observations, action repeat and frame stack.

    Args:
      task: ``"<domain>_<task>"``, e.g. ``"cheetah_run"``, ``"ball_in_cup_catch"``.
      seed: seeds the task (``task_kwargs={"random": seed}``).
      action_repeat: defaults to ``ACTION_REPEAT[task]`` or ``DEFAULT_ACTION_REPEAT``.
      image_size: rendered frames are ``image_size x image_size`` RGB.
      frame_stack: number of stacked frames (channels last, oldest first).
      camera_id: defaults to 0 (2 for quadruped domains, as PlaNet/DrQ do).
      background: ``None`` (clean frames) or a background from
        `ambs_jax.envs.dmc.backgrounds.make_background`: ``"video"`` mode recolours
        the model and composites every rendered frame (B-dominant pixels
        replaced), ``"davis"`` mode plays the video in the skybox texture.  The
        background advances one frame per agent step (and per reset).

    ``done`` is the suite's time limit (``time_step.last()``): 1000 simulator
    steps, i.e. ``ceil(1000 / action_repeat)`` agent steps.  After ``done`` call
    `reset` before stepping again.
    """

    def __init__(
        self,
        task: str,
        seed: int,
        action_repeat: int | None = None,
        image_size: int = 84,
        frame_stack: int = 3,
        camera_id: int | None = None,
        background=None,
    ):
        if frame_stack < 1:
            raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
        if image_size < 1:
            raise ValueError(f"image_size must be >= 1, got {image_size}")
        self.task = task
        self.domain, self.task_name = split_task_name(task)  # also ensures the GL backend
        suite = suite_module()

        self.seed = int(seed)
        self.action_repeat = int(action_repeat if action_repeat is not None else ACTION_REPEAT.get(task, DEFAULT_ACTION_REPEAT))
        if self.action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {self.action_repeat}")
        self.image_size = int(image_size)
        self.frame_stack = int(frame_stack)
        if camera_id is None:
            camera_id = 2 if self.domain in _CAMERA_2_DOMAINS else 0
        self.camera_id = int(camera_id)

        self.background = background
        if background is None:
            self._env = suite.load(self.domain, self.task_name, task_kwargs={"random": self.seed})
        else:
            self._env = background.load_env(self.domain, self.task_name, task_kwargs={"random": self.seed})
            background.attach(self._env.physics.model.ptr, self.domain)
        spec = self._env.action_spec()
        self.action_dim = int(np.prod(spec.shape))
        self._action_shape = tuple(spec.shape)
        self._action_low = np.broadcast_to(np.asarray(spec.minimum, np.float64), spec.shape).reshape(-1)
        self._action_high = np.broadcast_to(np.asarray(spec.maximum, np.float64), spec.shape).reshape(-1)
        self._action_dtype = spec.dtype

        step_limit = getattr(self._env, "_step_limit", SUITE_EPISODE_SIM_STEPS)
        self._own_time_limit = not math.isfinite(step_limit)
        sim_steps = SUITE_EPISODE_SIM_STEPS if self._own_time_limit else int(round(step_limit))
        self.max_episode_agent_steps = int(math.ceil(sim_steps / self.action_repeat))

        self.frame_shape = (self.image_size, self.image_size, 3)
        self.observation_shape = (self.image_size, self.image_size, 3 * self.frame_stack)
        self._stack = np.zeros(self.observation_shape, dtype=np.uint8)
        self._renderers: dict[int, tuple] = {}  # size -> (MjModel, mujoco.Renderer)
        self._agent_steps = 0
        self._needs_reset = True

    # -- rendering ----------------------------------------------------------

    @property
    def physics(self):
        return self._env.physics

    def _renderer(self, size: int):
        model = self._env.physics.model.ptr
        entry = self._renderers.get(size)
        if entry is None or entry[0] is not model:  # (re)create if the physics was rebuilt
            import mujoco  # noqa: PLC0415  (lazy: after the GL backend is set)

            if entry is not None:
                entry[1].close()
            try:
                entry = (model, mujoco.Renderer(model, size, size))
            except Exception as e:  # noqa: BLE001  PyOpenGL's errors (NullFunctionError, ...) share no base class
                if not (isinstance(e, (ImportError, RuntimeError)) or type(e).__module__.startswith("OpenGL")):
                    raise  # e.g. a ValueError: a size above the model's offscreen buffer, not a GL problem
                raise renderer_error(e) from e
            self._renderers[size] = entry
        return entry[1]

    def render(self, size: int = 84) -> np.ndarray:
        """Current frame as a ``(size, size, 3)`` uint8 array (camera `camera_id`)."""
        r = self._renderer(int(size))
        r.update_scene(self._env.physics.data.ptr, camera=self.camera_id)
        if self.background is None:
            return r.render()
        return self.background.composite(r.render())

    def _sync_background(self) -> None:
        """Push the background's current frame to the model / existing renderers."""
        model = self._env.physics.model.ptr
        renderers = [r for m, r in self._renderers.values() if m is model]
        self.background.sync(model, renderers)

    # -- dm_env-like API ----------------------------------------------------

    def reset(self) -> np.ndarray:
        self._env.reset()
        self._agent_steps = 0
        self._needs_reset = False
        if self.background is not None:
            self.background.reset()
            self._sync_background()
        frame = self.render(self.image_size)
        self._stack = repeated(frame, self.frame_stack)
        return self._stack

    def _validate_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,) and a.shape != self._action_shape:
            raise ValueError(
                f"{self.task}: action must have shape ({self.action_dim},), got {a.shape}"
            )
        a = a.reshape(-1)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.task}: action contains non-finite values: {a}")
        return a

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        if self._needs_reset:
            raise RuntimeError(f"{self.task}: call reset() before step() (at start or after done)")
        a = self._validate_action(action)
        env_action = map_action_to_bounds(a, self._action_low, self._action_high)
        env_action = env_action.reshape(self._action_shape).astype(self._action_dtype, copy=False)

        reward = 0.0
        done = False
        for _ in range(self.action_repeat):
            ts = self._env.step(env_action)
            reward += float(ts.reward) if ts.reward is not None else 0.0
            if ts.last():
                done = True
                break
        self._agent_steps += 1
        if self._own_time_limit and self._agent_steps >= self.max_episode_agent_steps:
            done = True
        if done:
            self._needs_reset = True

        if self.background is not None:
            self.background.step()
            self._sync_background()
        frame = self.render(self.image_size)
        self._stack = pushed(self._stack, frame)  # a fresh array: the returned obs is never mutated later
        return self._stack, reward, done

    def get_rng_state(self) -> list:
        """JSON-ready state of the task's random generator (drives every reset) and of the background's
        playback, for exact resume."""
        name, keys, pos, has_gauss, gauss = self._env.task.random.get_state()
        out = {"task": [name, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(gauss)]}
        if self.background is not None:
            out["background"] = self.background.state_dict()
        return out

    def set_rng_state(self, state: dict) -> None:
        name, keys, pos, has_gauss, gauss = state["task"]
        self._env.task.random.set_state((name, np.asarray(keys, np.uint32), pos, has_gauss, gauss))
        if self.background is not None and "background" in state:
            self.background.load_state_dict(state["background"])

    def close(self) -> None:
        for _, r in self._renderers.values():
            try:
                r.close()
            except Exception:  # noqa: BLE001  best effort at shutdown
                pass
        self._renderers.clear()
        try:
            self._env.close()
        except Exception:  # noqa: BLE001
            pass

    def __repr__(self) -> str:
        return (
            f"DMCEnv(task={self.task!r}, seed={self.seed}, action_repeat={self.action_repeat}, "
            f"image_size={self.image_size}, frame_stack={self.frame_stack}, camera_id={self.camera_id}"
            + (f", background={self.background!r})" if self.background is not None else ")")
        )
