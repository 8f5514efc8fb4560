"""Random-shift augmentation (DrQ): replicate-pad by `pad`, then an independent random crop per sample.

All functions are pure and jittable and work on uint8 batches (B, H, W, C), channels last.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def replicate_pad(obs, pad: int):
    """(B, H, W, C) -> (B, H + 2 pad, W + 2 pad, C), edges repeated ("replicate")."""
    return jnp.pad(obs, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")


def crop(padded, offsets, size: tuple[int, int]):
    """Crop `size` = (H, W) windows from padded (B, H', W', C) at integer offsets (B, 2) = (dy, dx)."""
    h, w = size
    c = padded.shape[-1]

    def one(img, off):
        return jax.lax.dynamic_slice(img, (off[0], off[1], 0), (h, w, c))

    return jax.vmap(one)(padded, offsets)


def random_offsets(key, batch: int, pad: int):
    """Integer crop offsets (B, 2), each uniform in [0, 2 pad]."""
    return jax.random.randint(key, (batch, 2), 0, 2 * pad + 1, dtype=jnp.int32)


def shift_crop(obs, offsets, pad: int):
    """Several shifted views of one batch in ONE gather, no padded copy: obs (B, H, W, C), offsets (V, B, 2) ->
    (V, B, H, W, C), view v exactly `crop(replicate_pad(obs, pad), offsets[v], (H, W))` (a replicate-padded
    pixel is the clamped source pixel: out[y, x] = obs[clip(y + dy - pad), clip(x + dx - pad)])."""
    b, h, w, _ = obs.shape
    ys = jnp.clip(jnp.arange(h) + offsets[..., 0:1] - pad, 0, h - 1)  # (V, B, H)
    xs = jnp.clip(jnp.arange(w) + offsets[..., 1:2] - pad, 0, w - 1)  # (V, B, W)
    return obs[jnp.arange(b)[None, :, None, None], ys[..., :, None], xs[..., None, :]]


def random_shift(key, obs, pad: int = 4):
    """Replicate-pad `obs` (B, H, W, C) by `pad` and crop back to (H, W) at a random offset per sample.

    pad == 0 is the identity (no augmentation). dtype is preserved (uint8 in, uint8 out).
    """
    if pad == 0:
        return obs
    return shift_crop(obs, random_offsets(key, obs.shape[0], pad)[None], pad)[0]


def random_shifts(keys, obs, pad: int = 4):
    """`random_shift(keys[v], obs, pad)` for each key, stacked (V, B, H, W, C): one gather for all V views."""
    if pad == 0:
        return jnp.stack([obs] * len(keys))
    return shift_crop(obs, jnp.stack([random_offsets(k, obs.shape[0], pad) for k in keys]), pad)
