"""The device replay against a naive NumPy buffer that stores whole stacks (random episode lengths, wrap-around)."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ambs_jax import replay

H = W = 6
K = 3


class NaiveBuffer:
    """Stores (obs stack, action, reward, next stack) per transition, as the released code does."""

    def __init__(self, capacity):
        self.capacity = capacity
        self.items = []

    def start(self, frame):
        self.stack = [frame] * K

    def add(self, action, reward, frame):
        obs = np.concatenate(self.stack, -1)
        self.stack = self.stack[1:] + [frame]
        self.items.append((obs, action, reward, np.concatenate(self.stack, -1)))
        self.items = self.items[-self.capacity:]


def fill(capacity, lengths, seed=0, min_len=None):
    rng = np.random.default_rng(seed)
    buf = replay.init(capacity, (H, W, 3), 2, min(lengths) if min_len is None else min_len, frame_stack=K)
    ref = NaiveBuffer(capacity)
    for ep, n in enumerate(lengths):
        f0 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        buf = replay.start_episode(buf, jnp.asarray(f0))
        ref.start(f0)
        for t in range(n):
            a = rng.uniform(-1, 1, 2).astype(np.float32)
            r = np.float32(rng.uniform())
            f = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            buf = replay.add(buf, jnp.asarray(a), r, jnp.asarray(f))
            ref.add(a, r, f)
    return buf, ref


def check_all(buf, ref):
    lo, hi = (int(x) for x in replay.sample_range(buf))
    n = int(buf.count)
    assert hi == n
    idx = np.arange(lo, hi)
    batch = replay.gather(buf, jnp.asarray(idx, jnp.int32))
    chex.assert_shape([batch.obs, batch.next_obs], (len(idx), H, W, 3 * K))
    chex.assert_type([batch.obs, batch.next_obs], jnp.uint8)
    # ref.items[-m] is absolute transition n - m
    for row, g in enumerate(idx):
        obs, a, r, nxt = ref.items[len(ref.items) - (n - g)]
        np.testing.assert_array_equal(batch.obs[row], obs)
        np.testing.assert_array_equal(batch.next_obs[row], nxt)
        np.testing.assert_array_equal(batch.action[row], a)
        assert float(batch.reward[row]) == float(r)
    return lo, hi


def test_matches_naive_buffer_without_wrap():
    buf, ref = fill(100, [7, 4, 9, 5])
    lo, hi = check_all(buf, ref)
    assert (lo, hi) == (0, 25)  # every transition is valid, episode starts included


def test_matches_naive_buffer_with_wrap_around():
    buf, ref = fill(20, [7, 4, 9, 5, 8, 6], min_len=4)
    lo, hi = check_all(buf, ref)
    assert hi == 39 and lo == 39 - 20 + K  # the K oldest slots (frames overwritten) are excluded


# capacities from a few sizes: every new buffer shape compiles `add` again (~2 s each on CPU); the episode
# lengths and the seed stay free
@settings(max_examples=15, deadline=None)
@given(st.sampled_from([8, 13, 21, 40]), st.lists(st.integers(3, 12), min_size=1, max_size=8), st.integers(0, 1000))
def test_property_random_episodes(capacity, lengths, seed):
    buf, ref = fill(capacity, lengths, seed, min_len=3)
    check_all(buf, ref)


def test_sample_is_uniform_over_valid_range_and_jittable():
    buf, _ = fill(30, [10, 10, 10, 10], min_len=10)
    lo, hi = (int(x) for x in replay.sample_range(buf))
    b = replay.sample_jit(buf, jax.random.PRNGKey(0), batch_size=512)
    chex.assert_shape(b.obs, (512, H, W, 9))
    # rewards identify the slot: all sampled rewards are stored rewards of valid slots
    valid = set(np.asarray(replay.gather(buf, jnp.arange(lo, hi, dtype=jnp.int32)).reward).tolist())
    assert set(np.asarray(b.reward).tolist()) <= valid
    assert len(set(np.asarray(b.reward).tolist())) > 0.8 * (hi - lo)


def test_nbytes_and_memory_error_names_a_capacity():
    assert replay.nbytes(1_000_000, (84, 84, 3), 6, 250) / 1e9 == pytest.approx(21.2 + 0.04, abs=0.1)
    with pytest.raises(MemoryError, match=r"capacity of at most [\d,]+"):
        replay.init(10**9, (84, 84, 3), 6, 250)
    with pytest.raises(ValueError, match="too small"):
        replay.init(2, (84, 84, 3), 6, 250)


def test_insert_donates_the_buffer():
    buf, _ = fill(10, [3])
    frames = buf.frames
    buf2 = replay.add(buf, jnp.zeros(2), 0.0, jnp.zeros((H, W, 3), jnp.uint8))
    assert int(buf2.count) == 4
    assert frames.is_deleted()  # updated in place on the device, no copy of the ring


def fill_worlds(capacity, lengths, worlds, seed=0):
    """`worlds` streams inserted together (stride): S naive buffers, one per world, as the reference."""
    rng = np.random.default_rng(seed)
    buf = replay.init(capacity, (H, W, 3), 2, min(lengths), frame_stack=K, stride=worlds)
    refs = [NaiveBuffer(capacity) for _ in range(worlds)]
    for n in lengths:
        f0 = rng.integers(0, 256, (worlds, H, W, 3), dtype=np.uint8)
        buf = replay.start_episode(buf, jnp.asarray(f0))
        for w, ref in enumerate(refs):
            ref.start(f0[w])
        for t in range(n):
            a = rng.uniform(-1, 1, (worlds, 2)).astype(np.float32)
            r = rng.uniform(size=worlds).astype(np.float32)
            f = rng.integers(0, 256, (worlds, H, W, 3), dtype=np.uint8)
            buf = replay.add(buf, jnp.asarray(a), jnp.asarray(r), jnp.asarray(f))
            for w, ref in enumerate(refs):
                ref.add(a[w], r[w], f[w])
    return buf, refs


@pytest.mark.parametrize("capacity", [200, 30])  # without and with wrap-around
def test_several_worlds_are_separate_streams(capacity):
    worlds, lengths = 3, [7, 5, 9]
    buf, refs = fill_worlds(capacity, lengths, worlds)
    assert buf.stride == worlds and int(buf.count) == worlds * sum(lengths) and int(buf.episodes) == worlds * 3
    lo, hi = (int(x) for x in replay.sample_range(buf))
    assert hi == int(buf.count) and lo == (0 if capacity == 200 else hi - capacity + K * worlds)
    batch = replay.gather(buf, jnp.arange(lo, hi, dtype=jnp.int32))
    chex.assert_shape([batch.obs, batch.next_obs], (hi - lo, H, W, 3 * K))
    for row, g in enumerate(range(lo, hi)):
        w, step = g % worlds, g // worlds  # world w's transition number `step` (episodes start together)
        obs, a, r, nxt = refs[w].items[len(refs[w].items) - (hi // worlds - step)]
        np.testing.assert_array_equal(batch.obs[row], obs)
        np.testing.assert_array_equal(batch.next_obs[row], nxt)
        np.testing.assert_array_equal(batch.action[row], a)
        assert float(batch.reward[row]) == float(r)
    with pytest.raises(ValueError, match="for 3 worlds"):
        replay.init(14, (H, W, 3), 2, 5, frame_stack=K, stride=3)
