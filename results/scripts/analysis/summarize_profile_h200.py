"""results/profile_h200.json + .png from the raw files of the session-3 H200 calls (results/raw/h200_20261213/):
the update's per-stage profile, the update beside rendering processes, the unrolled multi-seed update, walker_walk
and 5-seed cheetah_run end to end, and (where its call ran) the bfloat16 conv trunk.

    python results/scripts/analysis/summarize_profile_h200.py
"""
import json
from pathlib import Path

from loop_stats import PREAMBLE, steady  # this folder: results/scripts

RAW = Path(__file__).resolve().parents[2] / "raw" / "h200_20261213"
OUT = Path(__file__).resolve().parents[2] / "profile_h200"
bench = json.loads((RAW / "benchmark_seeds.json").read_text())
b128 = bench["records"][0]
stages = {r["stage"]: r["ms"] for r in bench["stages"]}
unroll = {r["n_seeds"]: r for r in bench["seed_records"] if r["strategy"] == "unroll"}
walker = steady(RAW / "walker_walk_train.csv")
five = steady(RAW / "cheetah_5seeds_unroll_seed0_train.csv")
h100 = json.loads((RAW.parents[1] / "loop_h100.json").read_text())["cheetah_run_1_seed"]
out = {
    "card": "NVIDIA H200 (16 host cores)", "date": "2026-12-13", "jax": bench["versions"]["jax"], "preamble": PREAMBLE,
    "commands": "results/scripts/gpu/gpu_seeds.sh bench, gpu_seeds.sh five" + (", gpu_bf16.sh" if (RAW / "benchmark_bfloat16.json").exists() else ""),
    "update_b128_ms": b128["ms_per_update"],
    "stages_ms": stages,
    "stages_sum_ms": sum(stages.values()),
    "stages_note": "each stage compiled and timed alone (`experiments.benchmark --breakdown`); they add up to the "
                   "whole update, so nothing outside them (optimiser steps, target updates, metrics) costs much",
    "render_load_physics_render": [
        {"processes": r["n_render_procs"], "update_ms_alone": r["ms_per_update_alone"],
         "update_ms_beside_renderers": r["ms_per_update_loaded"],
         "renderer_agent_steps_per_s": r["render_proc_agent_steps_per_s"]} for r in bench["render_load"]],
    "render_load_note": "processes stepping cheetah_run (4 physics steps + dm-control physics.render 84x84 per "
                        "agent step) flat out on the same GPU through NVIDIA EGL while the update is timed: the "
                        "GPU time-slices between the graphics contexts and CUDA's, so the update slows down",
    "unrolled_seeds_b128": {n: {"ms_per_call": r["ms_per_call"], "ms_per_seed": r["ms_per_seed_update"],
                                "seed_updates_per_s": r["seed_updates_per_s"]} for n, r in unroll.items()},
    "walker_walk_1_seed": {"command": "python -m experiments.run --task walker_walk --env-steps 14000 --eval-every 0 "
                                      "--eval-episodes 1 --checkpoint-every 0 --no-save-replay --no-video "
                                      "--no-progress", **walker},
    "cheetah_run_5_seeds_unroll": {
        "command": "python -m experiments.run --task cheetah_run --env-steps 8000 --seeds 5 --eval-every 0 "
                   "--eval-episodes 1 --checkpoint-every 0 --no-save-replay --no-video --no-progress "
                   "(unrolled seed update, 5 env worker processes)",
        **five, "env_frames_per_s_all_seeds": 5 * five["env_frames_per_s"],
        "vs_h100_single_seed_x5": 5 * five["env_frames_per_s"] / h100["env_frames_per_s"],
        "note": "the single-seed cheetah_run baseline was measured on an H100 (306 frames/s), not this H200: "
                "the ratio crosses cards (their one-seed updates: H100 7.99 ms, this H200 7.78 ms)"},
}
for p in ("float32", "bfloat16"):
    f = RAW / f"benchmark_{p}.json"
    if f.exists():
        r = json.loads(f.read_text())
        out[f"update_b128_ms_{p}_same_call"] = r["records"][0]["ms_per_update"]
        out.setdefault("bf16_call_card", r["device_kind"])
        if r.get("render_load"):
            out["render_load_library_env"] = [
                {"processes": x["n_render_procs"], "update_ms_alone": x["ms_per_update_alone"],
                 "update_ms_beside_renderers": x["ms_per_update_loaded"],
                 "renderer_agent_steps_per_s": x["render_proc_agent_steps_per_s"]} for x in r["render_load"]]
OUT.with_suffix(".json").write_text(json.dumps(out, indent=2))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 4.8), gridspec_kw={"width_ratios": [1.4, 1, 1]})
names = list(stages)
a.barh(range(len(names)), [stages[n] for n in names], color="tab:blue")
for i, n in enumerate(names):
    a.annotate(f"{stages[n]:.2f} ms", (stages[n], i), va="center", xytext=(3, 0), textcoords="offset points", fontsize=8)
a.set_yticks(range(len(names)))
a.set_yticklabels(names, fontsize=8)
a.invert_yaxis()
a.set_xlim(0, max(stages.values()) * 1.35)
a.set_xlabel("ms (B = 128, float32)")
a.set_title(f"update stages, each timed alone:\nsum {sum(stages.values()):.2f} ms, whole update "
            f"{b128['ms_per_update']:.2f} ms",
            fontsize=10)
rl = out.get("render_load_library_env") or out["render_load_physics_render"]
lab = ["alone"] + [f"beside {r['processes']}\nrenderer{'s' if r['processes'] > 1 else ''}" for r in rl]
vals = [rl[0]["update_ms_alone"]] + [r["update_ms_beside_renderers"] for r in rl]
bars = b.bar(lab, vals, color=["tab:blue"] + ["tab:red"] * len(rl))
for r_, v in zip(bars, vals):
    b.annotate(f"{v:.1f} ms", (r_.get_x() + r_.get_width() / 2, v), ha="center", va="bottom", fontsize=8)
b.set_ylabel("ms per update (B = 128)")
b.set_title("the update while cheetah_run envs step flat out\n(EGL on the same GPU"
            + (", library env)" if "render_load_library_env" in out else ", dm-control physics.render)"), fontsize=10)
ns = sorted(unroll)
c.plot(ns, [unroll[n]["ms_per_seed_update"] for n in ns], "o-", label="unrolled update, ms per seed")
c.axhline(b128["ms_per_update"], color="gray", ls=":", label="one-seed update")
c.set_xlabel("seeds in one call")
c.set_ylabel("ms per seed-update")
c.set_ylim(0, b128["ms_per_update"] * 1.3)
c.set_xticks(ns)
c.legend(fontsize=8)
c.set_title("many seeds: N unrolled updates\nin one jitted call", fontsize=10)
fig.suptitle(f"ambs_jax update profile on an NVIDIA H200, 2026-12-13 (jax {out['jax']}, float32)", fontsize=10)
fig.tight_layout()
fig.savefig(OUT.with_suffix(".png"), dpi=110)
print(json.dumps(out, indent=2)[:3000])
