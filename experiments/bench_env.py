"""Agent steps per second of the mjx backend's environment alone: N worlds stepped (MJX or Warp physics, the task's
action repeat) and ray-traced (84x84, camera 0, the frame stack pushed) in one jitted call, for each task and N.

    python -m experiments.bench_env --tasks cheetah_run,walker_walk --worlds 1024,4096,8192 --out results/env_<card>.json

The programs are the ones `--env-backend mjx` trains with (`ambs_jax.envs.mjx.pool.programs`). Timing: after one
compiling call and --warmup more, the median over --windows windows of --iters back-to-back calls, blocked at
each window's end. Also prints dm-control's one-env rate for the same task when --dmc is given (rendering with
this machine's GL backend).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def time_mjx(task: str, n: int, iters: int, windows: int, warmup: int, render_overrides=None,
             physics_only: bool = False, physics: str = "jax") -> dict:
    import jax
    import jax.numpy as jnp

    from ambs_jax.envs.mjx.pool import programs
    from ambs_jax.envs.mjx.render import render_config

    t0 = time.perf_counter()
    rc = render_config(task, **(render_overrides or {}))
    if physics_only:  # the same worlds without pixels: what the render costs is the difference
        from ambs_jax.envs.mjx.env import MJXEnv

        env = MJXEnv(task, physics=physics, worlds=n)
        vreset, vstep = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
        reset = lambda keys: (vreset(keys), jnp.zeros((), jnp.uint8))  # noqa: E731

        def step(states, stacks, actions, live):
            states, r, d = vstep(states, actions)
            return states, states.t, r, d  # "stacks": something the step produced, to block on
    else:
        env, _, reset, step = programs(task, None, n, 3, rc, physics)
    states, stacks = reset(jax.random.split(jax.random.key(0), n))
    jax.block_until_ready(stacks)
    t_reset = time.perf_counter() - t0
    actions = jax.random.uniform(jax.random.key(1), (n, env.action_dim), jnp.float32, -1.0, 1.0)
    live = jnp.ones((n,), bool)
    t0 = time.perf_counter()
    states, stacks, r, d = step(states, stacks, actions, live)
    jax.block_until_ready(stacks)
    t_first = time.perf_counter() - t0
    for _ in range(warmup):
        states, stacks, r, d = step(states, stacks, actions, live)
    jax.block_until_ready(stacks)
    per_call = []
    for _ in range(windows):
        t0 = time.perf_counter()
        for _ in range(iters):
            states, stacks, r, d = step(states, stacks, actions, live)
        jax.block_until_ready(stacks)
        per_call.append((time.perf_counter() - t0) / iters)
    ms = 1e3 * float(np.median(per_call))
    # Warp's dropped-buffer bits over the timed calls: a world that overflowed stepped wrong dynamics, so a rate
    # with any is not a valid one (the contact buffer held one world's contacts until session 58)
    from ambs_jax.envs.mjx.env import overflow_names

    ovf = np.asarray(states.overflow).reshape(-1)
    bits = int(np.bitwise_or.reduce(ovf))
    return {"task": task, "worlds": n, "action_repeat": env.action_repeat, "physics": physics, "ms_per_call": ms,
            "overflow_worlds": int((ovf != 0).sum()), "overflow_bits": bits, "overflow": overflow_names(bits),
            "render": None if physics_only else dataclasses.asdict(rc),
            "agent_steps_per_s": n / (ms / 1e3), "env_steps_per_s": n * env.action_repeat / (ms / 1e3),
            "reset_compile_and_run_s": t_reset, "step_first_call_s": t_first,
            "window_ms_per_call": [1e3 * x for x in per_call]}


def time_dmc(task: str, steps: int) -> dict:
    from ambs_jax.envs import make_env

    env = make_env(task, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, done = env.step(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
        if done:
            env.reset()
    dt = time.perf_counter() - t0
    env.close()
    return {"task": task, "agent_steps_per_s": steps / dt, "action_repeat": env.action_repeat}


def plot(record: dict, path) -> None:
    """Bars per task: agent steps/s of the mjx env at each world count measured, and of one dm-control env (log
    scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys([r["task"] for r in record["mjx"]] + [r["task"] for r in record["dmc"]]))
    worlds = sorted({r["worlds"] for r in record["mjx"]})
    series = [(f"mjx, {n:,} worlds", {r["task"]: r["agent_steps_per_s"] for r in record["mjx"] if r["worlds"] == n})
              for n in worlds]
    if record["dmc"]:
        series.append(("dm-control, 1 env", {r["task"]: r["agent_steps_per_s"] for r in record["dmc"]}))
    fig, ax = plt.subplots(figsize=(1.6 * len(tasks) + 2, 4.2))
    width = 0.8 / len(series)
    for i, (label, vals) in enumerate(series):
        xs = [j + (i - (len(series) - 1) / 2) * width for j, t in enumerate(tasks) if t in vals]
        ys = [vals[t] for t in tasks if t in vals]
        bars = ax.bar(xs, ys, width, label=label, color="0.55" if label.startswith("dm-control") else f"C{i}")
        for b, y in zip(bars, ys):
            ax.text(b.get_x() + b.get_width() / 2, y * 1.08, f"{y:,.0f}", ha="center", va="bottom", fontsize=6,
                    rotation=90)
    ax.set_yscale("log")
    ax.set_xticks(range(len(tasks)), [t.replace("_", "\n", 1) for t in tasks], fontsize=8)
    ax.set_ylabel("agent steps / s (env alone)")
    ax.set_ylim(top=ax.get_ylim()[1] * 8)
    physics = "/".join(sorted({r.get("physics", "jax") for r in record["mjx"]}))  # old records: JAX physics
    variant = ", ".join(v for v in record.get("variant", "task presets").split(", ") if not v.endswith(" physics"))
    ax.set_title(f"mjx env ({physics} physics, {variant}, Warp ray tracing, 84x84) vs one dm-control env\n"
                 f"{record['device_kind']}, "
                 f"{record['date'][:10]}", fontsize=9)
    ax.legend(fontsize=7, loc="upper right", ncol=len(series))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    from ambs_jax.config import MJX_PHYSICS_CHOICES

    p = argparse.ArgumentParser(prog="python -m experiments.bench_env", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="cartpole_swingup,finger_spin,cheetah_run,walker_walk,reacher_easy,"
                                      "ball_in_cup_catch", help="comma-separated mjx tasks (default: the six)")
    p.add_argument("--worlds", default="1024,4096,8192", help="comma-separated world counts (default 1024,4096,8192)")
    p.add_argument("--iters", type=int, default=10, help="calls per timing window (default 10)")
    p.add_argument("--windows", type=int, default=3, help="timing windows; the median is reported (default 3)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls after the compiling one (default 2)")
    p.add_argument("--dmc", type=int, default=0, metavar="STEPS",
                   help="also time one dm-control env for STEPS agent steps per task (default 0: no)")
    p.add_argument("--out", default=None, help="JSON file to write, rewritten after every measurement (default: print only)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="start no new measurement after this many seconds (default: no limit); the JSON then "
                        "lists what was measured and what was skipped")
    p.add_argument("--worlds-first", action="store_true",
                   help="loop over world counts outside tasks (every task at the first count before any at the "
                        "second), so a --budget-s cut loses world counts rather than tasks")
    p.add_argument("--spp", type=int, default=None, metavar="N",
                   help="N x N rays per pixel instead of the task preset's (3): what anti-aliasing costs")
    p.add_argument("--no-shadows", action="store_true", help="render without shadow rays")
    p.add_argument("--physics-only", action="store_true",
                   help="step the worlds without rendering (the render's cost is the difference)")
    p.add_argument("--physics", choices=MJX_PHYSICS_CHOICES, default="auto",
                   help="who runs the simulator steps (experiments.run --mjx-physics): MJX's JAX implementation "
                        "(jax), MuJoCo Warp (warp), or auto (default: warp on a GPU, jax elsewhere)")
    p.add_argument("--png", default=None, help="bar plot of the results (PNG)")
    p.add_argument("--replot", metavar="JSON", default=None,
                   help="measure nothing: draw --png from a JSON this tool wrote earlier")
    return p


