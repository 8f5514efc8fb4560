"""Channels-last frame stacks shared by the environments (oldest frame first; obs[..., -3:] is the newest)."""
from __future__ import annotations

import numpy as np


def repeated(frame: np.ndarray, k: int) -> np.ndarray:
    """The stack at reset: `frame` (H, W, 3) repeated k times -> (H, W, 3k)."""
    return np.concatenate([frame] * k, axis=-1)


def pushed(stack: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """A NEW stack with the oldest frame dropped and `frame` appended (the old one is never mutated)."""
    out = np.empty_like(stack)
    out[..., :-3] = stack[..., 3:]
    out[..., -3:] = frame
    return out
