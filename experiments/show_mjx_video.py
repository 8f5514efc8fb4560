"""Picture of ``--background video`` (DBC's natural-video mask) on both backends, same state, same video frame.

    python -m experiments.show_mjx_video                         # docs/mjx_video.png, offline clips
    python -m experiments.show_mjx_video --tasks cheetah_run walker_walk --steps 20 --out /tmp/v.png

Each row is one task: the dm-control backend's env with a "video" background (`backgrounds.make_background`,
the recoloured model) takes `--steps` random agent steps; the mjx backend's env (`MJXEnv(video_frames=T)`, the
same recoloured XML) is put in that env's physics state at the background's current frame
(`MJXEnv.from_dm_control`) and ray-traced (MJX's Warp renderer; on a CPU its CPU device, one world). Columns: the
dm-control render before the mask, its masked observation, the mjx render before the mask, and the mjx frame
composited on the device (`mjx_render.composite_video`). The script checks that the device compositing equals the
dm-control backend's NumPy masking of the mjx frame bit for bit, and prints how many pixels each backend's mask
takes and on how many the two masks differ.
"""
from __future__ import annotations

import argparse
import os

import numpy as np

from experiments.show_backgrounds import raw_render

TASKS = ("cheetah_run", "walker_walk", "cartpole_swingup", "finger_spin")
COLUMNS = ("dm-control render", "dm-control + video", "mjx render", "mjx + video (device)")


def row(task: str, steps: int, seed: int, spp: int | None) -> tuple[list[np.ndarray], dict]:
    import jax
    import jax.numpy as jnp

    from ambs_jax.envs import DMCEnv
    from ambs_jax.envs.mjx import env as mjx_env
    from ambs_jax.envs.dmc.backgrounds import make_background
    from ambs_jax.envs.mjx.render import MJXRenderer, composite_video, device_clip, render_config, video_observation

    bg = make_background("video", "train", None, seed=seed)
    env = DMCEnv(task, seed=seed, background=bg)
    rng = np.random.default_rng(seed)
    obs = env.reset()
    for _ in range(steps):
        obs, _, _ = env.step(rng.uniform(-1, 1, env.action_dim))
    dm_masked, dm_raw = obs[..., -3:], raw_render(env)

    clip = jnp.asarray(device_clip(bg))
    menv = mjx_env.MJXEnv(task, video_frames=len(bg))
    state = jax.tree_util.tree_map(lambda x: x[None], menv.from_dm_control(env.physics, bg.index))
    renderer = MJXRenderer(menv, 1, render_config(task, samples_per_pixel=spp))
    raw, masked = jax.jit(lambda s, c: (lambda p: (p, video_observation(p, s, c)))(renderer(s)))(state, clip)
    mjx_raw, mjx_masked = np.asarray(raw)[0], np.asarray(masked)[0]
    # the device compositing is the dm-control backend's masking of the same frame, bit for bit
    np.testing.assert_array_equal(mjx_masked, bg.composite(mjx_raw))
    np.testing.assert_array_equal(np.asarray(composite_video(dm_raw, bg.current_frame()[..., 0])), dm_masked)
    mask = lambda f: (f[..., 2] > f[..., 1]) & (f[..., 2] > f[..., 0])  # noqa: E731
    stats = {"task": task, "frame": int(bg.index), "dmc_mask": float(mask(dm_raw).mean()),
             "mjx_mask": float(mask(mjx_raw).mean()), "masks_differ": float((mask(dm_raw) != mask(mjx_raw)).mean())}
    env.close()
    return [dm_raw, dm_masked, mjx_raw, mjx_masked], stats


def draw(rows, tasks, out: str, scale: int = 3) -> None:
    from PIL import Image, ImageDraw

    size, pad, top, left = 84 * scale, 4, 22, 120
    w = left + len(COLUMNS) * (size + pad)
    h = top + len(rows) * (size + pad)
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    for j, name in enumerate(COLUMNS):
        d.text((left + j * (size + pad) + 4, 4), name, fill="black")
    for i, (frames, task) in enumerate(zip(rows, tasks)):
        y = top + i * (size + pad)
        d.text((4, y + size // 2), task, fill="black")
        for j, f in enumerate(frames):
            img.paste(Image.fromarray(f).resize((size, size), Image.NEAREST), (left + j * (size + pad), y))
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    img.save(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--steps", type=int, default=10, help="random agent steps before the picture")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spp", type=int, default=None, help="mjx rays per pixel side (default: the task's preset)")
    p.add_argument("--out", default="docs/mjx_video.png")
    a = p.parse_args(argv)
    rows = []
    for t in a.tasks:
        frames, stats = row(t, a.steps, a.seed, a.spp)
        rows.append(frames)
        print(stats, flush=True)
    draw(rows, a.tasks, a.out)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
