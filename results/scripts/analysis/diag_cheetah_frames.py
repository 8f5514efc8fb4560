"""Session 20 check (CPU): does moving the cheetah forward change its camera-0 frame alike in dm-control and the
mjx renderer? (The camera tracks the torso, so the motion shows in the floor.) The state: cheetah's reset pose with
its root at x0 + dx, x0 where 40 random agent steps left it. usage: PYTHONPATH=. python
results/scripts/analysis/diag_cheetah_frames.py -> mean |diff| per pixel for 0.05 / 0.2 / 1.0 m, and /tmp/diag/shift.png."""
import os
import numpy as np, jax
from ambs_jax.envs import ensure_gl_backend
ensure_gl_backend()
from ambs_jax.envs.mjx import env as mjx_env
from ambs_jax.envs.mjx.render import MJXRenderer, render_config
from dm_control import suite
dm = suite.load("cheetah", "run", task_kwargs={"random": 0}); dm.reset()
rng = np.random.default_rng(0)
for _ in range(40): dm.step(rng.uniform(-1, 1, 6))
env = mjx_env.MJXEnv("cheetah_run")
renderer = jax.jit(MJXRenderer(env, 1, render_config("cheetah_run")))
ph = dm.physics
x0 = ph.data.qpos[0].copy()
out = {}
for dx in [0.0, 0.05, 0.2, 1.0]:
    with ph.reset_context():  # mj_resetData on entry, mj_forward on exit
        ph.data.qpos[0] = x0 + dx
    ref = ph.render(84, 84, camera_id=0)
    st = jax.tree_util.tree_map(lambda x: x[None], env.from_dm_control(ph))
    mj = np.asarray(renderer(st))[0]
    out[dx] = (ref.astype(float), mj.astype(float))
for dx in [0.05, 0.2, 1.0]:
    d_ref = np.abs(out[dx][0] - out[0.0][0]); d_mj = np.abs(out[dx][1] - out[0.0][1])
    print(f"dx {dx}: dmc mean|diff| {d_ref.mean():.2f}  (floor rows 60-84: {d_ref[60:].mean():.2f}); mjx {d_mj.mean():.2f} (floor {d_mj[60:].mean():.2f})")
import matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
fig, ax = plt.subplots(2, 4, figsize=(12, 6))
for i, dx in enumerate([0.0, 0.05, 0.2, 1.0]):
    for j in range(2):
        ax[j, i].imshow(out[dx][j].astype(np.uint8)); ax[j, i].set_title(f"{['dmc','mjx'][j]} dx={dx}"); ax[j,i].axis("off")
plt.savefig((os.makedirs("/tmp/diag", exist_ok=True) or "/tmp/diag/shift.png"), dpi=80)
