"""results/loop_h100.json + .png from the raw files of the 2026-12-13 H100 calls (results/raw/h100_20261213/).

    python results/scripts/analysis/summarize_loop.py
"""
import json
from pathlib import Path

from loop_stats import PREAMBLE, read_csv, steady  # this folder: results/scripts

RAW = Path(__file__).resolve().parents[2] / "raw" / "h100_20261213"
OUT = Path(__file__).resolve().parents[2] / "loop_h100"
one = steady(RAW / "cheetah_run_train_full.csv", seed_phase=True)
five = steady(RAW / "cheetah_5seeds_seed0_train.csv", seed_phase=True)
walker = read_csv(RAW / "walker_walk_train.csv")
seeds5 = json.loads((RAW / "benchmark_seeds5.json").read_text())["seed_records"][0]
bench = json.loads((RAW / "benchmark.json").read_text())
b128 = next(r for r in bench["records"] if r["batch_size"] == 128 and r["fused_k"] == 1)
out = {
    "card": "NVIDIA H100 80GB HBM3 (16 host cores)", "date": "2026-12-13", "jax": "0.11.2",
    "preamble": PREAMBLE,
    "cheetah_run_1_seed": {
        "command": "python -m experiments.run --task cheetah_run --env-steps 20000 --eval-every 10000 "
                   "--checkpoint-every 0 --no-save-replay --log-dir /tmp/runs --run-name cheetah_run --no-progress "
                   "(stopped by `timeout 100` at agent step 2,084, then --resume to 20,000; gpu_min.sh)",
        **one,
        "split": "per agent step (4 env frames): env (physics + 84x84 EGL render) ~1.9 ms runs on the host while "
                 "the device computes; the host then waits ~10.7 ms for the update (+ act) of that step",
    },
    "cheetah_run_5_seeds_vmap": {
        "command": "python -m experiments.run --task cheetah_run --env-steps 8000 --seeds 5 --eval-every 0 "
                   "--eval-episodes 1 --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs "
                   "--run-name five --no-progress (seed update = vmap, the default at the time; stopped by "
                   "`timeout 220` after 7,000 env steps)",
        **five,
        "env_frames_per_s_all_seeds": 5 * five["env_frames_per_s"],
        "vs_5_sequential_single_runs": 5 * five["env_frames_per_s"] / one["env_frames_per_s"],
    },
    "vmapped_update_5_seeds_b128": {"command": json.loads((RAW / "benchmark_seeds5.json").read_text())["command"],
                                    "ms_per_call": seeds5["ms_per_call"], "ms_per_seed": seeds5["ms_per_seed_update"],
                                    "one_seed_update_ms": b128["ms_per_update"]},
    "walker_walk_seed_phase_env_frames_per_s": float(walker["fps"][1]),
    "targets": {"cheetah_env_frames_per_s": 2000, "released_pytorch_env_frames_per_s": 70,
                "multi_seed_speedup_5_seeds": 3.0},
    "verdict": (
        f"cheetah_run end to end: {one['env_frames_per_s']:.0f} env frames/s "
        f"({one['env_frames_per_s'] / 70:.1f}x the released code's ~70) against the 2,000 target: missed by "
        f"{2000 / one['env_frames_per_s']:.1f}x. Bound: the update ({b128['ms_per_update']:.2f} ms at B=128, "
        f"benchmark) + act, {one['learner_wait_ms_per_agent_step']:.1f} ms per agent step; the env is "
        f"{one['env_ms_per_agent_step']:.1f} ms and hidden behind it. 5 seeds vmapped: "
        f"{five['env_frames_per_s']:.0f} frames/s per seed, {5 * five['env_frames_per_s']:.0f} in all = "
        f"{5 * five['env_frames_per_s'] / one['env_frames_per_s']:.2f}x five sequential runs (target 3x): missed; "
        f"the vmapped update costs {seeds5['ms_per_seed_update']:.1f} ms per seed (grouped convolutions), so the "
        f"default became the unrolled update (one-seed kernels per seed), not yet measured on the GPU."),
}
OUT.with_suffix(".json").write_text(json.dumps(out, indent=2))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
names = ["released\nPyTorch", "ambs_jax\n1 seed", "ambs_jax 5 seeds\n(vmap), total"]
vals = [70, one["env_frames_per_s"], 5 * five["env_frames_per_s"]]
bars = a.bar(names, vals, color=["gray", "tab:blue", "tab:orange"])
a.axhline(2000, color="crimson", ls="--", label="target 2,000 frames/s (1 seed)")
for r, v in zip(bars, vals):
    a.annotate(f"{v:.0f}", (r.get_x() + r.get_width() / 2, v), ha="center", va="bottom")
a.set_ylabel("env frames / s (steady state)")
a.set_yscale("log")
a.set_ylim(30, 4000)
a.legend(fontsize=8)
a.set_title("cheetah_run end to end, H100", fontsize=10)
labels = ["1 seed", "5 seeds (vmap)"]
env = [one["env_ms_per_agent_step"], five["env_ms_per_agent_step"]]
learn = [one["learner_wait_ms_per_agent_step"], five["learner_wait_ms_per_agent_step"]]
b.bar(labels, env, label="env step (host: physics + render)")
b.bar(labels, learn, bottom=env, label="waiting for update + act (device)")
for i in range(2):
    b.annotate(f"{env[i]:.1f} + {learn[i]:.1f} ms", (i, env[i] + learn[i]), ha="center", va="bottom")
b.set_ylabel("ms per agent step (4 env frames)")
b.set_title("where an agent step's time goes", fontsize=10)
b.legend(fontsize=8)
fig.suptitle("ambs_jax training loop on an NVIDIA H100, 2026-12-13 (jax 0.11.2, batch 128, float32)", fontsize=10)
fig.tight_layout()
fig.savefig(OUT.with_suffix(".png"), dpi=110)
print(json.dumps(out, indent=2)[:1500])
