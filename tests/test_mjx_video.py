"""Natural video (``--background video``, DBC's mask) on the mjx backend (issue 77, point 1): the device-side
compositing against the dm-control backend's NumPy masking, bit for bit; the per-world frame counter (random
start, one on per agent step and per reset, wrapping, never rewound); the recoloured model."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax.envs.mjx import env as mjx_env
from ambs_jax.envs.dmc.backgrounds import Clip, NaturalVideoBackground, composite_mask
from ambs_jax.envs.mjx.render import background_frames, composite_video, device_clip, video_observation


def _tie_frames(rng, n=4, size=84):
    """Random uint8 frames in which a third of the pixels tie B with G or R (or all three), the rest random."""
    f = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    kind = rng.integers(0, 6, (n, size, size))
    b = f[..., 2]
    f[..., 1] = np.where(kind == 0, b, f[..., 1])  # B == G
    f[..., 0] = np.where(kind == 1, b, f[..., 0])  # B == R
    f[..., 0] = np.where(kind == 2, b, f[..., 0])  # B == G == R
    f[..., 1] = np.where(kind == 2, b, f[..., 1])
    return f


def _dmc_background(rng, n_frames=7, size=84):
    """The dm-control backend's NaturalVideoBackground over a random colour clip (made gray there)."""
    clip = Clip.from_array("noise", rng.integers(0, 256, (n_frames, size, size, 3), dtype=np.uint8))
    return NaturalVideoBackground([clip], seed=3, image_size=size)


def test_composite_equals_dm_control_masking_with_ties():
    rng = np.random.default_rng(0)
    frames = _tie_frames(rng)
    ties = (frames[..., 2] == frames[..., 1]) | (frames[..., 2] == frames[..., 0])
    assert ties.mean() > 0.3 and ((frames[..., 2] > frames[..., 1]) & (frames[..., 2] > frames[..., 0])).mean() > 0.1
    bg = _dmc_background(rng)
    clip = device_clip(bg)
    assert clip.shape == (7, 84, 84) and clip.dtype == np.uint8
    np.testing.assert_array_equal(np.repeat(clip[..., None], 3, -1), bg.frames)  # the gray channel, exactly
    index = np.array([0, 3, 6, 2], np.int32)
    out = np.asarray(jax.jit(lambda f, c, i: composite_video(f, background_frames(c, i)))(frames, clip, index))
    for w in range(len(frames)):
        bg.index = int(index[w])
        want = bg.composite(frames[w])  # the dm-control backend's path: composite_mask(frame, current_frame(84))
        assert want.dtype == np.uint8
        np.testing.assert_array_equal(out[w], want)
    # a tie keeps the rendered pixel; B strictly largest takes the background
    keep = ~((frames[..., 2] > frames[..., 1]) & (frames[..., 2] > frames[..., 0]))
    np.testing.assert_array_equal(out[keep], frames[keep])


def test_composite_colour_background_and_edge_values():
    """(..., H, W, 3) colour backgrounds go in as they are; 0 / 255 edge values and exact ties."""
    px = np.array([[[[0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1], [254, 254, 255], [255, 255, 255],
                     [0, 0, 0], [10, 200, 201]]]], np.uint8)  # (1, 1, 8, 3)
    bg = np.arange(24, dtype=np.uint8).reshape(1, 1, 8, 3) + 100
    want = composite_mask(px[0], bg[0])[None]
    np.testing.assert_array_equal(np.asarray(composite_video(px, bg)), want)
    taken = np.array([True, False, False, False, True, False, False, True])
    np.testing.assert_array_equal(np.asarray(composite_video(px, bg))[0, 0][taken], bg[0, 0][taken])
    gray = bg[..., 0]
    np.testing.assert_array_equal(np.asarray(composite_video(px, gray)),
                                  composite_mask(px[0], np.repeat(gray[0][..., None], 3, -1))[None])


N = 64  # worlds


