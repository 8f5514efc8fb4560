"""Benchmark the jitted SAC + AMBS update (and the device replay) on synthetic batches of real shapes.

    python -m experiments.benchmark                                  # batch 128, 256, 512; K = 1
    python -m experiments.benchmark --fused 1,8 --loss-form paper    # also 8 updates fused per call
    python -m experiments.benchmark --quick                          # CPU smoke check (< 2 min)
    python -m experiments.benchmark --agent slac --batch-sizes 256   # SLAC's update (windows of 8 transitions)

Shapes are cheetah_run's: uint8 observations 84 x 84 x 9 (3 stacked RGB frames), 6-d actions (SLAC: windows of
L + 1 single 84 x 84 x 3 frames and L actions). Each
measurement compiles the update ahead of time (`jax.jit(learner._update, donate_argnums=0).lower(...).compile()`,
or `learner._update_many` for K > 1 fused updates per call), warms up, then times `--windows` windows of
back-to-back calls (each window ends with `jax.block_until_ready` on the new state and metrics) and reports the
MEDIAN window. FLOPs: XLA's own count (`compiled.cost_analysis()["flops"]`) of one K = 1 update, which on the GPU
leaves out the convolutions cuDNN runs, and the convolutions + matmuls counted from the update's jaxpr (the same on
every backend; the table's GFLOP/upd and TFLOP/s).

Writes a JSON record (default results/benchmark_<device_kind>.json), a bar plot (same stem, .png) and a table.
Reference (docs/SPEC.md §7): the released PyTorch code does 18.5 updates/s (54 ms/update) at batch 128 on an H200; the
target here is 1.0 ms/update at batch 128.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import shlex
import sys
import time
from functools import partial

# JAX must not grab all GPU memory up front: peak_bytes_in_use then means what the benchmark really used.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ambs_jax import agents, learner, pses, replay  # noqa: E402
from ambs_jax.steps import SEED_UPDATES  # noqa: E402
from ambs_jax import config as _config  # noqa: E402
from ambs_jax.config import CONV_IMPLS, LOSS_FORMS, LearnerConfig  # noqa: E402
from ambs_jax.random_frames import uniform_bytes  # noqa: E402
from ambs_jax.types import Sequences  # noqa: E402
from experiments.timing import git_commit, median_window  # noqa: E402

# agent presets (sac, drq, dbc, ...) where this version of the library has them; else AMBS only
AGENTS = tuple(getattr(_config, "AGENTS", ("ambs",))) if hasattr(_config, "agent_config") else ("ambs",)

OBS_SHAPE = (84, 84, 9)  # cheetah_run: 3 stacked 84 x 84 RGB frames
FRAME_SHAPE = (84, 84, 3)
ACTION_DIM = 6
FRAME_STACK = 3
EPISODE_AGENT_STEPS = 250  # cheetah_run: 1000 environment steps at action repeat 4
TARGET_MS_B128 = 1.0
REFERENCE = {
    "what": "the released PyTorch AMBS code, one update at batch 128 (docs/SPEC.md §7)",
    "device": "NVIDIA H200",
    "batch_size": 128,
    "updates_per_s": 18.5,
    "ms_per_update": round(1000.0 / 18.5, 3),
    "target_ms_per_update_b128": TARGET_MS_B128,
}
TINY_NET = dict(num_filters=8, hidden_dim=32, model_hidden_dim=32)
TINY_SLAC = dict(slac_base_depth=4, slac_latent2_dim=32, slac_model_hidden_dim=32, slac_image_size=32)
SLAC_ONLY_K1 = "--agent slac times the plain K = 1 update only: no --fused K > 1, --breakdown, --seeds or --render-load"
QUICK = dict(batch_sizes="8", iters=3, windows=3, warmup=1, replay_capacity=2_000, replay_iters=20)
QUICK_PSES_STEPS = 16  # --quick --agent drq_pses: 16-step synthetic trajectories (16 anchors + 16 candidates)
FULL = dict(batch_sizes="128,256,512", iters=20, windows=10, warmup=5, replay_capacity=100_000, replay_iters=200)


# ----------------------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.benchmark", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--agent", default="ambs", choices=list(AGENTS),
      help="which agent's update to time (default ambs)" + ("; others via ambs_jax.config.agent_config"
                                                            if len(AGENTS) > 1 else ": the only one for now"))
    a("--loss-form", default="official", choices=list(LOSS_FORMS),
      help="'official' = the released code's maths (default), 'paper' = the printed equations")
    a("--precision", default="float32", choices=["float32", "bfloat16"],
      help="compute dtype of the conv trunk (LearnerConfig.conv_dtype; experiments.run --conv-dtype). float32 "
           "(default) is the released code's. bfloat16 runs the conv trunk (online and target) in bfloat16 "
           "with float32 params; the Dense+LN head, MLPs, losses and optimisers stay float32")
    a("--conv-impl", default="xla", choices=list(CONV_IMPLS),
      help="how the trunk's convs run (LearnerConfig.conv_impl; experiments.run --conv-impl): xla (default) | "
           "pallas (ambs_jax/conv_kernels.py, every layer) | pallas_first (the stride-2 first layer only)")
    a("--schedules", default="host", help="comma-separated of cond, host, mask: how the update's every-2nd actor / "
                                          "target schedule is compiled (learner.SCHEDULES): 'cond' = a lax.cond on "
                                          "the traced step (one program; on a GPU the host waits for the predicate "
                                          "inside every update), 'host' = the host picks one of two compiled "
                                          "variants (learner.due_at; the training loop's default on a GPU), 'mask' = "
                                          "both branches computed, selected by jnp.where. Default host; the K = 1 "
                                          "update is timed for each, the rest with the first")
    a("--flat-optimizers", action="store_true",
      help="LearnerConfig.flat_optimizers: Adam and the soft targets over one flat vector per optimiser (fewer, "
           "larger kernels; the same maths to float32 rounding)")
    a("--batch-sizes", default=None, help=f"comma-separated batch sizes (default {FULL['batch_sizes']}; "
                                          f"--quick: {QUICK['batch_sizes']})")
    a("--fused", default="1", help="comma-separated K: updates fused per jitted call by lax.scan over K distinct "
                                   "batches (learner._update_many); K = 1 (plain jitted update) is always "
                                   "measured. Default 1, e.g. --fused 1,8. On an H100, K = 4 cost 0.90x a plain update "
                                   "per update (results/raw/h100_20261213/benchmark.json); on the CPU backend a "
                                   "fused update is several times slower than a plain one (2 cores: 6x at K = 2), "
                                   "which is why the training loop makes K plain calls")
    a("--iters", type=int, default=None, help=f"updates per timing window (default {FULL['iters']}; --quick "
                                              f"{QUICK['iters']}); a fused-K window makes ceil(iters / K) calls")
    a("--windows", type=int, default=None, help=f"timing windows; the median is reported (default "
                                                f"{FULL['windows']}; --quick {QUICK['windows']})")
    a("--warmup", type=int, default=None, help=f"untimed calls after compiling (default {FULL['warmup']}; "
                                               f"--quick {QUICK['warmup']})")
    a("--replay-capacity", type=int, default=None,
      help=f"capacity (transitions) of the replay buffer whose add / sample are timed; it is pre-filled with "
           f"{EPISODE_AGENT_STEPS}-step episodes up to capacity (default {FULL['replay_capacity']:,}; --quick "
           f"{QUICK['replay_capacity']:,}; 0 skips the replay timing)")
    a("--replay-batch", type=int, default=128, help="batch size of the timed replay.sample (default 128)")
    a("--replay-iters", type=int, default=None, help=f"calls per replay timing window (default "
                                                     f"{FULL['replay_iters']}; --quick {QUICK['replay_iters']})")
    a("--seeds", default="", help="comma-separated numbers of seeds N (e.g. 1,2,5,10): also time ONE call that "
                                  "updates N independent agents (as experiments.run --seeds N does; "
                                  "--seed-strategies says how) at the first batch size; reports seed-updates/s. "
                                  "Default: skip")
    a("--seed-strategies", default=SEED_UPDATES[0],
      help=f"with --seeds: comma-separated of unroll (n copies of the update in one program: the training loop's "
           f"way, and the default: {SEED_UPDATES[0]}), vmap (one batched update; per-seed conv weights become "
           f"grouped convolutions: on an H200 2x slower a seed-update in float32, 14x in bfloat16, "
           f"results/raw/h200_20261225_s82_benchmark/) and map (lax.map: the seeds' updates one after another)")
    a("--breakdown", action="store_true", help="also time the update's stages alone (augment: learner.make_views; "
                                                "learner.critic_step, representation_step, actor_step, "
                                                "target_step) at the first batch size: a per-stage profile")
    a("--render-load", default="", help="comma-separated numbers of processes N (e.g. 1,5): also time the K = 1 "
                                        "update at the first batch size while N processes step the training "
                                        "loop's cheetah_run env (ambs_jax.envs.make_env: action repeat 4, one "
                                        "84 x 84 frame per agent step) as fast as they can, and report their "
                                        "agent steps/s: does the renderer slow the update on a shared GPU? "
                                        "Default: skip")
    a("--pses-steps", type=int, default=None,
      help=f"--agent drq_pses: steps of each synthetic trajectory of the PSE pairs (4 trajectories, 2 pairs; "
           f"default {EPISODE_AGENT_STEPS}, cheetah_run's episode; --quick {QUICK_PSES_STEPS})")
    a("--seed", type=int, default=0, help="PRNG seed of the synthetic data and parameters")
    a("--out", default=None, help="JSON path (default results/benchmark_<device_kind>.json, device kind "
                                  "lowercased, spaces -> '_'; '_quick' is appended with --quick)")
    a("--plot", default=None, help="PNG path of the bar plot (default: --out with .png); 'none' skips it")
    a("--replot", metavar="JSON", default=None,
      help="only draw the bar plot (to --plot) of a results file, e.g. one a time limit cut short; no JAX work")
    a("--quick", action="store_true", help="CPU smoke check: batch size 8, few iterations, tiny replay")
    a("--tiny-net", action="store_true", help=argparse.SUPPRESS)  # tests only: small widths
    return p


def _ints(s: str) -> list[int]:
    vals = [int(v) for v in str(s).replace(" ", "").split(",") if v]
    if not vals or min(vals) < 1:
        raise SystemExit(f"expected a comma-separated list of positive integers, got {s!r}")
    return vals


def resolve(ns: argparse.Namespace) -> argparse.Namespace:
    base = QUICK if ns.quick else FULL
    for name in ("batch_sizes", "iters", "windows", "warmup", "replay_capacity", "replay_iters"):
        if getattr(ns, name) is None:
            setattr(ns, name, base[name])
    ns.batch_sizes = _ints(ns.batch_sizes)
    ns.fused = sorted(set([1] + _ints(ns.fused)))
    ns.seeds = _ints(ns.seeds) if ns.seeds else []
    ns.render_load = _ints(ns.render_load) if ns.render_load else []
    ns.seed_strategies = [x for x in ns.seed_strategies.split(",") if x]
    ns.schedules = [x for x in ns.schedules.split(",") if x]
    if not ns.schedules or not set(ns.schedules) <= set(learner.SCHEDULES):
        raise SystemExit(f"--schedules: of {', '.join(learner.SCHEDULES)}; got {ns.schedules}")
    if not set(ns.seed_strategies) <= {"vmap", "map", "unroll"}:
        raise SystemExit(f"--seed-strategies: of vmap, map, unroll; got {ns.seed_strategies}")
    for name in ("iters", "windows", "replay_iters", "replay_batch"):
        if getattr(ns, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1")
    if ns.warmup < 0 or ns.replay_capacity < 0:
        raise SystemExit("--warmup and --replay-capacity must be >= 0")
    if ns.pses_steps is None:
        ns.pses_steps = QUICK_PSES_STEPS if ns.quick else EPISODE_AGENT_STEPS
    if ns.agent == "drq_pses" and (ns.seeds or ns.render_load or max(ns.fused) > 1 or ns.pses_steps < 2):
        raise SystemExit("--agent drq_pses times the plain update (and --breakdown) only: no --seeds, "
                         "--render-load or --fused K > 1; --pses-steps >= 2")
    stem = jax.devices()[0].device_kind.strip().lower().replace(" ", "_")
    if ns.out is None:
        ns.out = os.path.join("results", f"benchmark_{stem}{'_quick' if ns.quick else ''}.json")
    if ns.plot is None:
        ns.plot = os.path.splitext(ns.out)[0] + ".png"
    elif ns.plot.lower() == "none":
        ns.plot = None
    return ns


# ----------------------------------------------------------------------------------------------------------
# synthetic data
# ----------------------------------------------------------------------------------------------------------
def _synthetic(key, lead: tuple) -> learner.Batch:
    ko, kn, ka, kr = jax.random.split(key, 4)
    return learner.Batch(
        obs=uniform_bytes(ko, lead + OBS_SHAPE),
        action=jax.random.uniform(ka, lead + (ACTION_DIM,), jnp.float32, -1.0, 1.0),
        reward=jax.random.uniform(kr, lead, jnp.float32, 0.0, 4.0),
        next_obs=uniform_bytes(kn, lead + OBS_SHAPE),
    )


synthetic = jax.jit(_synthetic, static_argnums=1)
"""synthetic(key, lead) -> Batch of uniform uint8 frames etc. with leading shape `lead`, made on the device."""


@partial(jax.jit, static_argnums=(1, 2))
def synthetic_sequences(key, batch_size: int, length: int):
    """SLAC's batch: `batch_size` windows of `length` transitions of uniform uint8 frames (cheetah_run's shapes)."""
    kf, ka, kr = jax.random.split(key, 3)
    return Sequences(
        frames=uniform_bytes(kf, (batch_size, length + 1) + FRAME_SHAPE),
        action=jax.random.uniform(ka, (batch_size, length, ACTION_DIM), jnp.float32, -1.0, 1.0),
        reward=jax.random.uniform(kr, (batch_size, length), jnp.float32, 0.0, 4.0))


def update_batch(state, key, batch_size: int):
    """A synthetic batch of the update's kind for `state`'s agent: transitions, or SLAC's windows."""
    if state.cfg.agent == "slac":
        return synthetic_sequences(key, batch_size, state.cfg.slac_sequence_length)
    return synthetic(key, (batch_size,))


