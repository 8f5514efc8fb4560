"""A tiny pixel environment for fast, rendering-free tests.

Same interface as `DMCEnv` (plus ``frame_shape``).  A hidden 4-d state ``x`` in
``[-1, 1]^4`` follows damped, slowly rotating linear dynamics driven by the
action; each frame is a deterministic image of the state: a Gaussian blob whose
position encodes ``x[0:2]``, whose colour encodes ``x[2]`` and whose size
encodes ``x[3]``, over a fixed background gradient.

The reward of one simulator step is in ``[0, 1]``:
``exp(-4 |x[0:2] - target|^2) * (1 - 0.5 * mean(a^2))``, so it depends on state
and action and a policy that drives the blob to the target earns more.  Rewards
are summed over the action repeat; ``done`` comes after ``episode_agent_steps``
agent steps.

The dynamics matrices are fixed (identical for every seed); the seed drives the
initial state and the small process noise through a numpy Generator.
"""

from __future__ import annotations

import math

import numpy as np

from ambs_jax.envs.framestack import pushed, repeated

__all__ = ["SyntheticEnv", "SYNTHETIC_TASKS"]

# name -> default episode length in agent steps
SYNTHETIC_TASKS = {"synthetic": 50, "synthetic_short": 10}

_STATE_DIM = 4
_TARGET = (0.5, -0.5)
_NOISE_STD = 0.01


