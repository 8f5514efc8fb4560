"""Memory soak: does host (and device) memory stay flat over a long training run?

    python -m experiments.memory_soak                      # 50,000 env steps, synthetic task, tiny learner
    python -m experiments.memory_soak --env-steps 200000 --out results/memory_soak_gpu.json --full-size

Runs the real host loop (`ambs_jax.training.train`: updates, replay inserts, evaluations with gifs, orbax
checkpoints with the replay, CSV/TensorBoard logging) on the rendering-free synthetic pixel task. A background
thread samples every `--interval` seconds: wall time, the newest env step in train.csv, the process RSS
(psutil) and, where the backend reports it, the device's bytes in use (`memory_stats()`; None on the CPU
backend, where device memory is host memory and so inside RSS).

The replay is allocated (and its pages touched) once at start, so a filling buffer does not show as growth.
After `--warmup` env steps (the first evaluation and checkpoint allocate their workspaces once) the RSS should be
flat: the JSON reports a least-squares slope in MB per 10,000 env steps over the post-warm-up samples, the
start/end/max RSS after warm-up, and `results/...png` plots RSS against env steps.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def last_env_step(csv_path: Path) -> int:
    """The env_step of the last complete row of train.csv (0 if none yet); reads only the file's tail."""
    try:
        with open(csv_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 4096))
            lines = f.read().decode(errors="replace").splitlines()
    except FileNotFoundError:
        return 0
    for line in reversed(lines):
        head = line.split(",", 1)[0]
        if head.isdigit():
            return int(head)
    return 0


class Sampler(threading.Thread):
    def __init__(self, csv_path: Path, interval: float):
        super().__init__(daemon=True)
        import jax
        import psutil

        self.proc = psutil.Process()
        self.device = jax.devices()[0]
        self.csv_path = csv_path
        self.interval = interval
        self.samples: list[list] = []  # [wall_s, env_step, rss_mb, device_mb or None]
        self._halt = threading.Event()
        self.t0 = time.time()

    def device_mb(self):
        try:
            stats = self.device.memory_stats()
        except Exception:  # noqa: BLE001  (backends without memory stats)
            return None
        if not stats or "bytes_in_use" not in stats:
            return None
        return stats["bytes_in_use"] / 2**20

    def sample(self):
        self.samples.append([round(time.time() - self.t0, 2), last_env_step(self.csv_path),
                             round(self.proc.memory_info().rss / 2**20, 2), self.device_mb()])

    def run(self):
        while not self._halt.wait(self.interval):
            self.sample()

    def stop(self):
        self._halt.set()
        self.join()
        self.sample()


def summarise(samples, warmup: int, key: int = 2) -> dict:
    import numpy as np

    post = [s for s in samples if s[1] >= warmup and s[key] is not None]
    if len(post) < 3:
        return {"post_warmup_samples": len(post)}
    x = np.array([s[1] for s in post], float)
    y = np.array([s[key] for s in post], float)
    slope, icpt = np.polyfit(x, y, 1) if np.ptp(x) > 0 else (0.0, float(y.mean()))
    return {"post_warmup_samples": len(post), "start_mb": float(y[0]), "end_mb": float(y[-1]),
            "min_mb": float(y.min()), "max_mb": float(y.max()),
            "slope_mb_per_10k_env_steps": float(slope * 1e4), "fit_intercept_mb": float(icpt),
            "env_step_range": [int(x[0]), int(x[-1])]}


def plot(out_png: Path, samples, warmup: int, summary: dict, title: str, marks: list[int]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 4.5))
    x = np.array([s[1] for s in samples])
    ax.plot(x, [s[2] for s in samples], ".-", ms=3, lw=0.8, label="host RSS")
    dev = [s[3] for s in samples]
    if any(d is not None for d in dev):
        ax.plot(x, [np.nan if d is None else d for d in dev], ".-", ms=3, lw=0.8, label="device bytes in use")
    if "slope_mb_per_10k_env_steps" in summary:
        xs = np.array(summary["env_step_range"], float)
        ax.plot(xs, summary["fit_intercept_mb"] + summary["slope_mb_per_10k_env_steps"] * xs / 1e4, "k--", lw=1,
                label=f"fit after warm-up: {summary['slope_mb_per_10k_env_steps']:+.2f} MB / 10K env steps")
    ax.axvspan(0, warmup, color="0.9", label="warm-up")
    for m in marks:
        ax.axvline(m, color="0.7", lw=0.6, ls=":")
    ax.set_xlabel("env steps (newest train.csv row)")
    ax.set_ylabel("MB")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


