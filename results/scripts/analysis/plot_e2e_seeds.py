"""Issue 74 step 5 (session 74): cheetah_run end to end with 1, 5 and 10 seeds in one process on the dm-control
backend, all three on one H100 in one session (the 1- and 5-seed runs in one device call, the 10-seed run in the
next, on the same warm machine). Per run: steady-state env frames/s of all seeds (median over the six episodes with
one update per agent step), the host's ms per agent step split into env (stepping and rendering every seed's env in
its worker process) and learner wait (act + update), the seed-phase episode's env ms (no update running), and the
catch-up episode's wall time (the N-seed update's compile + 250 updates). Beside them, the benchmark's unrolled
N-seed update alone (session 65, another H100: `python -m experiments.benchmark --schedules host --seeds 1,2,5,10
--seed-strategies unroll`) and the issue's targets. Writes results/e2e_seeds_h100.{png,json}.
usage: python results/scripts/analysis/plot_e2e_seeds.py
"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

RES = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from loop_stats import PREAMBLE, steady  # noqa: E402  (it puts the project root on sys.path)

from ambs_jax.logging import read_csv  # noqa: E402

RAW = "raw/h100_20261224_s74_e2e"
BENCH = "raw/h100_20261223_s65_bf16/seeds_float32.json"
SEEDS = (1, 5, 10)
COMMANDS = {1: "bash results/scripts/gpu/gpu_e2e.sh 1 190 dmc", 5: "bash results/scripts/gpu/gpu_e2e.sh 5 330 dmc",
            10: "bash results/scripts/gpu/gpu_e2e.sh 10 420 dmc"}
TARGETS = {"one_seed_env_frames_per_s": 1000, "ten_seeds_ms_per_seed_update": 2.5}


def run_dir(n: int) -> Path:
    return RES / RAW / f"e2e{n}_dmc" / ("" if n == 1 else "seed0")  # one loop: every seed's timing is the same


def row(n: int, bench: dict) -> dict:
    """One run's numbers (per agent step = one step of every seed's env, one update of every seed)."""
    d = run_dir(n)
    s, c = steady(d / "train.csv"), read_csv(d / "train.csv")
    timing = json.loads((d / "timing.json").read_text())
    seed_phase = c["n_updates"] == 0
    env, learn = s["env_ms_per_agent_step"], s["learner_wait_ms_per_agent_step"]
    return {"seeds": n, "env_frames_per_s_all_seeds": n * s["env_frames_per_s"], "steady_episodes": s["episodes"],
            "env_ms_per_agent_step": env, "learner_wait_ms_per_agent_step": learn,
            "ms_per_agent_step": env + learn, "ms_per_seed_agent_step": (env + learn) / n,
            "learner_wait_ms_per_seed": learn / n,
            # the one seed-phase episode (--seed-steps 250): the envs alone, no update running
            "seed_phase_env_ms_per_agent_step": float(np.median(c["env_ms"][seed_phase])),
            "catchup_episode_s": float(c["wall_time"][1] - c["wall_time"][0]),
            "benchmark_update_ms_per_call": bench[n]["ms_per_call"], "benchmark_compile_s": bench[n]["compile_s"],
            "device": timing["device"], "file": f"results/{RAW}/e2e{n}_dmc/", "command": COMMANDS[n]}


def plot(rows: list, out: Path) -> None:
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4.8))
    n = np.array([r["seeds"] for r in rows])
    fps = np.array([r["env_frames_per_s_all_seeds"] for r in rows])
    ax0.plot(n, fps, "o-", color="C0", label="measured (steady state, all seeds)")
    ax0.plot(n, fps[0] * n, "--", color="C7", label="N x one seed (linear scaling)")
    ax0.axhline(TARGETS["one_seed_env_frames_per_s"], color="C3", ls=":", label="target: one seed 1,000")
    for x, y in zip(n, fps):
        ax0.annotate(f"{y:.0f}", (x, y), textcoords="offset points", xytext=(6, -12), fontsize=9)
    ax0.set_xticks(n)
    ax0.set_xlim(0.5, 11)
    ax0.set_xlabel("seeds in one process")
    ax0.set_ylabel("env frames / s, all seeds")
    ax0.set_ylim(0, 1.15 * fps[0] * n[-1])
    ax0.legend(fontsize=8, loc="upper left")
    ax0.grid(alpha=0.3)
    ax0.set_title("throughput", fontsize=10)
    x = np.arange(len(rows))
    env = np.array([r["env_ms_per_agent_step"] for r in rows]) / n
    learn = np.array([r["learner_wait_ms_per_agent_step"] for r in rows]) / n
    ax1.bar(x, learn, color="C1", label="learner wait (act + update)")
    ax1.bar(x, env, bottom=learn, color="C2", label="env (worker processes, EGL render)")
    ax1.plot(x, [r["benchmark_update_ms_per_call"] / r["seeds"] for r in rows], "k_", ms=40, mew=2,
             label="the N-seed update alone (benchmark, s65)")
    ax1.axhline(TARGETS["ten_seeds_ms_per_seed_update"], color="C3", ls=":", label="target: 10 seeds 2.5 ms")
    for i, r in enumerate(rows):
        ax1.text(i, env[i] + learn[i] + 0.15, f"{r['ms_per_seed_agent_step']:.2f}", ha="center", fontsize=9)
    ax1.set_xticks(x, [f"{r['seeds']} seed{'s' if r['seeds'] > 1 else ''}" for r in rows])
    ax1.set_ylabel("host ms per agent step, per seed")
    ax1.set_ylim(0, 11)
    ax1.legend(fontsize=8, loc="upper right")
    ax1.grid(alpha=0.3, axis="y")
    ax1.set_title("where an agent step goes (per seed)", fontsize=10)
    fig.suptitle(f"cheetah_run end to end, AMBS, batch 128, float32, dm-control backend, one {rows[0]['device']} "
                 "(session 74, 2026-12-24, jax 0.11.2)\nN seeds cost N updates: one seed's update fills the card",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)


def main() -> None:
    bench = {r["n_seeds"]: r for r in json.loads((RES / BENCH).read_text())["seed_records"]}
    rows = [row(n, bench) for n in SEEDS]
    out = RES / "e2e_seeds_h100"
    plot(rows, out)
    summary = {"what": __doc__.split("\nusage")[0], "card": rows[0]["device"], "date": "2026-12-24",
               "commit": "82683a7 (the device's checkout, working tree clean)", "setup": PREAMBLE,
               "benchmark_file": f"results/{BENCH}", "targets": TARGETS, "rows": rows}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
    for r in rows:
        print(f"{r['seeds']:2d} seeds: {r['env_frames_per_s_all_seeds']:6.1f} frames/s; per agent step env "
              f"{r['env_ms_per_agent_step']:5.2f} ms (seed phase {r['seed_phase_env_ms_per_agent_step']:5.2f}), "
              f"learner {r['learner_wait_ms_per_agent_step']:5.2f} ms (update alone "
              f"{r['benchmark_update_ms_per_call']:5.2f}); catch-up episode {r['catchup_episode_s']:5.1f} s")


if __name__ == "__main__":
    main()
