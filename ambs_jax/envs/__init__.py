"""Environments, by backend: `envs.dmc` (dm-control physics + OpenGL rendering, host-side; the background
modes), `envs.mjx` (MJX / MuJoCo Warp physics + Warp ray tracing on the device), `envs.synthetic` (a rendering-free
test task); shared: `envs.tasks` (the task table), `envs.pool` (seeds' envs behind one interface),
`envs.framestack`.

Importing this package does not import ``mujoco`` or ``dm_control``: they are
imported lazily after `ensure_gl_backend` has chosen ``MUJOCO_GL``.
"""

from __future__ import annotations

from ambs_jax.envs.dmc.env import DMCEnv
from ambs_jax.envs.dmc.gl import GLBackendError, ensure_gl_backend
from ambs_jax.envs.tasks import ACTION_REPEAT, DEFAULT_ACTION_REPEAT, UnknownTaskError, valid_tasks
from ambs_jax.envs.synthetic import SyntheticEnv

__all__ = [
    "make_env",
    "DMCEnv",
    "SyntheticEnv",
    "ACTION_REPEAT",
    "DEFAULT_ACTION_REPEAT",
    "valid_tasks",
    "ensure_gl_backend",
    "GLBackendError",
    "UnknownTaskError",
]


def make_env(task: str, seed: int, action_repeat: int | None = None, background=None, **kw):
    """`SyntheticEnv` for names starting with ``"synthetic"``, else `DMCEnv`.

    Extra keyword arguments (``image_size``, ``frame_stack``, ``camera_id`` for
    DMC; ``image_size``, ``frame_stack``, ``action_dim``, ``episode_agent_steps``
    for synthetic) are passed on.  ``background`` (DMC only): ``None`` or an
    object from `ambs_jax.envs.dmc.backgrounds.make_background`.
    """
    if task.startswith("synthetic"):
        if background is not None:
            raise ValueError(f"background distractions need a dm-control task, not {task!r}")
        return SyntheticEnv(task=task, seed=seed, action_repeat=action_repeat, **kw)
    return DMCEnv(task, seed, action_repeat=action_repeat, background=background, **kw)