# ----------------------------------------------------------------------------------------------------------
# XLA / device introspection (APIs differ between jax versions)
# ----------------------------------------------------------------------------------------------------------
def xla_flops(compiled) -> float | None:
    """XLA's FLOP count of a compiled program; cost_analysis() is a dict or a list of dicts by jax version."""
    try:
        ca = compiled.cost_analysis()
    except Exception:  # noqa: BLE001
        return None
    entries = ca if isinstance(ca, (list, tuple)) else [ca]
    total = sum(float(e.get("flops", 0.0)) for e in entries if isinstance(e, dict))
    return total if total > 0 else None


def sub_jaxprs(eqn):
    """The jaxprs nested in a jaxpr equation's parameters (a call's body, a scan's, a cond's branches), each a Jaxpr
    (a ClosedJaxpr opened)."""
    for v in eqn.params.values():
        for j in (v if isinstance(v, (list, tuple)) else [v]):
            j = getattr(j, "jaxpr", j)  # ClosedJaxpr -> Jaxpr
            if hasattr(j, "eqns"):
                yield j


def _jaxpr_model_flops(jaxpr) -> float:
    """Nominal FLOPs (2 per multiply-add) of the convolutions and matmuls in a jaxpr, nested calls included."""
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "conv_general_dilated":
            out, rhs = eqn.outvars[0].aval.shape, eqn.invars[1].aval.shape
            out_feat = rhs[eqn.params["dimension_numbers"].rhs_spec[0]]
            # every output element sums over the kernel's input features x window (dilation zeros included)
            total += 2.0 * math.prod(out) * math.prod(rhs) / out_feat
        elif name == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs[d] for d in lc)
        reps = eqn.params.get("length", 1) if name == "scan" else 1
        subs = [_jaxpr_model_flops(j) for j in sub_jaxprs(eqn)]
        if name == "cond":  # one branch runs
            total += max(subs, default=0.0)
        else:
            total += reps * sum(subs)
    return total


