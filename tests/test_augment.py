import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ambs_jax import augment


def np_random_shift(obs, offsets, pad):
    padded = np.pad(obs, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    h, w = obs.shape[1:3]
    return np.stack([padded[b, dy:dy + h, dx:dx + w] for b, (dy, dx) in enumerate(offsets)])


@pytest.mark.parametrize("b", [1, 128])
def test_crop_matches_numpy_for_given_offsets(b):
    rng = np.random.default_rng(b)
    obs = rng.integers(0, 256, (b, 84, 84, 9), dtype=np.uint8)
    offsets = rng.integers(0, 9, (b, 2))
    out = augment.crop(augment.replicate_pad(jnp.asarray(obs), 4), jnp.asarray(offsets, jnp.int32), (84, 84))
    chex.assert_shape(out, (b, 84, 84, 9))
    chex.assert_type(out, jnp.uint8)
    np.testing.assert_array_equal(out, np_random_shift(obs, offsets, 4))


def test_random_shift_shapes_dtype_and_independent_offsets():
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (64, 84, 84, 9), dtype=np.uint8))
    out = jax.jit(augment.random_shift, static_argnums=2)(jax.random.PRNGKey(0), obs, 4)
    chex.assert_shape(out, obs.shape)
    chex.assert_type(out, jnp.uint8)
    offs = np.asarray(augment.random_offsets(jax.random.PRNGKey(0), 64, 4))
    assert offs.min() >= 0 and offs.max() <= 8
    assert len({tuple(o) for o in offs}) > 10  # per-sample offsets, not one for the batch
    assert not np.array_equal(out, obs)


def test_pad_zero_is_identity():
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 84, 84, 9), dtype=np.uint8))
    assert augment.random_shift(jax.random.PRNGKey(0), obs, 0) is obs


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.integers(1, 4))
def test_every_output_pixel_comes_from_the_padded_input(seed, pad, b):
    """Property: each crop is an exact window of the padded image at an in-bounds offset."""
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 256, (b, 12, 10, 3), dtype=np.uint8)
    out = np.asarray(augment.random_shift(jax.random.PRNGKey(seed), jnp.asarray(obs), pad))
    padded = np.pad(obs, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    for i in range(b):
        hits = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
                if np.array_equal(padded[i, dy:dy + 12, dx:dx + 10], out[i])]
        assert hits, "crop is not a window of the padded input within bounds"


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.integers(1, 3))
def test_one_gather_gives_the_pixels_of_pad_then_crop(seed, pad, views):
    """shift_crop (the update's augmentation: one gather, no padded copy) equals NumPy's
    pad-then-crop of each view, offsets at the extremes 0 and 2 pad included."""
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 256, (5, 11, 9, 3), dtype=np.uint8)
    offsets = rng.integers(0, 2 * pad + 1, (views, 5, 2))
    offsets[0, 0], offsets[-1, -1] = (0, 0), (2 * pad, 2 * pad)
    out = augment.shift_crop(jnp.asarray(obs), jnp.asarray(offsets, jnp.int32), pad)
    chex.assert_shape(out, (views, 5, 11, 9, 3))
    chex.assert_type(out, jnp.uint8)
    for v in range(views):
        np.testing.assert_array_equal(out[v], np_random_shift(obs, offsets[v], pad))


def test_random_shifts_are_the_random_shifts_of_each_key():
    """The learner's four views: random_shifts(keys) is random_shift(key) per key, stacked (same offsets)."""
    obs = jnp.asarray(np.random.default_rng(1).integers(0, 256, (16, 84, 84, 9), dtype=np.uint8))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    out = jax.jit(augment.random_shifts, static_argnums=2)(keys, obs, 4)
    chex.assert_shape(out, (2, 16, 84, 84, 9))
    for v in range(2):
        np.testing.assert_array_equal(out[v], augment.crop(augment.replicate_pad(obs, 4),
                                                           augment.random_offsets(keys[v], 16, 4), (84, 84)))
    np.testing.assert_array_equal(augment.random_shifts(keys, obs, 0), jnp.stack([obs, obs]))
