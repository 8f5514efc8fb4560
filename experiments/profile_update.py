"""Profile N jitted updates (`ambs_jax.learner.update`) with `jax.profiler` and summarise the trace (issue 74).

    python -m experiments.profile_update --batch-size 128 --updates 20 --out results/profile_<card>.json
    python -m experiments.profile_update --agent drq --trace-dir /tmp/prof_drq      # keep the trace somewhere known
    python -m experiments.profile_update --agent slac --batch-size 256 [--slac-pretrain]  # SLAC's (model step alone)

Builds the learner state of `ambs_jax.config.agent_config(agent)` for cheetah_run's shapes (uint8 obs 84 x 84 x 9,
6-d actions) and one synthetic batch, compiles the update, warms up, times N updates without the profiler, then
runs N more under `jax.profiler.trace(trace_dir)` (blocking on the last state and metrics inside the trace).

The profiler writes Chrome trace-event JSON (`<trace_dir>/plugins/profile/<run>/<host>.trace.json.gz`); jaxlib
itself writes it (`ProfilerSession.stop_and_export`), no tensorboard-plugin-profile / xprof needed. The summary
(`analyze_trace`, a pure function of the loaded trace dict) takes the device's events:

    GPU  'X' events on the stream threads ("Stream #..") of the "/device:GPU:0" process: CUDA kernels, memcpys
         and memsets as CUPTI saw them ("device_events": "gpu-streams")
    CPU  no device process: the XLA CPU runtime's op events (those whose args carry "hlo_op") on the host
         threads ("device_events": "cpu-host-ops"); their threads run concurrently, so busy = union of all

and reports events per update, busy time (the union of the events' intervals) against the measured wall time,
the ten costliest kernels by total time, and the idle gaps between consecutive busy intervals. The actor and
target updates run every 2nd update (a lax.cond), so use an even --updates for a per-update average of both.
"""
from __future__ import annotations

import argparse
import collections
import datetime
import glob
import gzip
import json
import os
import re
import shlex
import sys
import tempfile
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

from ambs_jax import agents, learner  # noqa: E402
from ambs_jax.config import AGENTS, agent_config  # noqa: E402
from experiments.benchmark import ACTION_DIM, OBS_SHAPE, TINY_SLAC, update_batch  # noqa: E402
from experiments.timing import git_commit  # noqa: E402

TINY_NET = dict(num_filters=8, hidden_dim=32, model_hidden_dim=32, meta_hidden_dim=16)  # tests only
# rows the trace viewer derives from the stream events (they would count every kernel twice)
DERIVED_LINES = ("xla modules", "xla ops", "steps", "framework", "tensorflow", "source code", "launch stats",
                 "xla tracem", "name scope")
GAP_BUCKETS_US = (5.0, 20.0, 100.0, 1000.0)


# ----------------------------------------------------------------------------------------------------------
# trace parsing (pure functions of the loaded trace dict)
# ----------------------------------------------------------------------------------------------------------
def _names(events: list) -> tuple[dict, dict]:
    """({pid: process name}, {(pid, tid): thread name}) from the trace's 'M' metadata events."""
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") != "M":
            continue
        name = (e.get("args") or {}).get("name", "")
        if e.get("name") == "process_name":
            procs[e.get("pid")] = str(name)
        elif e.get("name") == "thread_name":
            threads[(e.get("pid"), e.get("tid"))] = str(name)
    return procs, threads


def _is_device_process(name: str) -> bool:
    low = name.lower()
    return "/host:" not in low and ("/device:gpu" in low or re.search(r"\bgpu\b", low) is not None)


def _complete(e: dict) -> bool:
    return e.get("ph") == "X" and isinstance(e.get("ts"), (int, float)) and isinstance(e.get("dur"), (int, float))


def _events(trace) -> list:
    return trace.get("traceEvents", []) if isinstance(trace, dict) else list(trace)


def _device_pids(procs: dict) -> set:
    """The GPU processes' pids: those of GPU:0 where one is named so, else every device process."""
    dev = {p for p, n in procs.items() if _is_device_process(n)}
    gpu0 = {p for p in dev if re.search(r"gpu:0\b", procs[p].lower())}
    return gpu0 or dev


