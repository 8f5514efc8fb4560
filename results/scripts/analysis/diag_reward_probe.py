"""Session 21 check (CPU): can the agent's conv trunk read cheetah_run's speed and reward from the frames, and
equally well from dm-control's and the mjx renderer's pictures of the SAME states?

Random-action episodes are stepped in dm-control; every agent step's state is rendered by both renderers
(dm-control's OpenGL, and the mjx ray tracer on `MJXEnv.from_dm_control(physics)`), and frame stacks of 3 are
built per episode as the environments do. A probe (the agent's ConvTrunk + a Dense/LayerNorm head + a 256-unit
MLP, the agent's initialisers) regresses (speed, reward) of the step from the stack; it is trained on the first
episodes and scored on held-out ones (R^2 per target). A single-frame probe (newest frame only) shows what the
stack adds.

usage: PYTHONPATH=. python results/scripts/analysis/diag_reward_probe.py [--episodes 16] [--steps 1000] [--out DIR]
       -> DIR/probe.json (default /tmp/diag)
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from ambs_jax.envs import ensure_gl_backend

ensure_gl_backend()

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402
from dm_control import suite  # noqa: E402

from ambs_jax import augment  # noqa: E402
from ambs_jax.envs.mjx import env as mjx_env  # noqa: E402
from ambs_jax.envs.mjx.render import MJXRenderer, render_config  # noqa: E402
from ambs_jax.networks import MLP, ConvTrunk, EmbeddingHead  # noqa: E402


def collect(episodes: int, seed: int = 0, repeat: int = 4, steps: int = 250, chunk: int = 32):
    """-> frames {"dmc", "mjx"}: (E, steps + 1, 84, 84, 3) uint8 (index 0 = reset frame); speed, reward (E, steps).
    The mjx frames are rendered afterwards, `chunk` states a call (one world a call costs ~0.45 s on this CPU)."""
    dm = suite.load("cheetah", "run", task_kwargs={"random": seed})
    env = mjx_env.MJXEnv("cheetah_run")
    rng = np.random.default_rng(seed)
    frames = {k: np.zeros((episodes, steps + 1, 84, 84, 3), np.uint8) for k in ("dmc", "mjx")}
    speed = np.zeros((episodes, steps), np.float32)
    reward = np.zeros((episodes, steps), np.float32)
    from mujoco import mjx

    states = []  # (e, t, MJX data of that moment, before its position / velocity stages)

    def shoot(e, t):
        frames["dmc"][e, t] = dm.physics.render(84, 84, camera_id=0)
        states.append((e, t, mjx.put_data(env.mj_model, dm.physics.data.ptr)))

    for e in range(episodes):
        dm.reset()
        shoot(e, 0)
        for t in range(steps):
            a = rng.uniform(-1, 1, 6)
            r = 0.0
            for _ in range(repeat):
                r += dm.step(a).reward or 0.0
            reward[e, t] = r
            speed[e, t] = dm.physics.speed()
            shoot(e, t + 1)
    renderer = MJXRenderer(env, chunk, render_config("cheetah_run"))

    @jax.jit
    def render(datas):  # MJXEnv.from_dm_control for `chunk` states at once (cheetah has no task state)
        return renderer(jax.vmap(env.state_of_data)(datas, jnp.zeros((chunk, 0), jnp.float32)))

    for i in range(0, len(states), chunk):
        part = states[i:i + chunk]
        pad = part + [part[-1]] * (chunk - len(part))
        batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[st for _, _, st in pad])
        img = np.asarray(render(batch))
        for j, (e, t, _) in enumerate(part):
            frames["mjx"][e, t] = img[j]
    return frames, speed, reward


def stacks(frames, k: int = 3):
    """(E, T + 1, H, W, 3) -> (E, T, H, W, 3k): the stack after each step, oldest first, the reset frame repeated."""
    e, t1 = frames.shape[:2]
    idx = np.arange(1, t1)[:, None] + np.arange(-k + 1, 1)[None]  # (T, k) frame numbers
    idx = np.maximum(idx, 0)
    s = frames[:, idx]  # (E, T, k, H, W, 3)
    return np.moveaxis(s, 2, 4).reshape(e, t1 - 1, 84, 84, 3 * k)


class Probe(nn.Module):
    @nn.compact
    def __call__(self, obs):
        h = EmbeddingHead(50)(ConvTrunk(32, 4)(obs))
        return MLP((256,), 2)(h)


def fit(x_tr, y_tr, x_te, y_te, steps: int, batch: int = 64, seed: int = 0):
    """Adam(1e-3) on the standardised targets, random shifts of +-4 pixels; -> R^2 per target on the held-out set."""
    mu, sd = y_tr.mean(0), y_tr.std(0) + 1e-8
    model = Probe()
    params = model.init(jax.random.PRNGKey(seed), x_tr[:1])
    opt = optax.adam(1e-3)
    state = opt.init(params)

    @jax.jit
    def step(params, state, x, y, key):
        x = augment.random_shift(key, x, 4)  # the agent's +-4 pixel shift, against overfitting a few episodes
        loss, g = jax.value_and_grad(lambda p: jnp.mean(jnp.square(model.apply(p, x) - (y - mu) / sd)))(params)
        upd, state = opt.update(g, state, params)
        return optax.apply_updates(params, upd), state, loss

    predict = jax.jit(lambda p, x: model.apply(p, x) * sd + mu)
    rng = np.random.default_rng(seed)
    key = jax.random.PRNGKey(seed + 1)
    for _ in range(steps):
        i = rng.integers(0, len(x_tr), batch)
        key, k = jax.random.split(key)
        params, state, loss = step(params, state, x_tr[i], y_tr[i], k)
    pred = np.concatenate([np.asarray(predict(params, x_te[j:j + 256])) for j in range(0, len(x_te), 256)])
    r2 = 1.0 - ((pred - y_te) ** 2).sum(0) / ((y_te - y_te.mean(0)) ** 2).sum(0)
    return {"speed_r2": float(r2[0]), "reward_r2": float(r2[1]), "final_train_loss": float(loss)}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--out", default="/tmp/diag")
    args = p.parse_args()
    t0 = time.time()
    frames, speed, reward = collect(args.episodes)
    t_collect = time.time() - t0
    n_te = max(1, args.episodes // 4)
    y = np.stack([speed, reward], -1)  # (E, T, 2)
    y_tr, y_te = y[:-n_te].reshape(-1, 2), y[-n_te:].reshape(-1, 2)
    out = {"episodes": args.episodes, "held_out_episodes": n_te, "train_steps": args.steps,
           "collect_s": round(t_collect, 1),
           "speed_mean_std": [float(speed.mean()), float(speed.std())],
           "reward_mean_std": [float(reward.mean()), float(reward.std())],
           "reward_zero_fraction": float((reward == 0).mean())}
    for name in ("dmc", "mjx"):
        s = stacks(frames[name])
        x_tr, x_te = s[:-n_te].reshape((-1,) + s.shape[2:]), s[-n_te:].reshape((-1,) + s.shape[2:])
        t = time.time()
        out[f"{name}_stack"] = fit(x_tr, y_tr, x_te, y_te, args.steps)
        out[f"{name}_stack"]["fit_s"] = round(time.time() - t, 1)
        print(name, "stack", out[f"{name}_stack"], flush=True)
        if name == "dmc":
            out["dmc_single_frame"] = fit(x_tr[..., -3:], y_tr, x_te[..., -3:], y_te, args.steps)
            print(name, "single frame", out["dmc_single_frame"], flush=True)
    pix = np.abs(frames["dmc"].astype(np.int16) - frames["mjx"]).mean()
    out["mean_abs_pixel_diff_dmc_vs_mjx"] = float(pix)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "probe.json"), "w") as f:
        json.dump(out, f, indent=2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
