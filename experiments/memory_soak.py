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


def summarise(samples, warmup: int, block: int, key: int = 2) -> dict:
    """Post-warm-up statistics of column `key`: a least-squares slope over all samples, and the median of each
    `block` env steps (checkpoints and evaluations make short transient bumps; a leak moves the medians)."""
    import numpy as np

    post = [s for s in samples if s[1] >= warmup and s[key] is not None]
    if len(post) < 3:
        return {"post_warmup_samples": len(post)}
    x = np.array([s[1] for s in post], float)
    y = np.array([s[key] for s in post], float)
    slope, icpt = np.polyfit(x, y, 1) if np.ptp(x) > 0 else (0.0, float(y.mean()))
    blocks = []
    for lo in range(warmup, int(x.max()) + 1, block):
        sel = (x >= lo) & (x < lo + block)
        if sel.sum() >= 3:
            blocks.append({"env_steps": [lo, lo + block], "samples": int(sel.sum()), "median_mb": float(np.median(y[sel])),
                           "max_mb": float(y[sel].max())})
    med = np.array([b["median_mb"] for b in blocks])
    centres = np.array([b["env_steps"][0] + block / 2 for b in blocks])
    med_slope = float(np.polyfit(centres, med, 1)[0] * 1e4) if len(blocks) >= 2 else None
    return {"post_warmup_samples": len(post), "start_mb": float(y[0]), "end_mb": float(y[-1]),
            "min_mb": float(y.min()), "max_mb": float(y.max()),
            "slope_mb_per_10k_env_steps": float(slope * 1e4), "fit_intercept_mb": float(icpt),
            "env_step_range": [int(x[0]), int(x[-1])],
            "block_medians": blocks,
            "block_median_slope_mb_per_10k_env_steps": med_slope,
            "block_median_growth_mb": float(med[-1] - med[0]) if len(blocks) else None,
            "block_median_range_mb": float(np.ptp(med)) if len(blocks) else None}


def verdict(host: dict) -> str | None:
    """flat: the per-block medians after warm-up move by less than max(20 MB, 2% of RSS), first to last and overall."""
    if host.get("block_median_growth_mb") is None or len(host["block_medians"]) < 2:
        return None
    tol = max(20.0, 0.02 * host["block_medians"][-1]["median_mb"])
    if abs(host["block_median_growth_mb"]) < tol and host["block_median_range_mb"] < tol:
        return "flat"
    return "growing" if host["block_median_growth_mb"] > 0 else "shrinking"


def analyse(out: dict) -> dict:
    """Fill the summary fields of a soak record from its samples (those taken while train() ran)."""
    end = out.get("run_end_s")
    samples = [s for s in out["samples"] if end is None or s[0] <= end]
    warmup, block = out["warmup_env_steps"], out["block_env_steps"]
    host = summarise(samples, warmup, block, key=2)
    device = summarise(samples, warmup, block, key=3)
    out["host_rss_after_warmup"] = host
    out["device_after_warmup"] = device if "start_mb" in device else None
    out["verdict"] = verdict(host)
    return out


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
    for i, b in enumerate(summary.get("block_medians", [])):
        ax.hlines(b["median_mb"], *b["env_steps"], colors="tab:red", lw=2,
                  label="median per block" if i == 0 else None)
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


def write(out: dict, out_path: Path) -> None:
    for k in ("rss_span_after_warmup_mb", "fitted_drift_after_warmup_mb"):  # fields of an earlier version
        out.pop(k, None)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(out, indent=1))
    host, cfg = out["host_rss_after_warmup"], out["config"]
    slope = host.get("slope_mb_per_10k_env_steps")
    growth = host.get("block_median_growth_mb")
    title = (f"memory soak: synthetic task, {cfg['env_steps']:,} env steps, batch {cfg['batch_size']}, "
             f"{out['machine']['backend']} ({out['machine']['cpu']})\n"
             + ("" if slope is None else f"after warm-up: fit {slope:+.1f} MB / 10K env steps, per-"
                f"{out['block_env_steps'] // 1000}K medians moved {growth:+.1f} MB -> {out['verdict']}"))
    marks = sorted({*range(cfg["eval_every"] or cfg["env_steps"], cfg["env_steps"] + 1, cfg["eval_every"] or cfg["env_steps"]),
                    *range(cfg["checkpoint_every"] or cfg["env_steps"], cfg["env_steps"] + 1,
                           cfg["checkpoint_every"] or cfg["env_steps"])})
    end = out.get("run_end_s")
    plot(out_path.with_suffix(".png"), [s for s in out["samples"] if end is None or s[0] <= end],
         out["warmup_env_steps"], host, title, marks)
    print(json.dumps({k: out[k] for k in ("wall_s", "device_after_warmup", "verdict")}
                     | {"host_rss_after_warmup": {k: v for k, v in host.items() if k != "block_medians"}}, indent=1))
    print(f"wrote {out_path} and {out_path.with_suffix('.png')}")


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
    p.add_argument("--reanalyse", metavar="JSON", help="recompute the summary and plot of a saved soak, no run")
    args = p.parse_args(argv)
    if args.reanalyse:
        out = json.loads(Path(args.reanalyse).read_text())
        if "run_end_s" not in out:  # records before run_end_s: the last sample was taken after train() returned
            out["run_end_s"] = out["samples"][-2][0]
        out.setdefault("block_env_steps", out["config"]["checkpoint_every"] or 10_000)
        write(analyse(out), Path(args.reanalyse))
        return 0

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
        run_end_s = round(time.time() - sampler.t0, 2)  # samples after this (teardown) are left out of the fit
        sampler.stop()
    wall = time.time() - t0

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
        "run_end_s": run_end_s,
        "warmup_env_steps": args.warmup,
        "block_env_steps": args.checkpoint_every or 10_000,
        "sample_interval_s": args.interval,
        "samples_columns": ["wall_s", "env_step", "rss_mb", "device_mb"],
        "samples": sampler.samples,
    }
    analyse(out)
    write(out, Path(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
