"""ambs_jax.random_frames.uniform_bytes: the synthetic frames of the benchmarks and of the drq_pses tests."""
import chex
import jax
import jax.numpy as jnp
import numpy as np

from ambs_jax.random_frames import uniform_bytes


def test_bytes_are_the_words_bytes_with_the_shape_asked_for():
    key = jax.random.PRNGKey(3)
    for shape in [(2, 84, 84, 9), (3, 5, 7), (1,), ()]:
        x = uniform_bytes(key, shape)
        chex.assert_shape(x, shape)
        chex.assert_type(x, jnp.uint8)
        n = int(np.prod(shape))
        words = np.asarray(jax.random.bits(key, (-(-n // 4),), jnp.uint32))
        # the words' bytes in this host's (and the CPU backend's) byte order, cut to n
        np.testing.assert_array_equal(np.asarray(x).reshape(-1), words.view(np.uint8)[:n])


def test_bytes_are_uniform_and_keys_give_other_bytes():
    x = np.asarray(uniform_bytes(jax.random.PRNGKey(0), (1 << 20,)))
    counts = np.bincount(x, minlength=256)
    expected = x.size / 256
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    assert chi2 < 255 + 6 * np.sqrt(2 * 255), chi2  # 255 degrees of freedom: mean 255, sd ~22.6
    assert abs(x.mean() - 127.5) < 0.5
    y = np.asarray(uniform_bytes(jax.random.PRNGKey(1), (1 << 20,)))
    assert np.mean(x == y) < 0.01  # independent keys: ~1/256 agree by chance
    np.testing.assert_array_equal(x, np.asarray(uniform_bytes(jax.random.PRNGKey(0), (1 << 20,))))
