"""Session 75 check (CPU): what SLAC's decoder sees of cartpole_swingup and cheetah_run. Renders each task's 84x84
camera-0 frames along one random-action episode (the task's action repeat), resizes them as the SLAC learner does
(`slac.learner.model_frames`, 64x64, antialiased), and reports per task
  - the pixels that move (their std over the episode > 0.05, pixel values in [0, 1]),
  - the nats a frame is worth to a decoder of fixed variance 0.1 (SLAC's) that knows the state over one that draws
    the mean frame: the sum over pixels and channels of var_t(x) / (2 * 0.1).
Writes docs/slac_frames.png (each task's frame at 84x84, the model's 64x64, and the std map) and prints the numbers.
usage: PYTHONPATH=. python results/scripts/analysis/slac_frames.py
"""
from pathlib import Path

from ambs_jax.envs.dmc.gl import ensure_gl_backend

ensure_gl_backend()  # before dm_control is imported

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

from ambs_jax.slac.learner import model_frames  # noqa: E402

TASKS = {"cartpole_swingup": ("cartpole", "swingup", 8), "cheetah_run": ("cheetah", "run", 4)}
DECODER_VAR = 0.1  # SLAC's fixed decoder variance (slac_decoder_std = sqrt(0.1))
MOVING_STD = 0.05
OUT = Path(__file__).resolve().parents[3] / "docs" / "slac_frames.png"


def episode_frames(domain: str, task: str, repeat: int, seed: int = 0) -> np.ndarray:
    """One random-action episode's 84x84 frames, one an agent step -> (T, 84, 84, 3) uint8."""
    env = suite.load(domain, task, task_kwargs={"random": seed})
    rng = np.random.default_rng(seed)
    env.reset()
    frames, spec = [], env.action_spec()
    for _ in range(1000 // repeat):
        a = rng.uniform(spec.minimum, spec.maximum, spec.shape)
        for _ in range(repeat):
            env.step(a)
        frames.append(env.physics.render(84, 84, camera_id=0))
    return np.stack(frames)


def stats(frames84: np.ndarray) -> dict:
    small = np.asarray(model_frames(jnp.asarray(frames84), 64))  # (T, 64, 64, 3) in [0, 1]
    std = small.std(axis=0)  # per pixel and channel
    moving = std.max(axis=-1) > MOVING_STD
    return {"small": small, "std": std.max(axis=-1), "moving_pixels": int(moving.sum()),
            "nats_per_frame": float((std ** 2).sum() / (2 * DECODER_VAR))}


def main() -> None:
    fig, axes = plt.subplots(len(TASKS), 3, figsize=(9, 3.2 * len(TASKS)))
    for row, (name, (domain, task, repeat)) in zip(axes, TASKS.items()):
        frames = episode_frames(domain, task, repeat)
        s = stats(frames)
        print(f"{name:17s} action repeat {repeat}: {s['moving_pixels']:5d} of 4096 pixels move (std > {MOVING_STD}); "
              f"the state is worth {s['nats_per_frame']:7.1f} nats a frame to a variance-{DECODER_VAR} decoder")
        t = len(frames) // 2
        row[0].imshow(frames[t])
        row[0].set_title(f"{name}, 84x84 (agent step {t})", fontsize=9)
        row[1].imshow(s["small"][t])
        row[1].set_title("the model's 64x64", fontsize=9)
        im = row[2].imshow(s["std"], cmap="magma", vmin=0, vmax=0.4)
        row[2].set_title(f"std over the episode: {s['moving_pixels']} pixels > {MOVING_STD},\n"
                         f"{s['nats_per_frame']:.0f} nats a frame", fontsize=9)
        fig.colorbar(im, ax=row[2], fraction=0.046)
        for a in row:
            a.axis("off")
    fig.suptitle("What SLAC's decoder sees: one random-action episode per task (dm-control, camera 0)", fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT, dpi=90)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
