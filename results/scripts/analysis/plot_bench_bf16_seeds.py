"""The pieces of `gpu_bench_full.sh bf16` that no earlier call reached, timed on one H100 in session 61 (four
experiments.benchmark runs in two calls on the same warm machine; `raw/h100_20261222_s61/benchmark_*.json`, each
naming its command): the bfloat16 conv trunk against float32 at batch 256 and 512, K = 4 fused updates against the
plain update at batch 512, and `lax.map` over 5 and 10 seeds against one seed's update at batch 128. Writes the PNG
and a JSON of the numbers with the file each came from.
usage: python results/scripts/analysis/plot_bench_bf16_seeds.py [OUT_PREFIX (default results/benchmark_h100_s61)]"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RES = Path(__file__).resolve().parents[2]
RAW = "raw/h100_20261222_s61"


def load(name):
    d = json.loads((RES / RAW / f"{name}.json").read_text())
    assert d["complete"] and d["device_kind"] == "NVIDIA H100 80GB HBM3", (name, d["complete"], d["device_kind"])
    return d


def update_ms(d, batch, k=1):
    (r,) = [r for r in d["records"] if r["batch_size"] == batch and r["fused_k"] == k]
    return r["ms_per_update"]


NAMES = ("benchmark_float32_b256", "benchmark_k4_b512", "benchmark_bfloat16_b256_512", "benchmark_seeds_map")
f256, k4, bf, seeds = (load(n) for n in NAMES)
panels = [  # (title, [(label, ms, color, source JSON)])
    ("float32 against the bfloat16 conv trunk", [
        ("f32 B=256", update_ms(f256, 256), "C0", NAMES[0]),
        ("bf16 B=256", update_ms(bf, 256), "C1", NAMES[2]),
        ("f32 B=512", update_ms(k4, 512), "C0", NAMES[1]),
        ("bf16 B=512", update_ms(bf, 512), "C1", NAMES[2])]),
    ("K updates fused per call (lax.scan), B=512", [
        ("K=1", update_ms(k4, 512, 1), "C0", NAMES[1]),
        ("K=4", update_ms(k4, 512, 4), "C2", NAMES[1])]),
    ("N seeds in one call (lax.map), B=128, per seed",
     [("1 seed", update_ms(seeds, 128), "C0", NAMES[3])]
     + [(f"{r['n_seeds']} seeds", r["ms_per_seed_update"], "C4", NAMES[3])
        for r in seeds["seed_records"] if r["strategy"] == "map"]),
]
fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), gridspec_kw={"width_ratios": [4, 2, 3]})
for ax, (title, bars) in zip(axes, panels):
    ax.bar(range(len(bars)), [b[1] for b in bars], color=[b[2] for b in bars])
    for i, b in enumerate(bars):
        ax.text(i, b[1] * 1.01, f"{b[1]:.2f}", ha="center", va="bottom", fontsize=9)
    ax.set_xticks(range(len(bars)), [b[0] for b in bars], fontsize=9)
    ax.set_ylim(0, 1.15 * max(b[1] for b in bars))
    ax.set_ylabel("ms per update" if ax is axes[0] else "")
    ax.set_title(title, fontsize=10)
fig.suptitle("the jitted AMBS update on one H100 80GB HBM3, 2026-12-22 (session 61), jax 0.11.2: median of windows "
             "(experiments.benchmark)", fontsize=11)
fig.tight_layout()
prefix = Path(sys.argv[1]) if len(sys.argv) > 1 else RES / "benchmark_h100_s61"
fig.savefig(prefix.with_suffix(".png"), dpi=110)
summary = {"what": __doc__.split("\nusage")[0],
           "panels": {t: [{"label": b[0], "ms_per_update": b[1], "file": f"results/{RAW}/{b[3]}.json"} for b in bars]
                      for t, bars in panels}}
prefix.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
print("wrote", prefix.with_suffix(".png"))
for t, bars in panels:
    print(t + ": " + ", ".join(f"{b[0]} {b[1]:.2f} ms" for b in bars))
