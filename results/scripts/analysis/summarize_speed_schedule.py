"""Issue 74 step 2 on one H100 (session 64): the update before and after the exact changes, from the JSONs that
`results/scripts/gpu/gpu_speed_schedule.sh 1|2` and a third call (batch 256 / 512, two short training runs)
returned. Writes results/speed_schedule_h100.{json,csv,png}.

    python results/scripts/analysis/summarize_speed_schedule.py
"""
from __future__ import annotations

import csv
import json
import os

RAW = "results/raw/h100_20261222_s64_speed"
OUT = "results/speed_schedule_h100"
BASE = "fed8fe7"  # the commit before the change (.base/ in the device calls)
AFTER = "f5aa0af"  # the change (learner.due_at, the fused shift, flat optimisers)


def _load(name):
    with open(os.path.join(RAW, name)) as f:
        return json.load(f)


def _recs(name):
    r = _load(name)
    return r, [x for x in r["records"] if x["fused_k"] == 1]


def rows() -> list[dict]:
    out = []

    def add(agent, variant, name, schedule=None, batch=128, commit=AFTER, xla=""):
        r, recs = _recs(name)
        for x in recs:
            if x["batch_size"] == batch and (schedule is None or x.get("schedule", "cond") == schedule):
                out.append({"agent": agent, "variant": variant, "batch_size": batch, "schedule": x.get("schedule", "cond"),
                            "ms_per_update": round(x["ms_per_update"], 3), "xla_flags": xla or r["config"].get("xla_flags", ""),
                            "commit": commit, "file": f"{RAW}/{name}", "date": r["date"], "card": r["device_kind"],
                            "command": r["command"]})

    add("ambs", "before (lax.cond schedule, 4 pad + crop)", "call1/before_ambs.json", commit=BASE)
    add("ambs", "fused shift, lax.cond schedule", "call1/after_ambs.json", "cond")
    add("ambs", "fused shift, masked schedule", "call1/after_ambs.json", "mask")
    add("ambs", "fused shift, host-chosen schedule", "call1/after_ambs.json", "host")
    add("ambs", "host schedule + flat optimisers", "call1/after_ambs_flat.json", "host")
    add("drq", "before (lax.cond schedule, 4 pad + crop)", "call1/before_drq.json", commit=BASE)
    add("drq", "fused shift, lax.cond schedule", "call1/after_drq.json", "cond")
    add("drq", "fused shift, host-chosen schedule", "call1/after_drq.json", "host")
    for i, what in ((1, "command buffers off"), (2, "command buffers + CONDITIONAL, WHILE"),
                    (3, "graph min size 1")):
        for sch in ("host", "cond"):
            add("ambs", f"{what}, {sch} schedule", f"call2/after_ambs_xla{i}.json", sch)
    add("ambs", "host schedule, default flags (second run, drift check)", "call2/after_ambs_again.json", "host")
    for b in (256, 512):
        for sch in ("cond", "host"):
            add("ambs", f"fused shift, {'lax.cond' if sch == 'cond' else 'host-chosen'} schedule",
                "call3/after_ambs_b256_512.json", sch, batch=b)
    return out


def loop_rows() -> list[dict]:
    """Steady-state episodes (one update per agent step) of the two 12,000-env-step cheetah_run runs."""
    out = []
    for sch in ("cond", "host"):
        with open(os.path.join(RAW, f"call3/e2e_train_{sch}.csv")) as f:
            eps = [r for r in csv.DictReader(f) if r["n_updates"] == "250"]
        fps = sorted(float(r["fps"]) for r in eps)
        out.append({"schedule": sch, "episodes": len(eps), "median_env_frames_per_s": fps[len(fps) // 2],
                    "median_learner_ms_per_agent_step": sorted(float(r["learner_ms"]) for r in eps)[len(eps) // 2],
                    "median_env_ms_per_agent_step": sorted(float(r["env_ms"]) for r in eps)[len(eps) // 2],
                    "file": f"{RAW}/call3/e2e_train_{sch}.csv",
                    "command": f"python -m experiments.run --task cheetah_run --env-steps 12000 --seed-steps 1000 "
                               f"--eval-every 0 --no-video --checkpoint-every 0 --update-schedule {sch}"})
    return out


def fixed_part(rs: list[dict], schedule: str) -> dict:
    """Least-squares line ms = a + b * batch over batch 128 / 256 / 512 (the default flags' rows)."""
    pts = [(r["batch_size"], r["ms_per_update"]) for r in rs if r["agent"] == "ambs" and r["schedule"] == schedule
           and r["variant"].startswith("fused shift") and not r["xla_flags"]]
    n = len(pts)
    mx, my = sum(p[0] for p in pts) / n, sum(p[1] for p in pts) / n
    b = sum((x - mx) * (y - my) for x, y in pts) / sum((x - mx) ** 2 for x, _ in pts)
    return {"schedule": schedule, "points": pts, "intercept_ms": round(my - b * mx, 3),
            "ms_per_sample": round(b, 5)}


def plot(rs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = [r for r in rs if r["batch_size"] == 128]
    labels = [f"{r['agent'].upper()}: {r['variant']}" for r in sel]
    colors = ["#999999" if r["commit"] == BASE else ("#2a7ab9" if r["schedule"] == "host" else "#e08a2c")
              for r in sel]
    fig, ax = plt.subplots(figsize=(10, 0.42 * len(sel) + 1.6))
    y = range(len(sel))[::-1]
    ax.barh(list(y), [r["ms_per_update"] for r in sel], color=colors)
    for yi, r in zip(y, sel):
        ax.text(r["ms_per_update"] + 0.08, yi, f"{r['ms_per_update']:.2f}", va="center", fontsize=8)
    ax.set_yticks(list(y))
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_xlabel("ms per update, batch 128, float32 (median of 10 windows of 20 updates)")
    ax.set_title("One update on one H100 (jax 0.11.2, one machine), 2026-12-22\ngrey = before (fed8fe7), "
                 "orange = lax.cond / mask schedule, blue = host-chosen schedule", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main():
    rs = rows()
    result = {"what": "issue 74 step 2: the update before / after, one H100, same machine, 2026-12-22 (session 64)",
              "before_commit": BASE, "after_commit": AFTER, "rows": rs, "loop": loop_rows(),
              "fit": [fixed_part(rs, "cond"), fixed_part(rs, "host")]}
    with open(OUT + ".json", "w") as f:
        json.dump(result, f, indent=2)
    with open(OUT + ".csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rs[0]))
        w.writeheader()
        w.writerows(rs)
    plot(rs, OUT + ".png")
    for r in rs:
        print(f"{r['agent']:5} B={r['batch_size']:3} {r['ms_per_update']:7.3f}  {r['variant']}")
    for r in result["loop"]:
        print(r)
    for r in result["fit"]:
        print(r)


if __name__ == "__main__":
    main()