def select_device_events(trace: dict) -> tuple[list[dict], str]:
    """The trace's device events as [{name, ts, dur, hlo_op, hlo_module, thread}] (us) and their source:
    "gpu-streams" (GPU:0's stream threads), "gpu-device" (its non-derived threads, where none is named Stream),
    "cpu-host-ops" (no GPU events: the XLA CPU runtime's op events) or "none"."""
    events = _events(trace)
    procs, threads = _names(events)
    dev = _device_pids(procs)
    xs = [e for e in events if _complete(e)]
    on_dev = [e for e in xs if e.get("pid") in dev]
    thread = lambda e: threads.get((e.get("pid"), e.get("tid")), "")  # noqa: E731
    picked = [e for e in on_dev if thread(e).lower().startswith("stream")]
    source = "gpu-streams"
    if not picked:
        picked = [e for e in on_dev if not any(d in thread(e).lower() for d in DERIVED_LINES)]
        source = "gpu-device"
    if not picked:
        picked = [e for e in xs if e.get("pid") not in dev and "hlo_op" in (e.get("args") or {})]
        source = "cpu-host-ops"
    if not picked:
        return [], "none"
    out = []
    for e in picked:
        args = e.get("args") or {}
        out.append({"name": str(e.get("name", "")), "ts": float(e["ts"]), "dur": max(0.0, float(e["dur"])),
                    "hlo_op": args.get("hlo_op"), "hlo_module": args.get("hlo_module"), "thread": thread(e)})
    out.sort(key=lambda k: (k["ts"], k["ts"] + k["dur"]))
    return out, source


def merge_intervals(events: list[dict]) -> list[dict]:
    """Union of the events' [ts, ts + dur) intervals: [{start, end, first, last}] sorted by start, where first /
    last name the event that opens the interval and the one whose end closes it."""
    merged: list[dict] = []
    for e in sorted(events, key=lambda k: k["ts"]):
        s, t = e["ts"], e["ts"] + e["dur"]
        if merged and s <= merged[-1]["end"]:
            if t > merged[-1]["end"]:
                merged[-1]["end"], merged[-1]["last"] = t, e["name"]
        else:
            merged.append({"start": s, "end": t, "first": e["name"], "last": e["name"]})
    return merged


def gap_summary(merged: list[dict], n_updates: int, largest: int = 5) -> dict:
    """Idle time between consecutive busy intervals (device idle, first event to last)."""
    gaps = [{"gap_us": b["start"] - a["end"], "after": a["last"], "before": b["first"], "at_us": a["end"]}
            for a, b in zip(merged, merged[1:])]
    total = sum(g["gap_us"] for g in gaps)
    edges = (0.0,) + GAP_BUCKETS_US + (float("inf"),)
    buckets = {}
    for lo, hi in zip(edges, edges[1:]):
        label = f">={lo:g}us" if hi == float("inf") else f"{lo:g}-{hi:g}us"
        sel = [g["gap_us"] for g in gaps if lo <= g["gap_us"] < hi]
        buckets[label] = {"count_per_update": len(sel) / n_updates, "ms_per_update": sum(sel) / 1e3 / n_updates}
    top = sorted(gaps, key=lambda g: -g["gap_us"])[:largest]
    return {
        "count_per_update": len(gaps) / n_updates,
        "total_ms_per_update": total / 1e3 / n_updates,
        "mean_us": total / len(gaps) if gaps else 0.0,
        "buckets": buckets,
        "largest": [{**g, "gap_us": round(g["gap_us"], 3), "at_us": round(g["at_us"], 3)} for g in top],
    }


def host_calls(trace: dict, n_updates: int, prefix: str = "PjitFunction") -> dict:
    """The host's jitted calls (union of the `prefix*` events off the device, nested ones merged): how long the
    host spends inside a call (dispatch, and any wait for the device within it) and between calls (Python)."""
    events = _events(trace)
    dev = _device_pids(_names(events)[0])
    calls = [{"name": str(e.get("name", "")), "ts": float(e["ts"]), "dur": max(0.0, float(e["dur"]))}
             for e in events if _complete(e) and e.get("pid") not in dev and str(e.get("name", "")).startswith(prefix)]
    merged = merge_intervals(calls)
    inside = sum(m["end"] - m["start"] for m in merged)
    between = sum(b["start"] - a["end"] for a, b in zip(merged, merged[1:]))
    return {"calls": len(merged), "in_call_ms_per_update": inside / 1e3 / n_updates,
            "between_calls_ms_per_update": between / 1e3 / max(1, len(merged) - 1) if merged else None}