def model_flops(fn, *args) -> float:
    """FLOPs of fn(*args) counted from its jaxpr: convolutions and matmuls only (2 per multiply-add, gradients as
    the transposed convolutions / matmuls autodiff writes). Unlike XLA's cost_analysis on the GPU, which leaves
    out the convolutions it hands to cuDNN, this is the same number on every backend."""
    return _jaxpr_model_flops(jax.make_jaxpr(fn)(*args).jaxpr)


def xla_memory(compiled) -> dict | None:
    """Sizes XLA planned for the program (arguments, outputs, temporaries), bytes."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes", "temp_size_in_bytes",
            "generated_code_size_in_bytes")
    out = {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}
    return out or None


def peak_bytes() -> int | None:
    """The device's peak_bytes_in_use so far (process-wide, never reset), None where unsupported (CPU)."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001
        return None
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return int(stats["peak_bytes_in_use"])


# ----------------------------------------------------------------------------------------------------------
# the update
# ----------------------------------------------------------------------------------------------------------
def schedule_cycle(cfg, schedule: str) -> list:
    """The `due` argument of learner._update for consecutive updates under `schedule`: one program for cond and
    mask, for host the host's choices over one period of the schedule (learner.due_at), as the training loop
    makes them."""
    period = math.lcm(cfg.actor_update_every, cfg.target_update_every) if schedule == "host" else 1
    return [agents.learner_module(cfg).due_for(cfg, schedule, i) for i in range(period)]


