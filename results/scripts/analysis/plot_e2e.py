"""cheetah_run end to end on an H100 (issue 11's second speed number): env frames/s of training, all seeds together,
for 10 seeds in one process on the mjx backend (10 worlds stepped and ray-traced on the GPU, frames straight into
the device replay) and on dm-control (10 worker processes rendering with EGL), same card, same call pair (session
57; that mjx run's ten worlds shared one world's contact buffer), and the mjx run again with the buffer sized for
its worlds on another H100 (session 61). Beside them, the same loop with 1 seed (session 15) and 3 seeds (session
21), and the authors' released PyTorch code, 1 seed alone (session 61) and 3 seeds as parallel processes on one card
(session 57). All H100 80GB HBM3. Steady state: medians over the episodes with one update per agent step (ours,
`loop_stats.steady`); for the released code, over its console's episode durations from the second learning episode
on (the first holds its start-up; 1,000 env frames an episode). Writes the PNG and a JSON naming each number's file.
usage: python results/scripts/analysis/plot_e2e.py [OUT_PREFIX (default results/e2e_cheetah_h100)]"""
import json
import statistics
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RES = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_released import read_console  # noqa: E402
from loop_stats import steady  # noqa: E402  (it puts the project root on sys.path)

from ambs_jax.logging import read_csv  # noqa: E402

S57 = "raw/h100_20261221_s57"
S61 = "raw/h100_20261222_s61"
# one loop: every seed's timing is the same
TEN = {"mjx": f"{S57}/e2e10_mjx/seed0", "dmc": f"{S57}/e2e10_dmc/seed0", "mjx_sized": f"{S61}/e2e10_mjx/seed0"}
OURS = [  # (label, train.csv, seeds, command)
    ("ambs_jax, dm-control, 1 seed (s15)", "raw/h100_20261215/e2e1_dmc/e2e1_dmc_train.csv", 1, "scripts/gpu/gpu_e2e.sh 1 150 dmc"),
    ("ambs_jax, dm-control, 3 seeds (s21)", "raw/h100_20261216_s21/cheetah_run_3seeds_100000alphalr1e3/seed0/train.csv", 3,
     "scripts/gpu/gpu_learn.sh cheetah_run 3 100000 550 --alpha-lr 1e-3 (with evaluations)"),
    ("ambs_jax, dm-control, 10 seeds (s57)", f"{TEN['dmc']}/train.csv", 10, "scripts/gpu/gpu_e2e.sh 10 330 dmc"),
    ("ambs_jax, mjx, 10 seeds (s57, one-world buffer)", f"{TEN['mjx']}/train.csv", 10, "scripts/gpu/gpu_e2e.sh 10 330 mjx"),
    ("ambs_jax, mjx, 10 seeds (s61, sized buffer)", f"{TEN['mjx_sized']}/train.csv", 10,
     "scripts/gpu/gpu_e2e.sh 10 450 mjx"),
]
RELEASED = [f"{S57}/released_cheetah_run_seed{s}.out" for s in (1, 2, 3)]
RELEASED_ONE = [f"{S61}/released_cheetah_run_seed1.out"]  # one process alone on the card, to 39K env steps


def released_steady(paths):
    """Median episode time of the parallel processes, from their console's train rows."""
    # E 1-4: the 1,000 random seed steps; E 5: its first updates (start-up); kept: E >= 6
    durations = [d for p in paths for e, _, d, _ in read_console(RES / p)["train"] if e >= 6]
    med = statistics.median(durations)
    return {"episodes": len(durations), "median_episode_s": med, "env_frames_per_s": 1000 / med}


def released_row(label, paths, cmd):
    """One process per seed (paths: their consoles), so all seeds' frames/s = seeds x one process's."""
    r = released_steady(paths)
    return {"label": label, "seeds": len(paths), "env_frames_per_s_all_seeds": len(paths) * r["env_frames_per_s"],
            "ms_per_agent_step": 4000 / r["env_frames_per_s"], "steady_episodes": r["episodes"],
            "file": [f"results/{p}" for p in paths], "command": cmd}