def _new_record(args, argv) -> dict:
    """The JSON record's header (device, date, command, versions, the variant measured), no measurements yet."""
    import jax

    dev = jax.devices()[0]
    record = {"device_kind": dev.device_kind, "platform": dev.platform, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "command": "python -m experiments.bench_env " + " ".join(argv if argv is not None else sys.argv[1:]),
              "versions": {"jax": jax.__version__}, "xla_flags": os.environ.get("XLA_FLAGS", ""), "mjx": [], "dmc": [],
              "skipped": []}
    record["variant"] = ("physics only (no render)" if args.physics_only else
                         ", ".join([f"{args.spp}x{args.spp} rays per pixel"] * (args.spp is not None)
                                   + ["no shadows"] * args.no_shadows) or "task presets")
    if args.physics != "jax":
        record["variant"] += f", {args.physics} physics"
    return record


def _measure(args, record: dict, tasks: list, worlds: list, save) -> None:
    """The mjx measurements (task x worlds, in --worlds-first order, within --budget-s), then the dm-control ones;
    `save()` after each."""
    pairs = [(t, n) for n in worlds for t in tasks] if args.worlds_first else [(t, n) for t in tasks for n in worlds]
    start = time.perf_counter()
    over = {"samples_per_pixel": args.spp, "shadows": False if args.no_shadows else None}  # None: the preset's
    for i, (task, n) in enumerate(pairs):
        if args.budget_s is not None and time.perf_counter() - start > args.budget_s:
            record["skipped"] = [{"task": t, "worlds": m} for t, m in pairs[i:]]
            print(f"[env] --budget-s {args.budget_s:.0f} s spent: {len(pairs) - i} measurements skipped", flush=True)
            break
        r = time_mjx(task, n, args.iters, args.windows, args.warmup, over, args.physics_only, args.physics)
        record["mjx"].append(r)
        print(f"[env] {task:>18s} mjx {n:>6d} worlds ({record['variant']}): {r['ms_per_call']:9.2f} ms per call = "
              f"{r['agent_steps_per_s']:12,.0f} agent steps/s (first call {r['step_first_call_s']:.1f} s, reset "
              f"{r['reset_compile_and_run_s']:.1f} s)"
              + (f"; OVERFLOW in {r['overflow_worlds']} worlds ({', '.join(r['overflow'])}): not valid"
                 * bool(r["overflow_worlds"])), flush=True)
        save()
    for task in tasks if args.dmc else []:
        if args.budget_s is not None and time.perf_counter() - start > args.budget_s + 60:
            break
        r = time_dmc(task, args.dmc)
        record["dmc"].append(r)
        print(f"[env] {task:>18s} dm-control, 1 env: {r['agent_steps_per_s']:,.0f} agent steps/s", flush=True)
        save()
    record["wall_s"] = time.perf_counter() - start


def main(argv=None) -> int:
    from ambs_jax.config import resolve_mjx_physics

    p = build_parser()
    args = p.parse_args(argv)
    if args.replot:
        if not args.png:
            p.error("--replot needs --png")
        plot(json.loads(Path(args.replot).read_text()), args.png)
        print(f"wrote {args.png}")
        return 0
    from ambs_jax.envs import ensure_gl_backend
    from ambs_jax.envs.mjx.render import warp_error

    ensure_gl_backend()
    if missing := warp_error():
        print(f"error: {missing}", file=sys.stderr)
        return 2
    worlds = [int(x) for x in args.worlds.split(",") if x.strip()]
    args.physics = resolve_mjx_physics(args.physics)  # the JSON records the simulator that ran
    record = _new_record(args, argv)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]

    def save():
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(record, indent=2))

    _measure(args, record, tasks, worlds, save)
    save()
    if args.out:
        print(f"wrote {args.out}")
    if args.png:
        plot(record, args.png)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