def _compile_cycle(fn, cycle: list, *args):
    """fn(due) -> jitted function; compile it for each distinct `due` of `cycle`: (programs in cycle order, the
    first program's trace, compile seconds of all)."""
    t0 = time.perf_counter()
    traced, compiled = None, {}
    for due in cycle:
        if due not in compiled:
            tr = fn(due).trace(*args)
            traced = traced or tr
            compiled[due] = tr.lower().compile()
    return [compiled[d] for d in cycle], traced, time.perf_counter() - t0


def _jit_update(due, mod=learner):
    return jax.jit(partial(mod._update, due=due), donate_argnums=0)


def _jit_update_pse(due):
    """drq_pses's update: (state, batch, pse) -> (state, metrics), the trajectory pairs an argument."""
    return jax.jit(lambda s, b, p: learner._update(s, b, due=due, pse=p), donate_argnums=0)


def synthetic_pse(key, steps: int):
    """drq_pses's stand-in trajectory pairs: 4 random trajectories of `steps` steps, 2 pairs, their PSM."""
    return pses.synthetic_data(key, 4, steps, OBS_SHAPE, ACTION_DIM)


def bench_update(state, batch_size: int, k: int, ns, key, flops_k1: float | None, schedule: str = "cond",
                 pse=None):
    """Compile and time K fused updates per call at `batch_size` (K = 1: under `schedule`, learner.SCHEDULES;
    `pse`: drq_pses's trajectory pairs, K = 1 only). Returns (record, state, flops of one update)."""
    if k == 1:
        batch = update_batch(state, key, batch_size)
        cycle, extra = schedule_cycle(state.cfg, schedule), () if pse is None else (pse,)
        fn = partial(_jit_update, mod=agents.of(state)) if pse is None else _jit_update_pse
    else:
        batch = synthetic(key, (k, batch_size))  # K distinct batches, stacked on a leading axis
        cycle, extra, schedule = [None], (None,), "cond"  # jitted, state donated; schedule_steps = step + arange(K)
        fn = lambda due: learner._update_many  # noqa: E731
    jax.block_until_ready(batch)

    programs, traced, compile_s = _compile_cycle(fn, cycle, state, batch, *extra)  # the trace's jaxpr counted
    compiled = programs[0]
    program_flops = xla_flops(compiled)
    flops = program_flops if k == 1 else flops_k1  # XLA does not reliably multiply a while loop's body by K
    mflops = _jaxpr_model_flops(traced.jaxpr.jaxpr) / k  # the jaxpr's scan does count its body K times

    calls, carry = _donating_calls(programs, state, batch, *extra)
    metrics = calls(max(1, ns.warmup))  # at least one call: the first run allocates
    n_calls = max(1, math.ceil(ns.iters / k))
    med, times = median_window(lambda: calls(n_calls), ns.windows)
    sec_per_update = med / (n_calls * k)
    finite = _finite(metrics)
    rec = {
        "batch_size": batch_size,
        "fused_k": k,
        "schedule": schedule,
        "programs": len(set(map(str, cycle))),
        "compile_s": compile_s,
        "ms_per_update": 1e3 * sec_per_update,
        "updates_per_s": 1.0 / sec_per_update,
        "ms_per_call": 1e3 * med / n_calls,
        "calls_per_window": n_calls,
        "window_ms_per_update": [1e3 * t / (n_calls * k) for t in times],
        "flops_per_update": flops,
        "flops_fused_program_xla": program_flops if k > 1 else None,
        "tflops_per_s": (flops / sec_per_update / 1e12) if flops else None,
        "model_flops_per_update": mflops,
        "model_tflops_per_s": mflops / sec_per_update / 1e12,
        "peak_bytes_in_use": peak_bytes(),
        "xla_memory": xla_memory(compiled),
        "metrics_finite": finite,
    }
    return rec, carry["state"], flops


def _donating_calls(compiled, state, *args):
    """calls(n): n back-to-back calls of compiled(state, *args) -> (state, metrics), the donated state threaded
    through (kept in `carry["state"]`), blocking at the end; returns the last metrics. `compiled` may be a list
    of programs, called in turn (a host-chosen schedule: learner.due_at)."""
    programs = compiled if isinstance(compiled, list) else [compiled]
    carry = {"state": state, "i": 0}

    def calls(n):
        s, m, i = carry["state"], None, carry["i"]
        for _ in range(n):
            s, m = programs[i % len(programs)](s, *args)
            i += 1
        jax.block_until_ready((s, m))
        carry["state"], carry["i"] = s, i
        return m

    return calls, carry


def _finite(tree) -> bool:
    return bool(all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree_util.tree_leaves(tree)))


def breakdown_stages(state, batch, pse=None):
    """name -> (fn, args): the update's stages, `learner.make_views` and the learner's public stage functions, each
    run alone on the update's own keys (`learner.split_keys`) and views (a per-stage profile; the stages of one
    update also share work XLA fuses, so the parts need not add up to the whole)."""
    _, keys = learner.split_keys(state.rng)
    views = learner.make_views(state.cfg, keys.views, batch)
    stages = {
        "augment (4 views)": (partial(learner.make_views, state.cfg), (keys.views, batch)),
        "critic_step": (learner.critic_step, (state, views, batch, keys.critic)),
        "representation_step": (learner.representation_step,
                                (state, views, batch, keys.representation) + (() if pse is None else (pse,))),
        "actor_step": (learner.actor_step, (state, views, batch, keys.actor)),
        "target_step": (learner.target_step, (state, views, batch, keys.target)),
    }
    if state.cfg.representation == "none":  # SAC, DrQ: the stage is the identity
        del stages["representation_step"]
    return stages


