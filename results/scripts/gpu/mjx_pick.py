"""Pick the fastest mjx configuration from `gpu_mjx_fixed.sh`'s JSONs (in the directory given): prints two lines,
the XLA_FLAGS and the extra `experiments.run` flags. Session 18 ran it on an H100; it picked Warp's physics, which
is now what `--mjx-physics auto` runs on a GPU. The candidates: MJX's JAX physics as is, the same with XLA command
buffers (the `graphs` variant), and MuJoCo Warp's physics (its full call estimated as the JAX full call minus the
JAX physics plus Warp's). A candidate replaces JAX physics only when it is at least 15 % faster; the choice and
its numbers go to stderr."""

import json
import os
import sys

d = sys.argv[1]


def ms(tag):
    try:
        with open(os.path.join(d, f"env_mjx_fixed_{tag}.json")) as f:
            rec = json.load(f)
        return rec["mjx"][0]["ms_per_call"], rec.get("xla_flags", "")
    except (OSError, KeyError, IndexError, ValueError):
        return None, ""


full, _ = ms("full")
graphs, gflags = ms("graphs")
pj, _ = ms("physicsonly")
pw, _ = ms("physicsonlyphysicswarp")
cands = []
if graphs is not None:
    cands.append((graphs, gflags, "--mjx-physics jax", "XLA command buffers"))
if None not in (full, pj, pw):
    cands.append((full - pj + pw, "", "--mjx-physics warp", "Warp physics (estimated)"))
pick = ("", "--mjx-physics jax", "JAX physics")
if full is not None and cands:
    best = min(cands)
    if best[0] < 0.85 * full:
        pick = best[1:]
print(f"[pick] full {full} ms, graphs {graphs}, physics jax {pj} / warp {pw}: {pick[2]}", file=sys.stderr)
print(pick[0])
print(pick[1])