rows = []
for label, csv, n, cmd in OURS:
    s = steady(RES / csv)
    rows.append({"label": label, "seeds": n, "env_frames_per_s_all_seeds": s["env_frames_per_s"] * n,
                 "ms_per_agent_step": 4000 / s["env_frames_per_s"], "steady_episodes": s["episodes"],
                 "file": "results/" + csv, "command": cmd})
rows.insert(2, released_row("released PyTorch code, 3 seeds (s57)", RELEASED,
                            'scripts/gpu/gpu_released.sh 10000 535 cheetah run 4 "1 2 3" (3 processes, one card)'))
rows.insert(1, released_row("released PyTorch code, 1 seed (s61)", RELEASED_ONE,
                            "scripts/gpu/gpu_released.sh 10000 535 cheetah run 4 1"))

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(14, 4.8), gridspec_kw={"width_ratios": [1.1, 1.2]})
for j, (b, name) in enumerate([("dmc", "dm-control workers"), ("mjx", "mjx (GPU physics + ray-traced frames)"),
                               ("mjx_sized", "mjx, sized contact buffer (s61, another H100)")]):
    c = read_csv(RES / TEN[b] / "train.csv")
    ax0.plot(c["env_step"] / 1e3 - 0.5, c["fps"] * 10, marker="o", color=f"C{j}", label=f"10 seeds, {name}")
ax0.set_yscale("log")
ax0.set_xlim(0, 8.3)
ax0.set_xlabel("env steps per seed (thousand); one point an episode, at its middle")
ax0.set_ylabel("env frames / s, all 10 seeds (log)")
ax0.axvspan(0, 1, color="grey", alpha=0.12, lw=0)
ax0.axvspan(1, 2, color="grey", alpha=0.25, lw=0)
ax0.text(0.5, 45, "seed\nphase\n(mjx:\nWarp\ncompiles)", ha="center", va="bottom", fontsize=7)
ax0.text(1.5, 5.5e3, "update\ncompiles,\n250\ncatch-up\nupdates", ha="center", va="top", fontsize=7)
ax0.text(5.0, 250, "steady state: one update per agent step", ha="center", va="top", fontsize=8)
ax0.set_ylim(40, 6e3)
ax0.legend(fontsize=8, loc="upper right")
ax0.grid(alpha=0.3, which="both")
ax0.set_title("per episode (the three 10-seed runs)", fontsize=10)

colors = ["C7", "C3", "C7", "C3", "C0", "C1", "C2"]
ys = range(len(rows))
ax1.barh(ys, [q["env_frames_per_s_all_seeds"] for q in rows], color=colors)
for y, q in zip(ys, rows):
    ax1.text(q["env_frames_per_s_all_seeds"] + 8, y, f"{q['env_frames_per_s_all_seeds']:.0f}  "
             f"({q['ms_per_agent_step']:.1f} ms per agent step)", va="center", fontsize=8)
ax1.set_yticks(list(ys), [q["label"] for q in rows], fontsize=9)
ax1.invert_yaxis()
ax1.set_xlim(0, 1.6 * max(q["env_frames_per_s_all_seeds"] for q in rows))
ax1.set_xlabel("env frames / s, all seeds, steady state (median over episodes)")
ax1.set_title("steady state", fontsize=10)
fig.suptitle("cheetah_run end to end on an H100 80GB HBM3, AMBS, batch 128, one update per agent step (action "
             "repeat 4)\nsessions 15, 21, 57 and 61 (2026-12-15 to 12-22): jax 0.11.2; mjx: mujoco 4.0.1, mujoco-mjx "
             "3.17.0, warp-lang 1.18.0\nsession 57's mjx run: ten worlds sharing one world's contact buffer "
             "(session 58); session 61's: sized for the ten, no overflow", fontsize=10)
fig.tight_layout()
prefix = Path(sys.argv[1]) if len(sys.argv) > 1 else RES / "e2e_cheetah_h100"
fig.savefig(prefix.with_suffix(".png"), dpi=110)
summary = {"what": __doc__.split("\nusage")[0], "rows": rows,
           "ten_seed_timing": {b: json.loads((RES / TEN[b] / "timing.json").read_text()) for b in TEN}}
prefix.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
for q in rows:
    print(f"{q['label']:48s} {q['env_frames_per_s_all_seeds']:7.1f} frames/s  {q['ms_per_agent_step']:6.1f} ms/step")