def bench_breakdown(state, batch_size: int, ns, key, pse=None) -> list[dict]:
    batch = synthetic(key, (batch_size,))
    out = []
    for name, (f, args) in breakdown_stages(state, batch, pse).items():
        compiled = jax.jit(f).lower(*args).compile()
        jax.block_until_ready(compiled(*args))
        med, _ = median_window(lambda: jax.block_until_ready([compiled(*args) for _ in range(ns.iters)]),
                               ns.windows)
        out.append({"stage": name, "batch_size": batch_size, "ms": 1e3 * med / ns.iters,
                    "flops_xla": xla_flops(compiled)})
        print(f"[benchmark] stage '{name}' B={batch_size}: {out[-1]['ms']:.3f} ms", flush=True)
    return out


def _unrolled(states, batches, due=None):
    """The n seeds' updates as n separate sub-graphs of one program (no grouped convolutions)."""
    n = batches.reward.shape[0]
    sl = lambda t, k: jax.tree_util.tree_map(lambda x: x[k], t)  # noqa: E731
    outs = [learner._update(sl(states, k), sl(batches, k), due=due) for k in range(n)]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)


def _seeds_fn(strategy: str, due):
    """One jitted update of n seeds (leading axis) by `strategy`, its schedule compiled as `due`."""
    one = partial(learner._update, due=due)
    fns = {"vmap": jax.vmap(one), "unroll": partial(_unrolled, due=due),
           "map": lambda s, b: jax.lax.map(lambda sb: one(*sb), (s, b))}
    return jax.jit(fns[strategy], donate_argnums=0)


def bench_seeds(cfg, n: int, batch_size: int, ns, key, strategy: str = "vmap", schedule: str = "cond") -> dict:
    """ONE jitted call updating n independent agents: `vmap` over a leading seed axis of state and batch
    (convolutions with per-seed weights become grouped convolutions), or `unroll` (n copies in one program)."""
    states = [learner.create(cfg, OBS_SHAPE, ACTION_DIM, jax.random.fold_in(key, i)) for i in range(n)]
    state = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
    del states
    batch = synthetic(jax.random.fold_in(key, 10_000 + n), (n, batch_size))
    programs, traced, compile_s = _compile_cycle(partial(_seeds_fn, strategy), schedule_cycle(cfg, schedule),
                                                 state, batch)
    mflops = _jaxpr_model_flops(traced.jaxpr.jaxpr)  # all n seeds' updates (lax.map's scan counted n times)
    calls, _ = _donating_calls(programs, state, batch)
    metrics = calls(max(1, ns.warmup))
    med, times = median_window(lambda: calls(ns.iters), ns.windows)
    per_call = med / ns.iters
    return {"n_seeds": n, "strategy": strategy, "schedule": schedule, "batch_size": batch_size, "compile_s": compile_s, "ms_per_call": 1e3 * per_call,
            "seed_updates_per_s": n / per_call, "ms_per_seed_update": 1e3 * per_call / n,
            "model_flops_per_call": mflops, "model_tflops_per_s": mflops / per_call / 1e12,
            "metrics_finite": _finite(metrics)}


# ----------------------------------------------------------------------------------------------------------
# the update beside a renderer (the training loop's env shares the GPU host)
# ----------------------------------------------------------------------------------------------------------
_RENDER_LOOP = """
import signal, sys, time
import numpy as np
from ambs_jax.envs import make_env
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
env = make_env("cheetah_run", int(sys.argv[1]))  # the training loop's env: action repeat 4, mujoco.Renderer
rng = np.random.default_rng(int(sys.argv[1]))
env.reset()
print("ready", flush=True)
n, t0 = 0, time.perf_counter()
while not stop:
    _, _, done = env.step(rng.uniform(-1.0, 1.0, env.action_dim).astype(np.float32))[:3]
    if done:
        env.reset()
    n += 1
print(n / (time.perf_counter() - t0), flush=True)
"""


def bench_render_load(state, batch_size: int, loads: list[int], ns, key) -> list[dict]:
    """The K = 1 update (compiled once) timed alone and while n processes step + render cheetah_run flat out,
    for each n in `loads` (their GL backend is MUJOCO_GL, EGL on the GPU machine: they share the GPU)."""
    import subprocess

    batch = synthetic(key, (batch_size,))
    compiled = jax.jit(learner._update, donate_argnums=0).lower(state, batch).compile()
    calls, _ = _donating_calls(compiled, state, batch)
    calls(max(1, ns.warmup))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    records = []
    for n_procs in loads:
        alone, _ = median_window(lambda: calls(ns.iters), ns.windows)
        procs = [subprocess.Popen([sys.executable, "-c", _RENDER_LOOP, str(i)], stdout=subprocess.PIPE, text=True,
                                  env=env) for i in range(n_procs)]
        try:
            for p in procs:
                line = p.stdout.readline().strip()
                if line != "ready":
                    raise RuntimeError(f"a render-load process failed to start (exit {p.poll()}): is MUJOCO_GL "
                                       f"set to a working backend (egl / osmesa)?")
            time.sleep(1.0)
            loaded, _ = median_window(lambda: calls(ns.iters), ns.windows)
        finally:
            for p in procs:
                p.terminate()
            rates = []
            for p in procs:
                out, _ = p.communicate(timeout=60)
                try:
                    rates.append(float(out.strip().splitlines()[-1]))
                except (ValueError, IndexError):
                    rates.append(None)
        rec = {"n_render_procs": n_procs, "batch_size": batch_size, "ms_per_update_alone": 1e3 * alone / ns.iters,
               "ms_per_update_loaded": 1e3 * loaded / ns.iters, "render_proc_agent_steps_per_s": rates,
               "mujoco_gl": os.environ.get("MUJOCO_GL")}
        records.append(rec)
        print(f"[benchmark] update B={batch_size} beside {n_procs} rendering processes: "
              f"{rec['ms_per_update_loaded']:.3f} ms (alone {rec['ms_per_update_alone']:.3f} ms); they ran "
              f"{rates} agent steps/s", flush=True)
    return records


