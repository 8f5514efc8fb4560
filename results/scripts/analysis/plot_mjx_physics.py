"""The mjx env on an H100 with MJX's JAX physics against MuJoCo Warp's (session 18): agent steps/s at 4,096
worlds for the six tasks (left; JAX: session 5's env_mjx.json, Warp: session 18's env_mjx_warp.json, and for the
four tasks with contacts session 61's env_mjx.json, measured with the contact buffer sized for the call's worlds),
and what one call of 3 cartpole worlds costs (right; gpu_mjx_fixed.sh's JSONs and env_mjx_warp_3.json).
usage: python results/scripts/analysis/plot_mjx_physics.py [OUT_PNG]"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

R = Path(__file__).resolve().parents[2] / "raw"
sys.path.insert(0, str(R.parents[1]))
from ambs_jax.envs.mjx.env import has_contacts, load_model  # noqa: E402


def rows(path, worlds):
    return {m["task"]: m for m in json.loads(path.read_text())["mjx"] if m["worlds"] == worlds}


def ms(name, task="cartpole_swingup", worlds=3):
    return rows(R / "h100_20261216" / name, worlds)[task]["ms_per_call"]


jax_4k = rows(R / "h100_20261214b" / "env_mjx.json", 4096)
warp_4k = rows(R / "h100_20261216" / "env_mjx_warp.json", 4096)
tasks = [t for t in jax_4k if t in warp_4k]
# session 18's Warp rates for the tasks with contacts ran with one world's contact buffer shared by all (session 58):
# session 61's re-measure with the sized buffer replaces them; a rate still from the one-world buffer, or one in
# which a world overflowed, is drawn as not valid
contacts = {t for t in tasks if has_contacts(load_model(t))}
resized = rows(R / "h100_20261222_s61" / "env_mjx.json", 4096)
warp_4k.update({t: m for t, m in resized.items() if t in contacts})
invalid = {t for t in contacts if t not in resized or resized[t]["overflow_worlds"]}
fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1.6, 1]})
x = range(len(tasks))
a.bar([i - 0.2 for i in x], [jax_4k[t]["agent_steps_per_s"] / 1e3 for t in tasks], 0.4, label="MJX JAX physics")
for i, t in enumerate(tasks):
    a.bar(i + 0.2, warp_4k[t]["agent_steps_per_s"] / 1e3, 0.4, color="C1", alpha=0.3 if t in invalid else 1.0,
          label="MuJoCo Warp physics" + (" (faded: not valid)" if invalid else "") if i == 0 else None)
    r = warp_4k[t]["agent_steps_per_s"] / jax_4k[t]["agent_steps_per_s"]
    a.text(i + 0.2, warp_4k[t]["agent_steps_per_s"] / 1e3 + 1.5, f"{r:.1f}x", ha="center", fontsize=9,
           alpha=0.5 if t in invalid else 1.0)
a.set_xticks(list(x), [t.replace("_", "\n", 1) + ("\n(Warp not valid)" if t in invalid else "") for t in tasks],
             fontsize=8)
a.set_ylabel("thousand agent steps / s")
a.set_ylim(0, 1.12 * max(m["agent_steps_per_s"] for m in warp_4k.values()) / 1e3)
a.set_title("4,096 worlds, physics + 84x84 ray-traced frame (3x3 rays, shadows)\n" + (
    "Warp faded: measured with one world's contact buffer shared by all (session 58)" if invalid else
    "Warp: cheetah, walker, finger, ball_in_cup on 2026-12-22, buffer sized for the worlds"), fontsize=9)
a.legend()
bars = [("JAX\nfull call", ms("env_mjx_fixed_full.json")),
        ("JAX\nphysics only", ms("env_mjx_fixed_physicsonly.json")),
        ("JAX + CUDA\ngraphs, full", ms("env_mjx_fixed_graphs.json")),
        ("Warp\nphysics only", ms("env_mjx_fixed_physicsonlyphysicswarp.json")),
        ("Warp\nfull call", ms("env_mjx_warp_3.json"))]
b.bar(range(len(bars)), [v for _, v in bars], color=["C0", "C0", "C2", "C1", "C1"])
for i, (_, v) in enumerate(bars):
    b.text(i, v + 0.8, f"{v:.1f}", ha="center", fontsize=9)
b.set_xticks(range(len(bars)), [k for k, _ in bars], fontsize=8)
b.set_ylabel("ms per env call (8 physics steps + frame)")
b.set_ylim(0, 1.1 * max(v for _, v in bars))
b.set_title("cartpole_swingup, 3 worlds (a 3-seed run's call)", fontsize=10)
fig.suptitle("mjx backend on an H100: who runs the physics (2026-12-14 JAX, 2026-12-16 and 12-22 Warp; medians of "
             "windows)",
             fontsize=11)
fig.tight_layout()
out = sys.argv[1] if len(sys.argv) > 1 else str(R.parent / "mjx_physics_h100.png")
fig.savefig(out, dpi=110)
print("wrote", out)
