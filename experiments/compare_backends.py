"""Side-by-side pictures of the two env backends: dm-control's OpenGL frame (top) and the mjx backend's ray-traced
frame (middle) of the SAME state, and their difference (bottom, x4), for the paper's six tasks.

    python -m experiments.compare_backends --out results/mjx_vs_dmc.png

Each task starts from dm-control's reset (task seed --seed) and takes --steps random agent steps in dm-control;
the mjx frame is rendered from that physics state (`MJXEnv.from_dm_control`). Writes the PNG and a JSON of the
mean |difference| per pixel (in [0, 1]; issue 11's bound is 12/255 = 0.047) next to it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

TASKS = ("cartpole_swingup", "finger_spin", "cheetah_run", "walker_walk", "reacher_easy", "ball_in_cup_catch")


def frames(task: str, seed: int, steps: int, size: int, spp: int | None = None):
    """(dm-control frame, mjx frame) of one state, uint8 (size, size, 3) each."""
    import jax

    from ambs_jax.envs.mjx import env as mjx_env
    from ambs_jax.envs.tasks import split_task_name
    from ambs_jax.envs.mjx.render import MJXRenderer, render_config
    from dm_control import suite

    dm = suite.load(*split_task_name(task), task_kwargs={"random": seed})
    dm.reset()
    rng = np.random.default_rng(seed)
    spec = dm.action_spec()
    env = mjx_env.MJXEnv(task)
    for _ in range(steps * env.action_repeat):
        dm.step(rng.uniform(spec.minimum, spec.maximum).astype(np.float32))
    ref = dm.physics.render(size, size, camera_id=0)
    renderer = MJXRenderer(env, 1, render_config(task, size=size, samples_per_pixel=spp))
    state = jax.tree_util.tree_map(lambda x: x[None], env.from_dm_control(dm.physics))
    return ref, np.asarray(jax.jit(renderer)(state))[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_backends", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/mjx_vs_dmc.png", help="output PNG (a .json with the numbers beside it)")
    p.add_argument("--tasks", default=",".join(TASKS), help="comma-separated tasks (default: the paper's six)")
    p.add_argument("--seed", type=int, default=0, help="dm-control task seed (default 0)")
    p.add_argument("--steps", type=int, default=10, help="random agent steps before the picture (default 10)")
    p.add_argument("--size", type=int, default=84, help="frame size in pixels (default 84, the agents' input)")
    p.add_argument("--spp", type=int, default=None, metavar="N",
                   help="N x N rays per pixel instead of the preset's 3 x 3 (experiments.run --mjx-spp)")
    args = p.parse_args(argv)
    from ambs_jax.envs import ensure_gl_backend
    from ambs_jax.envs.mjx.render import render_config, warp_error

    ensure_gl_backend()
    if missing := warp_error():
        print(f"error: {missing}", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ambs_jax.envs.mjx import env as mjx_env

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    try:
        for t in tasks:
            mjx_env.check_task(t)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    spp = render_config(tasks[0], samples_per_pixel=args.spp).samples_per_pixel  # the flag's, else the preset's
    record = {"date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": "python -m experiments.compare_backends "
              + " ".join(argv if argv is not None else sys.argv[1:]), "seed": args.seed, "steps": args.steps,
              "size": args.size, "samples_per_pixel": spp, "mean_abs_diff": {}}
    fig, axes = plt.subplots(3, len(tasks), figsize=(2.0 * len(tasks), 6.6), squeeze=False)
    for j, task in enumerate(tasks):
        ref, img = frames(task, args.seed, args.steps, args.size, args.spp)
        diff = np.abs(ref.astype(np.float64) - img.astype(np.float64))
        record["mean_abs_diff"][task] = float(diff.mean() / 255.0)
        print(f"{task:>18s}: mean |difference| {diff.mean() / 255.0:.4f} ({diff.mean():.1f}/255)")
        for i, (pic, label) in enumerate([(ref, "dm-control (OpenGL)"), (img, "mjx (Warp ray tracing)"),
                                          (np.clip(4 * diff, 0, 255).astype(np.uint8), "|difference| x 4")]):
            ax = axes[i, j]
            ax.imshow(pic, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(label, fontsize=8)
        axes[0, j].set_title(task, fontsize=9)
        axes[2, j].set_xlabel(f"mean {record['mean_abs_diff'][task]:.3f}", fontsize=8)
    fig.suptitle(f"the same states, {args.size}x{args.size}, camera 0, mjx with {spp}x{spp} rays per pixel "
                 f"(dm-control seed {args.seed}, {args.steps} random agent steps)", fontsize=10)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    out.with_suffix(".json").write_text(json.dumps(record, indent=2))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