# ----------------------------------------------------------------------------------------------------------
# the replay
# ----------------------------------------------------------------------------------------------------------
def _prefill(buf: replay.ReplayBuffer, key, n: int) -> replay.ReplayBuffer:
    """n transitions in EPISODE_AGENT_STEPS-step episodes, written at once (the layout replay.add produces)."""
    length = EPISODE_AGENT_STEPS
    n_eps = -(-n // length)
    kf, k0, ka, kr = jax.random.split(key, 4)
    idx = jnp.arange(n, dtype=jnp.int32)
    return buf.replace(
        frames=buf.frames.at[:n].set(uniform_bytes(kf, (n,) + FRAME_SHAPE)),
        first_frames=buf.first_frames.at[:n_eps].set(uniform_bytes(k0, (n_eps,) + FRAME_SHAPE)),
        action=buf.action.at[:n].set(jax.random.uniform(ka, (n, ACTION_DIM), jnp.float32, -1.0, 1.0)),
        reward=buf.reward.at[:n].set(jax.random.uniform(kr, (n,), jnp.float32, 0.0, 4.0)),
        episode=buf.episode.at[:n].set(idx // length),
        t=buf.t.at[:n].set(idx % length),
        count=jnp.asarray(n, jnp.int32),
        episodes=jnp.asarray(n_eps, jnp.int32),
        cur_t=jnp.asarray(n - (n_eps - 1) * length, jnp.int32),
    )


prefill = jax.jit(_prefill, donate_argnums=0, static_argnums=2)


def bench_replay(ns, key) -> dict:
    cap = max(ns.replay_capacity, FRAME_STACK + 2)
    min_len = min(EPISODE_AGENT_STEPS, cap)
    buf = replay.init(cap, FRAME_SHAPE, ACTION_DIM, min_len, FRAME_STACK)
    buf = prefill(buf, key, cap)
    k_sample = jax.random.key(ns.seed + 1)  # a threefry key, as the training loop samples with
    rng = np.random.default_rng(ns.seed)
    obs = rng.integers(0, 256, OBS_SHAPE, dtype=np.uint8)  # the training loop passes obs[..., -3:] (numpy)
    buf = replay.start_episode(buf, obs[..., -3:])
    jax.block_until_ready(buf)
    carry = {"buf": buf}

    # add with host inputs, as the training loop calls it: numpy action, Python float reward, numpy frame slice
    h_action = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
    h_frame = obs[..., -3:]
    # add with device-resident inputs: the dispatch + scatter alone
    d_action, d_reward = jnp.asarray(h_action), jnp.asarray(0.5, jnp.float32)
    d_frame = jnp.asarray(np.ascontiguousarray(h_frame))

    def adds(n, action, reward, frame):
        b = carry["buf"]
        for _ in range(n):
            b = replay.add(b, action, reward, frame)
        jax.block_until_ready(b)
        carry["buf"] = b

    n = ns.replay_iters
    adds(max(1, ns.warmup), h_action, 0.5, h_frame)
    med_host, _ = median_window(lambda: adds(n, h_action, 0.5, h_frame), ns.windows)
    adds(max(1, ns.warmup), d_action, d_reward, d_frame)
    med_dev, _ = median_window(lambda: adds(n, d_action, d_reward, d_frame), ns.windows)

    b = carry["buf"]
    bs = ns.replay_batch
    t0 = time.perf_counter()
    sample_c = jax.jit(replay.sample, static_argnames="batch_size").lower(b, k_sample, batch_size=bs).compile()
    t_compile = time.perf_counter() - t0

    def samples(m):
        out = None
        for _ in range(m):
            out = sample_c(b, k_sample)
        jax.block_until_ready(out)

    samples(max(1, ns.warmup))
    med_s, _ = median_window(lambda: samples(n), ns.windows)
    rec = {
        "capacity": cap,
        "prefilled_transitions": cap,
        "episode_agent_steps": EPISODE_AGENT_STEPS,
        "buffer_bytes": replay.nbytes(cap, FRAME_SHAPE, ACTION_DIM, min_len, FRAME_STACK),
        "add_ms": 1e3 * med_host / n,
        "add_ms_device_inputs": 1e3 * med_dev / n,
        "sample_batch_size": bs,
        "sample_ms": 1e3 * med_s / n,
        "sample_compile_s": t_compile,
        "calls_per_window": n,
        "what": "add_ms: one replay.add (jitted, buffer donated) incl. dispatch, with host numpy action / Python "
                "float reward / numpy frame as the training loop passes them; add_ms_device_inputs: the same "
                "with device-resident inputs; sample_ms: jitted replay.sample (uniform indices + gather of "
                "(B, 84, 84, 9) obs and next obs) incl. dispatch",
    }
    return rec


# ----------------------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------------------
def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def table(result: dict) -> str:
    hdr = f"{'batch':>6} {'K':>3} {'schedule':>8} {'compile_s':>10} {'ms/update':>10} {'updates/s':>10} {'GFLOP/upd':>10} " \
          f"{'TFLOP/s':>8} {'XLA_GFLOP':>10} {'peak_GiB':>9}"
    lines = [f"{result['device_kind']} ({result['platform']}), jax {result['versions']['jax']}, "
             f"{result['config']['agent']} {result['config']['loss_form']}, {result['config']['precision']}"
             f"{', tiny net' if result['config']['tiny_net'] else ''}", hdr, "-" * len(hdr)]
    for r in result["records"]:
        gf = r["flops_per_update"] / 1e9 if r["flops_per_update"] else None
        mf, mt = r.get("model_flops_per_update"), r.get("model_tflops_per_s")  # absent in older records
        pk = r["peak_bytes_in_use"] / 2**30 if r["peak_bytes_in_use"] is not None else None
        lines.append(f"{r['batch_size']:>6} {r['fused_k']:>3} {r.get('schedule', 'cond'):>8} {r['compile_s']:>10.2f} {r['ms_per_update']:>10.3f} "
                     f"{r['updates_per_s']:>10.1f} {_fmt(mf / 1e9 if mf else None, '>10.2f')} {_fmt(mt, '>8.2f')} "
                     f"{_fmt(gf, '>10.2f')} {_fmt(pk, '>9.2f')}")
    lines.append("GFLOP/upd, TFLOP/s: convolutions + matmuls counted from the jaxpr; XLA_GFLOP: XLA's cost_analysis "
                 "(on the GPU without the cuDNN convolutions)")
    for r in result.get("stages") or []:
        gf = f", XLA {r['flops_xla'] / 1e9:.1f} GFLOP" if r["flops_xla"] else ""
        lines.append(f"stage {r['stage']:<38} B={r['batch_size']}: {r['ms']:8.3f} ms{gf}")
    for r in result.get("seed_records") or []:
        lines.append(f"{r['n_seeds']:>2} seeds {r['strategy']}, B={r['batch_size']}: {r['ms_per_call']:.3f} ms/call, "
                     f"{r['seed_updates_per_s']:.0f} seed-updates/s ({r['ms_per_seed_update']:.3f} ms per seed, "
                     f"{r['model_tflops_per_s']:.2f} TFLOP/s)")
    for r in result.get("render_load") or []:
        lines.append(f"update B={r['batch_size']} beside {r['n_render_procs']} rendering processes: "
                     f"{r['ms_per_update_loaded']:.3f} ms (alone {r['ms_per_update_alone']:.3f} ms)")
    rp = result.get("replay")
    if rp:
        lines.append(f"replay (capacity {rp['capacity']:,}, full): add {rp['add_ms']:.3f} ms (host inputs) / "
                     f"{rp['add_ms_device_inputs']:.3f} ms (device inputs); sample B={rp['sample_batch_size']} "
                     f"{rp['sample_ms']:.3f} ms")
    ref = result["reference"]
    sp = ref.get("speedup_b128_k1")
    lines.append(f"reference: released PyTorch {ref['ms_per_update']:.1f} ms/update at B=128 on H200; target "
                 f"{TARGET_MS_B128} ms; speed-up at B=128 K=1: {_fmt(sp, '.1f') + 'x' if sp else 'n/a (no B=128 run)'}")
    return "\n".join(lines)


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = result["records"]
    bss = sorted({r["batch_size"] for r in recs})
    ks = sorted({(r["fused_k"], r.get("schedule", "cond")) for r in recs})  # one bar group per (K, schedule)
    width = min(0.8, 0.3 * len(ks)) / len(ks)
    fig, ax = plt.subplots(figsize=(max(6.5, 1.2 * len(bss) * len(ks) + 3.0), 5.0))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, (k, sch) in enumerate(ks):
        xs, ys = [], []
        for i, bs in enumerate(bss):
            r = next((r for r in recs if r["batch_size"] == bs and (r["fused_k"], r.get("schedule", "cond"))
                      == (k, sch)), None)
            if r is not None:
                xs.append(i + (j - (len(ks) - 1) / 2) * width)
                ys.append(r["ms_per_update"])
        bars = ax.bar(xs, ys, width * 0.95, label=f"K={k}" + (f" (plain jit, schedule {sch})" if k == 1 else " fused (lax.scan)"),
                      color=colors[j % len(colors)])
        for b, y in zip(bars, ys):
            ax.annotate(f"{y:.3g} ms", (b.get_x() + b.get_width() / 2, y), ha="center", va="bottom", fontsize=8,
                        xytext=(0, 2), textcoords="offset points")
    ax.set_yscale("log")
    ax.axhline(TARGET_MS_B128, color="crimson", ls="--", lw=1.2, label=f"target {TARGET_MS_B128} ms/update @ B=128")
    ax.axhline(REFERENCE["ms_per_update"], color="gray", ls=":", lw=1.2,
               label=f"released PyTorch, H200, B=128: {REFERENCE['ms_per_update']:.0f} ms")
    ys_all = [r["ms_per_update"] for r in recs] + [TARGET_MS_B128, REFERENCE["ms_per_update"]]
    ax.set_ylim(min(ys_all) / 2.5, max(ys_all) * 3.0)
    ax.set_xlim(-0.6, len(bss) - 0.4)
    ax.set_xticks(range(len(bss)))
    ax.set_xticklabels([str(b) for b in bss])
    ax.set_xlabel("batch size")
    ax.set_ylabel("ms per update (log scale)")
    cfg = result["config"]
    ax.set_title(f"AMBS update cost on {result['device_kind']}\n({cfg['loss_form']} losses, {cfg['precision']}"
                 f"{', tiny net' if cfg['tiny_net'] else ''}; median of {cfg['windows']} windows)", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)
    ax.grid(axis="y", which="major", alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _versions() -> dict:
    import flax
    import optax

    try:
        import jaxlib

        jaxlib_v = jaxlib.__version__
    except Exception:  # noqa: BLE001
        jaxlib_v = None
    return {"jax": jax.__version__, "jaxlib": jaxlib_v, "flax": flax.__version__, "optax": optax.__version__,
            "numpy": np.__version__, "python": platform.python_version()}


# ----------------------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------------------
def _result(ns, args, dev, cfg, records, seed_records, stages, render_records, rep, complete: bool) -> dict:
    """The JSON record of a benchmark run; `complete` is False while (or if) it was cut short."""
    b128 = next((r for r in records if r["batch_size"] == 128 and r["fused_k"] == 1), None)
    reference = dict(REFERENCE)
    reference["speedup_b128_k1"] = REFERENCE["ms_per_update"] / b128["ms_per_update"] if b128 else None
    reference["meets_target_b128_k1"] = (b128["ms_per_update"] <= TARGET_MS_B128) if b128 else None
    return {
        "device_kind": dev.device_kind,
        "platform": dev.platform,
        "device_count": jax.device_count(),
        "host_cpu_count": os.cpu_count(),
        "versions": _versions(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m experiments.benchmark" + "".join(" " + shlex.quote(a) for a in args),
        "git_commit": git_commit(),
        "config": {
            "agent": ns.agent,
            "loss_form": ns.loss_form,
            "precision": ns.precision,
            "precision_note": "bfloat16 = conv trunk compute only (params and everything else float32)",
            "conv_impl": ns.conv_impl,
            "tiny_net": ns.tiny_net,
            "quick": ns.quick,
            "obs_shape": list(OBS_SHAPE),
            "action_dim": ACTION_DIM,
            "batch_sizes": ns.batch_sizes,
            "fused": ns.fused,
            "schedules": ns.schedules,
            "flat_optimizers": ns.flat_optimizers,
            **({"pses_pairs": f"4 synthetic trajectories of {ns.pses_steps} steps, 2 pairs"}
               if ns.agent == "drq_pses" else {}),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "iters": ns.iters,
            "windows": ns.windows,
            "warmup": ns.warmup,
            "seed": ns.seed,
            "timing": "median over windows of (wall time of back-to-back calls, blocked at the window's end) / "
                      "updates; fused-K windows make ceil(iters / K) calls",
            "flops": "XLA cost_analysis of the K=1 program; fused records reuse it per update. On the GPU it leaves "
                     "out the convolutions (cuDNN custom calls), so tflops_per_s there is not the achieved rate",
            "model_flops": "convolutions and matmuls of one update counted from its jaxpr (2 per multiply-add; the "
                           "backward convolutions as autodiff writes them, their padding / dilation zeros included): "
                           "the same on every backend; model_tflops_per_s = that / measured time",
            "peak_bytes_in_use": "device-wide peak so far in this process (never reset): cumulative over records",
            "learner": dataclasses.asdict(cfg),
        },
        "complete": complete,
        "records": records,
        "seed_records": seed_records,
        "stages": stages,
        "render_load": render_records,
        "replay": rep,
        "reference": reference,
    }


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    parsed = parser.parse_args(args)
    if parsed.replot:
        if not parsed.plot or parsed.plot == "none":
            parser.error("--replot needs --plot PNG")
        with open(parsed.replot) as f:
            plot(json.load(f), parsed.plot)
        print(f"[benchmark] wrote {parsed.plot}")
        return 0
    ns = resolve(parsed)
    dev = jax.devices()[0]
    kw = dict(loss_form=ns.loss_form, conv_dtype=ns.precision, conv_impl=ns.conv_impl,
              flat_optimizers=ns.flat_optimizers,
              **(TINY_NET if ns.tiny_net else {}), **(TINY_SLAC if ns.tiny_net and ns.agent == "slac" else {}))
    if ns.agent == "slac" and (max(ns.fused) > 1 or ns.breakdown or ns.seeds or ns.render_load):
        parser.error(SLAC_ONLY_K1)
    cfg = (_config.agent_config(ns.agent, **kw) if hasattr(_config, "agent_config")
           else LearnerConfig(**kw).validate())
    k_state = jax.random.key(ns.seed)
    # synthetic data from XLA's RngBitGenerator: compiles in < 1 s on CPU (threefry takes ~4 s per shape)
    k_data, k_replay = jax.random.split(jax.random.key(ns.seed, impl="rbg"))

    records, seed_records, stages, render_records, rep = [], [], [], [], None
    pse = synthetic_pse(jax.random.fold_in(k_state, 0x95E5), ns.pses_steps) if cfg.representation == "pses" else None

    def save(complete: bool):
        """Write the JSON after every record, so a run cut short (a device call's time limit) keeps what it timed."""
        result = _result(ns, args, dev, cfg, records, seed_records, stages, render_records, rep, complete)
        os.makedirs(os.path.dirname(os.path.abspath(ns.out)), exist_ok=True)
        tmp = ns.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(result, f, indent=2)
        os.replace(tmp, ns.out)
        return result

    for bs in ns.batch_sizes:
        state = agents.learner_module(cfg).create(cfg, OBS_SHAPE, ACTION_DIM, k_state)
        flops1 = None
        for k, schedule in [(1, sch) for sch in ns.schedules] + [(k, "cond") for k in ns.fused if k > 1]:
            rec, state, f = bench_update(state, bs, k, ns, jax.random.fold_in(k_data, 1000 * bs + k), flops1,
                                         schedule, pse)
            flops1 = f if k == 1 else flops1
            records.append(rec)
            print(f"[benchmark] B={bs} K={k} schedule {schedule}: {rec['ms_per_update']:.3f} ms/update (compile "
                  f"{rec['compile_s']:.1f} s)", flush=True)
            save(False)
        del state

    if ns.breakdown:
        state = learner.create(cfg, OBS_SHAPE, ACTION_DIM, k_state)
        stages = bench_breakdown(state, ns.batch_sizes[0], ns, jax.random.fold_in(k_data, 999), pse)
        del state
        save(False)

    if ns.render_load:
        render_records = bench_render_load(learner.create(cfg, OBS_SHAPE, ACTION_DIM, k_state), ns.batch_sizes[0],
                                           ns.render_load, ns, jax.random.fold_in(k_data, 555))
        save(False)

    for strategy in ns.seed_strategies if ns.seeds else []:
        for n in ns.seeds:
            rec = bench_seeds(cfg, n, ns.batch_sizes[0], ns, jax.random.fold_in(k_state, 77), strategy,
                              ns.schedules[0])
            seed_records.append(rec)
            print(f"[benchmark] {n} seeds ({strategy}), B={rec['batch_size']}: {rec['ms_per_call']:.3f} ms per call "
                  f"= {rec['seed_updates_per_s']:.0f} seed-updates/s", flush=True)
            save(False)

    rep = bench_replay(ns, k_replay) if ns.replay_capacity > 0 else None

    result = save(True)
    if ns.plot:
        plot(result, ns.plot)
    print(table(result))
    print(f"[benchmark] wrote {ns.out}" + (f" and {ns.plot}" if ns.plot else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