def top_kernels(events: list[dict], n_updates: int, k: int = 10) -> list[dict]:
    """The k event names of largest total duration: count and ms per update, mean us, share of summed time."""
    tot, cnt, ops = collections.defaultdict(float), collections.Counter(), collections.defaultdict(collections.Counter)
    for e in events:
        tot[e["name"]] += e["dur"]
        cnt[e["name"]] += 1
        if e.get("hlo_op"):
            ops[e["name"]][e["hlo_op"]] += 1
    summed = sum(tot.values()) or 1.0
    order = sorted(tot, key=lambda n: (-tot[n], n))[:k]
    return [{"name": n, "hlo_op": ops[n].most_common(1)[0][0] if ops[n] else None,
             "count_per_update": cnt[n] / n_updates, "total_ms_per_update": tot[n] / 1e3 / n_updates,
             "mean_us": tot[n] / cnt[n], "share_of_kernel_time": tot[n] / summed} for n in order]


def analyze_trace(trace: dict, n_updates: int, wall_s: float | None = None, top_k: int = 10) -> dict:
    """Summary of a loaded Chrome trace of `n_updates` updates; `wall_s` = their measured wall time (seconds)."""
    if n_updates < 1:
        raise ValueError("n_updates must be >= 1")
    events, source = select_device_events(trace)
    merged = merge_intervals(events)
    busy_us = sum(m["end"] - m["start"] for m in merged)
    span_us = (merged[-1]["end"] - merged[0]["start"]) if merged else 0.0
    wall_ms = 1e3 * wall_s / n_updates if wall_s else None
    busy_ms = busy_us / 1e3 / n_updates
    modules = collections.Counter(e["hlo_module"] for e in events if e.get("hlo_module"))
    return {
        "device_events": source,
        "n_updates": n_updates,
        "events_total": len(events),
        "kernels_per_update": len(events) / n_updates,
        "kernel_time_ms_per_update": sum(e["dur"] for e in events) / 1e3 / n_updates,
        "busy_ms_per_update": busy_ms,
        "span_ms_per_update": span_us / 1e3 / n_updates,
        "wall_ms_per_update": wall_ms,
        "busy_fraction": busy_ms / wall_ms if wall_ms else None,
        "busy_fraction_of_span": busy_us / span_us if span_us > 0 else None,
        "streams": sorted({e["thread"] for e in events}) if source.startswith("gpu") else None,
        "hlo_modules": dict(modules.most_common(5)),
        "host_calls": host_calls(trace, n_updates),
        "top10": top_kernels(events, n_updates, top_k),
        "gaps": gap_summary(merged, n_updates),
    }


def find_trace_file(trace_dir: str) -> str:
    """The newest run's *.trace.json.gz under trace_dir/plugins/profile/ (else its perfetto_trace.json.gz)."""
    runs = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*")), key=os.path.getmtime)
    for run in reversed(runs):
        files = sorted(glob.glob(os.path.join(run, "*.trace.json.gz"))) or \
            sorted(glob.glob(os.path.join(run, "perfetto_trace.json.gz")))
        if files:
            return files[0]
    found = sorted(glob.glob(os.path.join(trace_dir, "**", "*.json.gz"), recursive=True), key=os.path.getmtime)
    if not found:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir}/plugins/profile/")
    return found[-1]


def load_trace(path: str) -> dict:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return json.load(f)


