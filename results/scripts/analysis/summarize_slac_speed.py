"""SLAC's update before and after a change, from one `results/scripts/gpu/gpu_slac_speed.sh BEFORE` call
(`experiments.benchmark --agent slac --batch-sizes 256`, before and after alternating twice on one card, then the
after tree in bfloat16 where that file came back), with the pre-training update's profile of each side where it came
back (wall, busy, gaps). Writes results/<out>.{json,png}.

    python results/scripts/analysis/summarize_slac_speed.py [--raw DIR] [--before REV] [--change TEXT] [--out STEM]

The defaults are session 79's call (H200): before 525588e, after 879e343, the encoder's last and the decoder's first
layer as matmuls (`model.WholeInputConv`, `model.PointConvTranspose`). A "before" JSON whose git_commit is null
(trees exported before session 79 had no REVISION file) is credited to --before.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RES = Path(__file__).resolve().parents[2]
RAW = RES / "raw" / "h200_20261225_s79_slac_speed"
BEFORE = "525588e"
CHANGE = "the two whole-input layers as matmuls"
PROFILE_SIDES = ("before", "after_cond", "after", "after_cbuf")


def read(raw: Path, name: str, side: str, n: int, before: str) -> dict:
    d = json.loads((raw / f"{name}.json").read_text())
    r = d["records"][0]
    return {"side": side, "pass": n, "commit": (d["git_commit"] or before)[:7], "card": d["device_kind"],
            "date": d["date"][:10], "precision": d["config"]["precision"], "batch_size": r["batch_size"],
            "ms_per_update": r["ms_per_update"], "compile_s": r["compile_s"],
            "model_gflop_per_update": r["model_flops_per_update"] / 1e9}


def profile(raw: Path, side: str) -> dict | None:
    """The pre-training update's profile of one side (profile_slac_pretrain_<side>.json; after_cond: the after tree
    with the pre-training switch a lax.cond; after_cbuf, session 80's: with conditionals and while loops in XLA's
    command buffers), where it came back: wall, busy and gap times an update, and the gaps of 1 ms or more (session
    80: one ~2.5 ms gap an update)."""
    f = raw / f"profile_slac_pretrain_{side}.json"
    if not f.exists():
        return None
    d = json.loads(f.read_text())
    s, big = d["summary"], d["summary"]["gaps"]["buckets"][">=1000us"]
    return {"commit": (d["git_commit"] or "")[:7], "card": d["card"], "schedule": d.get("schedule", "cond"),
            "wall_ms_profiled": s["wall_ms_per_update"],
            "wall_ms_unprofiled": d["wall_ms_per_update_unprofiled"], "busy_ms": s["busy_ms_per_update"],
            "kernel_ms": s["kernel_time_ms_per_update"], "kernels": s["kernels_per_update"],
            "gap_ms": s["gaps"]["total_ms_per_update"], "gaps_ge_1ms_per_update": big["count_per_update"],
            "gaps_ge_1ms_ms": big["ms_per_update"]}


def _in_repo(path: Path) -> Path:
    path = path.resolve()
    return path.relative_to(RES.parent) if path.is_relative_to(RES.parent) else path


def parse(argv=None) -> argparse.Namespace:
    a = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    a.add_argument("--raw", type=Path, default=RAW, help="the call's folder of slac_{before,after}_{1,2}.json")
    a.add_argument("--before", default=BEFORE, help="the before commit (gpu_slac_speed.sh's argument)")
    a.add_argument("--change", default=CHANGE, help="what the after tree changed, for the figure's title")
    a.add_argument("--out", default="slac_speed_h200", help="results/<out>.json and .png")
    return a.parse_args(argv)


def main(argv=None) -> None:
    ns = parse(argv)
    recs = [read(ns.raw, f"slac_{side}_{n}", side, n, ns.before) for n in (1, 2) for side in ("before", "after")]
    if (ns.raw / "slac_after_bf16.json").exists():
        recs.append(read(ns.raw, "slac_after_bf16", "after", 3, ns.before))
    f32 = [r for r in recs if r["precision"] == "float32"]
    ms = {s: [r["ms_per_update"] for r in f32 if r["side"] == s] for s in ("before", "after")}
    ratios = [b / a for b, a in zip(ms["before"], ms["after"])]
    after = next(r["commit"] for r in recs if r["side"] == "after")
    out = {"card": recs[0]["card"], "date": recs[0]["date"], "before": ns.before[:7], "after": after,
           "change": ns.change,
           "command": f"bash results/scripts/gpu/gpu_slac_speed.sh {ns.before[:7]}  (python -m experiments.benchmark "
                      "--agent slac --batch-sizes 256 --replay-capacity 0, each side in its own tree)",
           "timing": "experiments.benchmark: median over 10 windows of 20 updates after 5 warmup calls",
           "raw": str(_in_repo(ns.raw)), "records": recs,
           "speedup_before_over_after": ratios}
    profiles = {side: p for side in PROFILE_SIDES if (p := profile(ns.raw, side))}
    if profiles:
        out["pretrain_profiles"] = profiles
    for side, p in profiles.items():
        print(f"profile {side:10s} {p['commit']} pre-training update: {p['wall_ms_unprofiled']:.2f} ms, busy "
              f"{p['busy_ms']:.2f}, gaps {p['gap_ms']:.2f} ({p['gaps_ge_1ms_per_update']:.2f} an update of >= 1 ms: "
              f"{p['gaps_ge_1ms_ms']:.2f} ms)")
    if not any(r["precision"] == "bfloat16" for r in recs):
        out["note"] = "no bfloat16 JSON came back from the call (session 79: cut by the session's device time)"
    for r in recs:
        print(f"{r['side']:6s} pass {r['pass']} {r['commit']} {r['precision']:8s} {r['ms_per_update']:.3f} ms "
              f"({r['model_gflop_per_update']:.1f} GFLOP counted)")
    print("before / after (float32): " + ", ".join(f"{x:.3f}" for x in ratios))
    dst = RES / f"{ns.out}.json"
    dst.write_text(json.dumps(out, indent=1) + "\n")
    plot(out, dst.with_suffix(".png"))
    print(f"wrote {dst} and .png")


def plot(out: dict, png: Path) -> None:
    profiles = out.get("pretrain_profiles", {})
    if profiles:
        fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.6, 3.6), gridspec_kw={"width_ratios": [5, 3]})
        plot_profiles(profiles, bx)
    else:
        fig, ax = plt.subplots(figsize=(5.6, 3.4))
    labels = []
    for i, r in enumerate(out["records"]):
        before, bf16 = r["side"] == "before", r["precision"] == "bfloat16"
        color = "tab:gray" if before else ("tab:orange" if bf16 else "tab:blue")
        label = None
        if r["pass"] == 1 or bf16:
            label = f"{r['side']} ({r['commit']}{', bfloat16' if bf16 else ''})"
        ax.bar(i, r["ms_per_update"], color=color, label=label)
        ax.text(i, r["ms_per_update"] + 0.1, f"{r['ms_per_update']:.2f}", ha="center", fontsize=8)
        labels.append(f"{r['side']}\n{'bf16' if bf16 else 'pass %d' % r['pass']}")
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_ylim(0, 1.3 * max(r["ms_per_update"] for r in out["records"]))
    ax.set_ylabel("ms per SLAC update (batch 256)")
    ratio = sum(out["speedup_before_over_after"]) / len(out["speedup_before_over_after"])
    ax.set_title(f"SLAC, {out['change']}: x{ratio:.3f} (float32)\n{out['card']}, {out['date']}", fontsize=9)
    ax.legend(fontsize=8, loc="upper center", ncol=3)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def plot_profiles(profiles: dict, ax) -> None:
    """The pre-training update per profiled side: unprofiled wall ms, the device's busy ms inside it."""
    sides = list(profiles)
    for i, side in enumerate(sides):
        p = profiles[side]
        ax.bar(i, p["wall_ms_unprofiled"], width=0.6, color="tab:gray" if side == "before" else "tab:blue",
               label="wall (unprofiled)" if i == 0 else None)
        ax.bar(i, p["busy_ms"], width=0.3, color="tab:green", label="device busy (profiled)" if i == 0 else None)
        ax.text(i, p["wall_ms_unprofiled"] + 0.1, f"{p['wall_ms_unprofiled']:.2f}", ha="center", fontsize=8)
    ax.set_xticks(range(len(sides)), [f"{s}\n{profiles[s]['commit']}, {profiles[s]['schedule']}" for s in sides],
                  fontsize=7)
    ax.set_xlim(-0.6, max(len(sides), 3) - 0.4)
    ax.set_ylim(0, 1.3 * max(p["wall_ms_unprofiled"] for p in profiles.values()))
    ax.set_ylabel("ms per pre-training update")
    ax.set_title("model pre-training update (profile_update)", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", ncol=2)


if __name__ == "__main__":
    main()
