"""Uniform random uint8 frames, for the benchmarks' synthetic batches and the tests' stand-in data.

`jax.random.bits(key, shape, jnp.uint8)` compiles for ~33 s on a 2-core CPU at one small batch of 84 x 84 x 9
frames (jax 0.10.2; `jax.random.randint(..., 0, 256)` as long), against ~1 s for the same number of bytes drawn as
uint32 words: so the frames are drawn as words and reinterpreted as bytes (bitcast: each word's four bytes, in the
backend's byte order). Every byte is uniform on 0..255 and independent, as the words' bits are.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def uniform_bytes(key, shape: tuple) -> jax.Array:
    """uint8 array of `shape`, every element uniform on 0..255, from `key` (jax.random's threefry words)."""
    shape = tuple(int(d) for d in shape)
    n = math.prod(shape)
    words = jax.random.bits(key, (-(-n // 4),), jnp.uint32)
    return jax.lax.bitcast_convert_type(words, jnp.uint8).reshape(-1)[:n].reshape(shape)