def machine() -> dict:
    import jax

    d = jax.devices()[0]
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import psutil

    return {"host": platform.node(), "platform": platform.platform(), "cpu": cpu, "cpu_count": os.cpu_count(),
            "ram_gb": round(psutil.virtual_memory().total / 2**30, 1), "python": platform.python_version(),
            "jax": jax.__version__, "backend": jax.default_backend(), "device": d.device_kind}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.memory_soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-steps", type=int, default=50_000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed-steps", type=int, default=1000)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=2)
    p.add_argument("--checkpoint-every", type=int, default=10_000)
    p.add_argument("--episode-agent-steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=10_000, help="env steps excluded from the fit (default 10,000)")
    p.add_argument("--interval", type=float, default=2.0, help="seconds between samples")
    p.add_argument("--full-size", action="store_true", help="the real network widths (default: tiny widths)")
    p.add_argument("--log-dir", default=None, help="run directory root (default: a temporary directory)")
    p.add_argument("--out", default="results/memory_soak_cpu.json")
    args = p.parse_args(argv)

    from ambs_jax import training
    from ambs_jax.config import LearnerConfig, RunConfig

    learner = LearnerConfig() if args.full_size else LearnerConfig(num_filters=8, hidden_dim=32,
                                                                   model_hidden_dim=32, meta_hidden_dim=16)
    log_dir = args.log_dir or tempfile.mkdtemp(prefix="memory_soak_")
    cfg = RunConfig(task="synthetic", seed=0, env_steps=args.env_steps, batch_size=args.batch_size,
                    seed_steps=args.seed_steps, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                    checkpoint_every=args.checkpoint_every, episode_agent_steps=args.episode_agent_steps,
                    log_dir=log_dir, run_name="soak", learner=learner)
    run_dir = Path(log_dir) / "soak"
    sampler = Sampler(run_dir / "train.csv", args.interval)
    sampler.sample()
    sampler.start()
    t0 = time.time()
    try:
        training.train(cfg, progress=False, quiet=False)
    finally:
        sampler.stop()
    wall = time.time() - t0

    samples = sampler.samples
    host = summarise(samples, args.warmup, key=2)
    device = summarise(samples, args.warmup, key=3)
    slope = host.get("slope_mb_per_10k_env_steps")
    span = (host["max_mb"] - host["min_mb"]) if "max_mb" in host else None
    # flat: the fitted drift over the whole post-warm-up span is under 2% of the RSS (and under 20 MB)
    drift = None if slope is None else abs(slope) * (host["env_step_range"][1] - host["env_step_range"][0]) / 1e4
    flat = drift is not None and drift < min(20.0, 0.02 * host["end_mb"])
    marks = sorted({*range(args.eval_every, args.env_steps + 1, args.eval_every or args.env_steps),
                    *range(args.checkpoint_every, args.env_steps + 1, args.checkpoint_every or args.env_steps)})
    from ambs_jax import replay

    out = {
        "machine": machine(),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m experiments.memory_soak " + " ".join(sys.argv[1:] if argv is None else argv),
        "config": {"env_steps": cfg.env_steps, "batch_size": cfg.batch_size, "seed_steps": cfg.seed_steps,
                   "eval_every": cfg.eval_every, "eval_episodes": cfg.eval_episodes,
                   "checkpoint_every": cfg.checkpoint_every, "episode_agent_steps": cfg.episode_agent_steps,
                   "learner": "full size" if args.full_size else "tiny widths (8 filters, 32 hidden)",
                   "replay_mb": replay.nbytes(cfg.env_steps // 2 + 1, (84, 84, 3), 6, cfg.episode_agent_steps) / 2**20},
        "wall_s": round(wall, 1),
        "warmup_env_steps": args.warmup,
        "sample_interval_s": args.interval,
        "samples_columns": ["wall_s", "env_step", "rss_mb", "device_mb"],
        "samples": samples,
        "host_rss_after_warmup": host,
        "device_after_warmup": device if "start_mb" in device else None,
        "rss_span_after_warmup_mb": span,
        "fitted_drift_after_warmup_mb": drift,
        "verdict": None if slope is None else ("flat" if flat else "growing"),
    }
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(out, indent=1))
    title = (f"memory soak: synthetic task, {cfg.env_steps:,} env steps, batch {cfg.batch_size}, "
             f"{out['machine']['backend']} ({out['machine']['device']})\nslope after warm-up "
             f"{slope if slope is None else f'{slope:+.2f}'} MB / 10K env steps -> {out['verdict']}")
    plot(out_path.with_suffix(".png"), samples, args.warmup, host, title, marks)
    print(json.dumps({k: out[k] for k in ("wall_s", "host_rss_after_warmup", "device_after_warmup",
                                          "fitted_drift_after_warmup_mb", "verdict")}, indent=1))
    print(f"wrote {out_path} and {out_path.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