@pytest.fixture(scope="module")
def video_env():
    """The cartpole video env and its jitted, vmapped reset / step / auto_reset, compiled once for both counter
    tests (they share an xdist worker: `counter_worker`)."""
    env = mjx_env.MJXEnv("cartpole_swingup", video_frames=5)
    return SimpleNamespace(env=env, reset=jax.jit(jax.vmap(env.reset)), step=jax.jit(jax.vmap(env.step)),
                           auto_reset=jax.jit(jax.vmap(env.auto_reset)))


counter_worker = pytest.mark.xdist_group("mjx_video_counter")  # pyproject: --dist loadgroup


@counter_worker
def test_counter_starts_at_random_advances_wraps_and_is_not_rewound(video_env):
    env = video_env.env
    keys = jax.random.split(jax.random.key(0), N)
    states = video_env.reset(keys)
    start = np.asarray(states.bg_frame)
    assert start.dtype == np.int32 and start.min() >= 0 and start.max() < 5 and len(set(start.tolist())) == 5
    # the physics' draws are those of a clean reset
    clean = jax.jit(jax.vmap(mjx_env.MJXEnv("cartpole_swingup").reset))(keys)
    np.testing.assert_array_equal(np.asarray(states.data.qpos), np.asarray(clean.data.qpos))
    assert clean.bg_frame is None

    actions = jnp.zeros((N, env.action_dim))
    s = states
    for n in range(1, 8):  # wraps at 5
        s, _, _ = video_env.step(s, actions)
        np.testing.assert_array_equal(np.asarray(s.bg_frame), (start + n) % 5)
    # auto reset at an episode's end: one more frame (as dm-control's reset), not a fresh draw
    done = jnp.arange(N) % 2 == 0
    r = video_env.auto_reset(s, done, jax.random.split(jax.random.key(9), N))
    np.testing.assert_array_equal(np.asarray(r.bg_frame), np.where(np.asarray(done), (start + 8) % 5, (start + 7) % 5))
    assert (np.asarray(r.t)[np.asarray(done)] == 0).all()
    # a reset continuing a counter moves it on one frame; -1 draws a random start
    prev = jnp.asarray(np.where(np.arange(N) < N // 2, 4, -1), jnp.int32)
    c = video_env.reset(keys, prev)
    np.testing.assert_array_equal(np.asarray(c.bg_frame)[:N // 2], 0)
    np.testing.assert_array_equal(np.asarray(c.bg_frame)[N // 2:], start[N // 2:])


@counter_worker
def test_counter_over_a_whole_episode_is_not_rewound(video_env):
    """1,000 env steps / action repeat 8 = 125 agent steps, then the time limit's auto reset: the counter has
    moved 125 + 1 frames (mod 5) and goes on. In every world, with the programs of the test above (a jitted
    scan over one world's episode compiled the physics step once more, ~20 s)."""
    env = video_env.env
    s0 = video_env.reset(jax.random.split(jax.random.key(1), N))
    s, actions = s0, jnp.zeros((N, env.action_dim))
    for _ in range(env.episode_agent_steps):
        s, _, done = video_env.step(s, actions)
    s1 = video_env.auto_reset(s, done, jax.random.split(jax.random.key(2), N))
    assert np.asarray(done).all() and (np.asarray(s1.t) == 0).all()
    np.testing.assert_array_equal(np.asarray(s1.bg_frame),
                                  (np.asarray(s0.bg_frame) + env.episode_agent_steps + 1) % 5)


def test_video_env_loads_the_recoloured_model():
    """The mjx model is the XML the dm-control backend's video mode loads (backgrounds.recolour_model_xml):
    the same skybox texture and geom / material colours, and unchanged dynamics."""
    from ambs_jax.envs.dmc.backgrounds import load_suite_env

    for task in ("cheetah_run", "ball_in_cup_catch"):
        domain, name = task.rsplit("_", 1) if task != "ball_in_cup_catch" else ("ball_in_cup", "catch")
        dm = load_suite_env(domain, name, recolour=True).physics.model.ptr
        clean = mjx_env.load_model(task)
        mm = mjx_env.MJXEnv(task, video_frames=3).mj_model
        np.testing.assert_array_equal(mm.tex_data, dm.tex_data)
        np.testing.assert_array_equal(mm.geom_rgba, dm.geom_rgba)
        np.testing.assert_array_equal(mm.mat_rgba, dm.mat_rgba)
        assert not np.array_equal(mm.tex_data, clean.tex_data)
        np.testing.assert_array_equal(mm.body_mass, clean.body_mass)
        np.testing.assert_array_equal(mm.geom_size, clean.geom_size)


def test_rendered_frame_composited_as_dm_control():
    """A frame from MJX's Warp ray tracer (CPU device, one world) of a recoloured cheetah, composited on the
    device, equals the dm-control backend's masking of that same frame with the same background frame; the
    sky is replaced and the body kept."""
    from ambs_jax.envs.mjx.render import MJXRenderer, RenderConfig

    pytest.importorskip("warp")
    env = mjx_env.MJXEnv("cheetah_run", video_frames=7)
    rng = np.random.default_rng(5)
    bg = _dmc_background(rng)
    clip = jnp.asarray(device_clip(bg))
    # jitted: run op by op, the cheetah reset (200 settling steps) was some 1,600 small compilations (73 s on CPU)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 1))
    renderer = MJXRenderer(env, 1, RenderConfig(samples_per_pixel=1))
    pixels, out = jax.jit(lambda s, c: (lambda p: (p, video_observation(p, s, c)))(renderer(s)))(states, clip)
    pixels, out = np.asarray(pixels)[0], np.asarray(out)[0]
    bg.index = int(states.bg_frame[0])
    np.testing.assert_array_equal(out, bg.composite(pixels))
    mask = (pixels[..., 2] > pixels[..., 1]) & (pixels[..., 2] > pixels[..., 0])
    assert mask[:20].mean() > 0.9  # the top rows: sky, replaced
    assert 0.2 < mask.mean() < 0.9  # the grey floor and the body stay


def test_pool_runs_video_and_keeps_counters_through_resets_and_resume():
    """`MJXPool` with --background video: the offline clips on the device (train / eval disjoint), the counter
    one on per step and per reset, the sky gone from the observation, and the counters in the RNG state a
    checkpoint keeps (a fresh pool given them goes on from there)."""
    pytest.importorskip("warp")
    pytest.importorskip("av")
    from ambs_jax.config import RunConfig
    from ambs_jax.envs.mjx.pool import MJXPool

    cfg = RunConfig(task="cartpole_swingup", env_backend="mjx", background="video", eval_episodes=1, mjx_spp=1,
                    mjx_physics="jax").validate()
    pool = MJXPool([cfg])
    assert [c.shape for c in pool.clips] == [(250, 84, 84), (252, 84, 84)]  # bikes / carphone + bigbuckbunny
    pool.reset()
    f0 = int(pool._train[0].bg_frame[0])
    for _ in range(3):
        obs, _, _ = pool.step(np.zeros((1, pool.env.action_dim)))
    assert int(pool._train[0].bg_frame[0]) == (f0 + 3) % 250
    o = np.asarray(obs)[0, ..., -3:]
    assert not ((o[..., 2] > o[..., 1]) & (o[..., 2] > o[..., 0])).any()  # every blue-dominant pixel replaced
    saved = pool.get_rng_states()
    assert saved[0][0]["bg_frame"] == [(f0 + 3) % 250]
    pool.reset()
    assert int(pool._train[0].bg_frame[0]) == (f0 + 4) % 250  # not rewound
    fresh = MJXPool([cfg])
    fresh.set_rng_state(0, saved[0])
    fresh.reset()
    assert int(fresh._train[0].bg_frame[0]) == (f0 + 4) % 250
    assert np.asarray(fresh.eval_reset()).shape == (1, 1, 84, 84, 9)