def _rotation_block(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


class SyntheticEnv:
    """See the module docstring.

    ``episode_agent_steps=None`` means 50 for ``"synthetic"`` and 10 for
    ``"synthetic_short"``; a name ``"synthetic_<N>"`` means N.
    """

    def __init__(
        self,
        task: str = "synthetic",
        seed: int = 0,
        action_repeat: int | None = None,
        image_size: int = 84,
        frame_stack: int = 3,
        action_dim: int = 6,
        episode_agent_steps: int | None = None,
    ):
        if not task.startswith("synthetic"):
            raise ValueError(f"SyntheticEnv task names start with 'synthetic', got {task!r}")
        if episode_agent_steps is None:
            if task in SYNTHETIC_TASKS:
                episode_agent_steps = SYNTHETIC_TASKS[task]
            elif task.startswith("synthetic_") and task[len("synthetic_"):].isdigit():
                episode_agent_steps = int(task[len("synthetic_"):])
            else:
                episode_agent_steps = SYNTHETIC_TASKS["synthetic"]
        if episode_agent_steps < 1 or frame_stack < 1 or image_size < 4 or action_dim < 1:
            raise ValueError("episode_agent_steps, frame_stack, action_dim must be >= 1 and image_size >= 4")

        self.task = task
        self.seed = int(seed)
        self.action_repeat = int(action_repeat if action_repeat is not None else 2)
        if self.action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {self.action_repeat}")
        self.image_size = int(image_size)
        self.frame_stack = int(frame_stack)
        self.action_dim = int(action_dim)
        self.max_episode_agent_steps = int(episode_agent_steps)
        self.camera_id = 0
        self.frame_shape = (self.image_size, self.image_size, 3)
        self.observation_shape = (self.image_size, self.image_size, 3 * self.frame_stack)

        # Fixed dynamics (same for every seed): x' = A x + B a + noise, clipped.
        a_mat = np.zeros((_STATE_DIM, _STATE_DIM))
        a_mat[0:2, 0:2] = 0.97 * _rotation_block(0.05)
        a_mat[2:4, 2:4] = 0.95 * _rotation_block(0.1)
        self._A = a_mat
        b_rng = np.random.default_rng(12345)
        self._B = 0.15 * b_rng.standard_normal((_STATE_DIM, self.action_dim)) / np.sqrt(self.action_dim)

        self._rng = np.random.default_rng(self.seed)
        self._x = np.zeros(_STATE_DIM)
        self._stack = np.zeros(self.observation_shape, dtype=np.uint8)
        self._grids: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._agent_steps = 0
        self._needs_reset = True

    # -- rendering ----------------------------------------------------------

    def _grid(self, size: int):
        g = self._grids.get(size)
        if g is None:
            coords = np.arange(size, dtype=np.float32)
            ramp = np.linspace(20.0, 60.0, size, dtype=np.float32)
            # planar (3, size, size) background: broadcasting over the leading axis is fast
            background = np.stack(
                [
                    np.broadcast_to(ramp[:, None], (size, size)),
                    np.broadcast_to(ramp[None, :], (size, size)),
                    np.full((size, size), 30.0, np.float32),
                ]
            ).astype(np.float32)
            g = (coords, background)
            self._grids[size] = g
        return g

    def _frame(self, size: int) -> np.ndarray:
        coords, background = self._grid(size)
        x = self._x
        cy = (0.5 + 0.35 * float(x[0])) * (size - 1)
        cx = (0.5 + 0.35 * float(x[1])) * (size - 1)
        sigma = size * (0.08 + 0.03 * float(x[3]))
        gy = np.exp(-0.5 * ((coords - cy) / sigma) ** 2)
        gx = np.exp(-0.5 * ((coords - cx) / sigma) ** 2)
        mask = gy[:, None] * gx[None, :]  # separable Gaussian blob, (size, size)
        c = float(x[2])
        colour = np.array([120.0 + 120.0 * c, 190.0 - 60.0 * c, 120.0 - 100.0 * c], dtype=np.float32)
        img = background + mask[None] * (colour[:, None, None] - background)  # (3, size, size)
        # (size, size, 3) view of a planar buffer (not C-contiguous; cheap to cast)
        return img.transpose(1, 2, 0).astype(np.uint8)

    def render(self, size: int = 84) -> np.ndarray:
        """Current frame as a C-contiguous ``(size, size, 3)`` uint8 array."""
        return np.ascontiguousarray(self._frame(int(size)))

    # -- dm_env-like API ----------------------------------------------------

    def reset(self) -> np.ndarray:
        self._x = self._rng.uniform(-0.8, 0.8, size=_STATE_DIM)
        self._agent_steps = 0
        self._needs_reset = False
        frame = self._frame(self.image_size)
        self._stack = repeated(frame, self.frame_stack)
        return self._stack

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        if self._needs_reset:
            raise RuntimeError(f"{self.task}: call reset() before step() (at start or after done)")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"{self.task}: action must have shape ({self.action_dim},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.task}: action contains non-finite values: {a}")
        a = np.minimum(np.maximum(a, -1.0), 1.0)
        action_factor = 1.0 - 0.5 * float(a @ a) / self.action_dim
        drive = self._B @ a + self._rng.standard_normal((self.action_repeat, _STATE_DIM)) * _NOISE_STD

        reward = 0.0
        x = self._x
        for i in range(self.action_repeat):
            x = np.minimum(np.maximum(self._A @ x + drive[i], -1.0), 1.0)
            d0 = float(x[0]) - _TARGET[0]
            d1 = float(x[1]) - _TARGET[1]
            reward += math.exp(-4.0 * (d0 * d0 + d1 * d1)) * action_factor
        self._x = x

        self._agent_steps += 1
        done = self._agent_steps >= self.max_episode_agent_steps
        if done:
            self._needs_reset = True
        frame = self._frame(self.image_size)
        self._stack = pushed(self._stack, frame)  # a fresh array: the returned obs is never mutated later
        return self._stack, reward, done

    def get_rng_state(self) -> dict:
        """JSON-ready state of the generator that drives resets and noise, for exact resume."""
        return self._rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state

    def close(self) -> None:
        pass

    def __repr__(self) -> str:
        return (
            f"SyntheticEnv(task={self.task!r}, seed={self.seed}, action_repeat={self.action_repeat}, "
            f"image_size={self.image_size}, frame_stack={self.frame_stack}, action_dim={self.action_dim}, "
            f"episode_agent_steps={self.max_episode_agent_steps})"
        )