# ----------------------------------------------------------------------------------------------------------
# the profiled run
# ----------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.profile_update", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--agent", default="ambs", choices=[x for x in AGENTS if x != "drq_pses"],
      help="agent preset (ambs_jax.config.agent_config; slac: its own learner, on windows, pass --batch-size 256 "
           "for its paper's; drq_pses's update, which reads trajectory pairs, is timed by experiments.benchmark "
           "--agent drq_pses)")
    a("--slac-pretrain", action="store_true",
      help="slac: profile model pre-training updates (the model step alone: --slac-pretrain-updates covering "
           "every update here) instead of full ones")
    a("--batch-size", type=int, default=128)
    a("--updates", type=int, default=20, help="updates inside the trace (and in the unprofiled timing)")
    a("--warmup", type=int, default=5, help="untimed updates after the compiling one")
    a("--trace-dir", default=None, help="where jax.profiler writes (default: a new temporary directory)")
    a("--out", default=None, help="JSON path (default results/profile_<device kind>.json)")
    a("--top", type=int, default=10, help="how many kernels to list")
    a("--no-python-tracer", action="store_true",
      help="profile without jax's Python tracer (ProfileOptions.python_tracer_level = 0): less host overhead "
           "between calls, no Python frames in the trace")
    a("--schedule", default="cond", choices=list(learner.SCHEDULES),
      help="how the every-2nd actor / target schedule is compiled (learner.SCHEDULES; experiments.benchmark "
           "--schedules): cond (default, one lax.cond), host (the host picks the variant: learner.due_at), mask")
    a("--seed", type=int, default=0)
    a("--tiny-net", action="store_true", help=argparse.SUPPRESS)  # tests only: small widths
    return p


def _updates(state, batch, n: int, schedule: str = "cond"):
    """n updates, blocked at the end; under "host" each update's variant is the host's choice for its step."""
    m, step, mod = None, int(state.step), agents.of(state)
    for i in range(n):
        due = mod.due_for(state.cfg, schedule, step + i, updates_done=step + i)
        state, m = mod.update(state, batch, due=due)
    jax.block_until_ready((state, m))
    return state


def _profiler_kwargs(python_tracer: bool) -> dict:
    if python_tracer or not hasattr(jax.profiler, "ProfileOptions"):
        return {}
    opts = jax.profiler.ProfileOptions()
    opts.python_tracer_level = 0
    return {"profiler_options": opts}


def profile_updates(cfg, batch_size: int, n: int, warmup: int, trace_dir: str, seed: int,
                    python_tracer: bool = True, schedule: str = "cond") -> dict:
    """Compile, warm up, time n updates, then n more under jax.profiler.trace. Returns the timings."""
    key = jax.random.key(seed)
    state = agents.learner_module(cfg).create(cfg, OBS_SHAPE, ACTION_DIM, key)
    batch = update_batch(state, jax.random.key(seed + 1, impl="rbg"), batch_size)
    jax.block_until_ready(batch)
    t0 = time.perf_counter()
    state = _updates(state, batch, 2, schedule)  # both host variants compile here
    compile_s = time.perf_counter() - t0
    state = _updates(state, batch, warmup, schedule)
    t0 = time.perf_counter()
    state = _updates(state, batch, n, schedule)
    plain_s = time.perf_counter() - t0
    with jax.profiler.trace(trace_dir, **_profiler_kwargs(python_tracer)):
        t0 = time.perf_counter()
        state = _updates(state, batch, n, schedule)
        traced_s = time.perf_counter() - t0
    del state
    return {"compile_s": compile_s, "wall_s_unprofiled": plain_s, "wall_s_profiled": traced_s}


def _short(name: str, n: int = 60) -> str:
    return name if len(name) <= n else name[: n - 3] + "..."


