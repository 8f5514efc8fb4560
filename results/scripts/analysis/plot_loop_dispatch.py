"""Issue 74 (session 75): does dispatching an agent step's update before the host waits for that step's actions
(2161ac2) make the loop faster? cheetah_run end to end, one seed, dm-control backend, float32, batch 128, on one
H100 in one warm session: the tree before the change (6c99ed9, `E2E_TREE=.base`) and after it (10a43a3), run as
two pairs in opposite orders (pass 1: before, after; pass 2: after, before). Per run: steady-state env frames/s
and the host's ms per agent step split into env and learner wait (medians over the six episodes with one update
per agent step). Writes results/loop_dispatch_h100.{png,json}.
usage: python results/scripts/analysis/plot_loop_dispatch.py
"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RES = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from loop_stats import PREAMBLE, steady  # noqa: E402

RAW = "raw/h100_20261224_s75_loop"
TREES = {"before": ("e2e1_dmc_base", "6c99ed9", "E2E_TREE=.base bash results/scripts/gpu/gpu_e2e.sh 1 190 dmc"),
         "after": ("e2e1_dmc", "10a43a3", "bash results/scripts/gpu/gpu_e2e.sh 1 190 dmc")}
PASSES = {"pass1": ("before", "after"), "pass2": ("after", "before")}  # the order each pass ran them in


def row(pass_name: str, order: int, tree: str) -> dict:
    name, commit, command = TREES[tree]
    d = RES / RAW / pass_name / name
    s = steady(d / "train.csv")
    device = json.loads((d / "timing.json").read_text())["device"]
    return {"pass": pass_name, "order_in_pass": order, "tree": tree, "commit": commit, "device": device,
            **s, "ms_per_agent_step": s["env_ms_per_agent_step"] + s["learner_wait_ms_per_agent_step"],
            "file": f"results/{RAW}/{pass_name}/{name}/", "command": command}


def plot(rows: list, out: Path) -> None:
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.6))
    labels = [f"{r['pass']}\n#{r['order_in_pass']} {r['tree']}" for r in rows]
    colors = ["C0" if r["tree"] == "before" else "C1" for r in rows]
    fps = [r["env_frames_per_s"] for r in rows]
    ax0.bar(range(len(rows)), fps, color=colors)
    for i, v in enumerate(fps):
        ax0.text(i, v + 5, f"{v:.0f}", ha="center", fontsize=9)
    ax0.set_xticks(range(len(rows)), labels, fontsize=8)
    ax0.set(ylabel="env frames / s (steady state)", title="throughput (blue: before, orange: after)")
    env = [r["env_ms_per_agent_step"] for r in rows]
    learn = [r["learner_wait_ms_per_agent_step"] for r in rows]
    ax1.bar(range(len(rows)), learn, color="C1", alpha=0.8, label="learner wait (act + update)")
    ax1.bar(range(len(rows)), env, bottom=learn, color="C2", label="env (worker process, EGL render)")
    for i, r in enumerate(rows):
        ax1.text(i, r["ms_per_agent_step"] + 0.15, f"{r['ms_per_agent_step']:.2f}", ha="center", fontsize=9)
    ax1.set_xticks(range(len(rows)), labels, fontsize=8)
    ax1.set(ylabel="host ms per agent step", title="where an agent step goes", ylim=(0, 14))
    ax1.legend(fontsize=8, loc="upper right")
    fig.suptitle(f"cheetah_run, one seed, AMBS, batch 128, float32, dm-control backend, one {rows[0]['device']} "
                 "(session 75, 2026-12-24)\nthe update dispatched before the host waits for the actions (after) "
                 "against the order before it", fontsize=10)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)


def main() -> None:
    rows = [row(p, i + 1, tree) for p, order in PASSES.items() for i, tree in enumerate(order)]
    ms = {(r["pass"], r["tree"]): r["ms_per_agent_step"] for r in rows}
    ratio = {p: ms[p, "after"] / ms[p, "before"] for p in PASSES}
    out = RES / "loop_dispatch_h100"
    plot(rows, out)
    summary = {"what": __doc__.split("\nusage")[0], "card": rows[0]["device"], "date": "2026-12-24",
               "commit": "10a43a3 (the device's checkout, working tree clean; .base = git archive 6c99ed9)",
               "setup": PREAMBLE + " .base", "ms_per_agent_step_after_over_before": ratio, "rows": rows}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
    for r in rows:
        print(f"{r['pass']} #{r['order_in_pass']} {r['tree']:6s}: {r['env_frames_per_s']:6.1f} frames/s; env "
              f"{r['env_ms_per_agent_step']:5.2f} + learner {r['learner_wait_ms_per_agent_step']:5.2f} = "
              f"{r['ms_per_agent_step']:5.2f} ms per agent step")
    print("after / before, ms per agent step:", {p: round(v, 3) for p, v in ratio.items()})


if __name__ == "__main__":
    main()
