"""Issue 74 step 4, the whole update: `experiments.benchmark` at batch 128 with each --conv-impl, float32 and
bfloat16, on one H200 in one device call (session 68, results/scripts/gpu/gpu_conv_impl.sh). Writes
results/conv_impl_update_h200.{json,png} (ms per update and the ratio to XLA's convolutions at the same
precision).

    python results/scripts/analysis/summarize_conv_impl.py

The float32 / xla run's JSON did not come back from the device (a call returns at most 8 files); its figure is the
line that run printed in the same call ("[benchmark] B=128 K=1 schedule host: 6.211 ms/update (compile 41.3 s)").
"""
from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RES = Path(__file__).resolve().parents[2]
RAW = RES / "raw" / "h200_20261224_s68_conv_impl"
PRINTED = {("float32", "xla"): {"ms_per_update": 6.211, "compile_s": 41.3, "source": "the call's printed line"}}


def main() -> None:
    rows = {}
    for f in sorted(RAW.glob("bench_*.json")):
        d = json.loads(f.read_text())
        r = d["records"][0]
        key = (d["config"]["precision"], d["config"]["conv_impl"])
        rows[key] = {"ms_per_update": r["ms_per_update"], "compile_s": r["compile_s"], "source": f.name}
        card, date, jax_version = d["device_kind"], d["date"][:10], d["versions"]["jax"]
    rows.update(PRINTED)
    out = {"card": card, "date": date, "jax": jax_version, "batch_size": 128, "schedule": "host",
           "command": "bash results/scripts/gpu/gpu_conv_impl.sh \"xla pallas_first pallas\" bfloat16 128; "
                      "bash results/scripts/gpu/gpu_conv_impl.sh \"xla pallas_first\" float32 128",
           "timing": "experiments.benchmark: median of 5 windows of 20 updates after 3 warmup calls",
           "raw": str(RAW.relative_to(RES.parent)), "records": []}
    for (prec, impl), v in sorted(rows.items()):
        base = rows[(prec, "xla")]["ms_per_update"]
        out["records"].append({"precision": prec, "conv_impl": impl, **v, "speedup_vs_xla": base / v["ms_per_update"]})
        print(f"{prec:9s} {impl:13s} {v['ms_per_update']:6.3f} ms  x{base / v['ms_per_update']:.2f} vs xla")
    dst = RES / "conv_impl_update_h200.json"
    dst.write_text(json.dumps(out, indent=1) + "\n")
    plot(out, dst.with_suffix(".png"))
    print(f"wrote {dst} and .png")


def plot(out: dict, png: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    impls = ["xla", "pallas_first", "pallas"]
    for i, prec in enumerate(("float32", "bfloat16")):
        recs = {r["conv_impl"]: r for r in out["records"] if r["precision"] == prec}
        for j, impl in enumerate(impls):
            if impl not in recs:
                continue
            x = i * 4 + j
            ms = recs[impl]["ms_per_update"]
            ax.bar(x, ms, color=("tab:gray", "tab:blue", "tab:orange")[j], label=impl if i == 1 else None)
            ax.text(x, ms + 0.08, f"{ms:.2f}", ha="center", fontsize=8)
    ax.set_xticks([1, 5], ["float32 (TF32 convs)", "bfloat16 conv trunk"])
    ax.set_ylabel("ms per AMBS update (batch 128)")
    ax.set_title(f"--conv-impl in the whole update, {out['card']}, {out['date']}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


if __name__ == "__main__":
    main()