def table(r: dict) -> str:
    """A short markdown summary of a result."""
    s = r["summary"]
    wall = s["wall_ms_per_update"]
    agent = r["agent"] + (" pre-training" if r.get("slac_pretrain") else "")
    lines = [f"profile: {agent} update ({r.get('schedule', 'cond')} schedule), B={r['batch_size']}, "
             f"{r['updates']} updates on {r['card']} "
             f"(jax {r['jax']}, events: {s['device_events']})", "",
             "| wall ms/upd (profiled) | wall ms/upd (plain) | kernels/upd | busy ms/upd | busy frac | "
             "gaps/upd | gap ms/upd |", "|---|---|---|---|---|---|---|",
             f"| {wall:.3f} | {r['wall_ms_per_update_unprofiled']:.3f} | {s['kernels_per_update']:.1f} | "
             f"{s['busy_ms_per_update']:.3f} | {(s['busy_fraction'] or 0):.2f} | "
             f"{s['gaps']['count_per_update']:.1f} | {s['gaps']['total_ms_per_update']:.3f} |", "",
             "| kernel | hlo op | n/upd | ms/upd | mean us | share |", "|---|---|---|---|---|---|"]
    for k in s["top10"]:
        lines.append(f"| `{_short(k['name'])}` | {_short(k['hlo_op'] or '-', 30)} | {k['count_per_update']:.1f} | "
                     f"{k['total_ms_per_update']:.3f} | {k['mean_us']:.1f} | {100 * k['share_of_kernel_time']:.1f}% |")
    big = ", ".join(f"{g['gap_us']:.0f} us after `{_short(g['after'], 30)}`" for g in s["gaps"]["largest"][:3])
    h = s["host_calls"]
    lines += ["", f"largest gaps: {big or 'none'}",
              f"host: {h['in_call_ms_per_update']:.3f} ms/upd inside the jitted call, "
              f"{h['between_calls_ms_per_update'] or 0:.3f} ms between calls ({h['calls']} calls seen)"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    ns = build_parser().parse_args(args)
    if ns.updates < 1 or ns.batch_size < 1 or ns.warmup < 0:
        raise SystemExit("--updates and --batch-size must be >= 1, --warmup >= 0")
    dev = jax.devices()[0]
    out = ns.out or os.path.join("results", f"profile_{dev.device_kind.strip().lower().replace(' ', '_')}.json")
    trace_dir = ns.trace_dir or tempfile.mkdtemp(prefix="ambs_profile_")
    if ns.slac_pretrain and ns.agent != "slac":
        raise SystemExit(f"--slac-pretrain profiles SLAC's model pre-training; pass --agent slac, not {ns.agent}")
    tiny = {**TINY_NET, **(TINY_SLAC if ns.agent == "slac" else {})} if ns.tiny_net else {}
    # every update of this process pre-trains: 2 compiling + warm-up + timed + traced
    pretrain = {"slac_pretrain_updates": 2 + ns.warmup + 2 * ns.updates} if ns.slac_pretrain else {}
    cfg = agent_config(ns.agent, **tiny, **pretrain)
    timing = profile_updates(cfg, ns.batch_size, ns.updates, ns.warmup, trace_dir, ns.seed, not ns.no_python_tracer,
                             ns.schedule)
    trace_file = find_trace_file(trace_dir)
    summary = analyze_trace(load_trace(trace_file), ns.updates, timing["wall_s_profiled"], ns.top)
    result = {
        "card": dev.device_kind, "platform": dev.platform,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m experiments.profile_update" + "".join(" " + shlex.quote(a) for a in args),
        "git_commit": git_commit(), "jax": jax.__version__, "agent": ns.agent, "tiny_net": ns.tiny_net,
        "slac_pretrain": ns.slac_pretrain,
        "batch_size": ns.batch_size, "updates": ns.updates, "warmup": ns.warmup, "schedule": ns.schedule,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "python_tracer": not ns.no_python_tracer,
        "obs_shape": list(OBS_SHAPE), "action_dim": ACTION_DIM,
        "compile_s": timing["compile_s"],
        "wall_ms_per_update": summary["wall_ms_per_update"],
        "wall_ms_per_update_unprofiled": 1e3 * timing["wall_s_unprofiled"] / ns.updates,
        "kernels_per_update": summary["kernels_per_update"],
        "busy_ms_per_update": summary["busy_ms_per_update"],
        "busy_fraction": summary["busy_fraction"],
        "device_events": summary["device_events"],
        "trace_file": os.path.abspath(trace_file),
        "notes": "wall = the profiled updates' wall clock (perf_counter, blocked at the end) / updates; busy = union "
                 "of the device events' intervals / updates; busy_fraction = busy / wall; gaps = idle time between "
                 "consecutive busy intervals, first device event to last",
        "summary": summary,
    }
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    print(table(result))
    print(f"[profile_update] wrote {out}; trace {trace_file}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
