"""The host-side training loop (docs/SPEC.md §4): seed steps, catch-up updates, one update per agent step,
evaluation, logging, checkpoints, resume. No maths here: the learner and the replay are jitted pure functions.

Per agent step the host (1) gets the action (the policy's jitted `act`, or uniform noise in the seed phase),
(2) dispatches ONE jitted call that samples a batch from the device replay and runs the update (returning
immediately: JAX dispatch is asynchronous), (3) steps dm-control on the CPU while the device computes, and
(4) dispatches the replay insertion of the new frame. The update samples before the new transition is added,
the released code's order. Learner metrics are summed on the device and fetched once per episode. With the mjx
backend (3) is one more device call, and actions and rewards stay on the device: the host waits for nothing
within an episode, so it can queue steps ahead of the device instead of leaving it idle between them.

Several worlds per seed (`RunConfig.worlds_per_seed` W > 1): an agent step acts in all W worlds at once (one
batched `act`), inserts their W transitions together (the replay's stride) and is followed by
`updates_per_step` updates (default W, one per transition); env steps, the seed phase and the replay capacity
count transitions of all worlds, so a W-world run and a one-world run of the same `env_steps` see the same
amount of data.

This module is the loop: `train` opens a session (`Run`: configs, run directories, placement, checkpointers,
envs), restores its state (`LoopState`), and `_Loop` runs the agent steps (act, learn, step the envs), the
episodes' ends (logs, evaluation, checkpoints, stops) and the finish. What it calls lives by job: the jitted
all-seeds programs in `ambs_jax.steps`, the seed axis's placement in `ambs_jax.placement`, run directories in
`ambs_jax.rundir`, evaluation in `ambs_jax.evaluation`, the envs and their pools in `ambs_jax.envs.pool`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ambs_jax import agents, pses_data, replay
from ambs_jax.checkpoint import Checkpointer
from ambs_jax.config import UPDATE_SCHEDULES, RunConfig, resolve_mjx_physics
from ambs_jax.envs.pool import EnvPool, open_pool
from ambs_jax.evaluation import evaluate
from ambs_jax.logging import CSVLog, TensorBoard, save_video
from ambs_jax.placement import Placement, put_seed, seed_abstract, seed_local, stack
from ambs_jax.rundir import (ResumeError, Timings, check_resume_budget, eval_csv_last_step, expand_resume_dirs,
                             load_conv_trunk, make_run_dirs, remove_empty_dirs, resume_configs,
                             resumed_replay_capacity, seed_configs, write_run_config, write_timing)
from ambs_jax.steps import SEED_UPDATES, make_act_fns, make_step_fn, metric_names, resolve_update_schedule, zero_acc

# the loop's public face; the pieces it is made of live in ambs_jax.steps / placement / rundir / evaluation and
# ambs_jax.envs.pool
__all__ = ["train", "DivergenceError", "ResumeError", "UPDATE_SCHEDULES", "SEED_UPDATES", "resolve_update_schedule",
           "CATCHUP_POLL"]

CATCHUP_POLL = 10  # catch-up updates between checks for a stop signal
NEVER = 2**62  # "no further evaluation / checkpoint" (JSON-safe, unlike inf)


class DivergenceError(RuntimeError):
    pass


# ----------------------------------------------------------------------------------------------------------
# the loop's state
# ----------------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Counters:
    """Where the loop is: what every seed's checkpoint keeps as its `loop` entry (with the seed's own RNG states
    and last eval return added: `seed_loop_state`)."""
    agent_step: int = 0
    episode: int = 0  # episodes done (all worlds of a seed)
    next_eval: int = NEVER  # the env step of the next evaluation
    next_checkpoint: int = NEVER
    mid_episode: bool = False  # always False since checkpoints are written at episode ends only
    wall_time: float = 0.0  # seconds of all sessions so far
    refill_until: int | None = None  # a resume without the replay: random actions until this agent step

    @classmethod
    def fresh(cls, cfg: RunConfig) -> Counters:
        return cls(next_eval=cfg.eval_every if cfg.eval_every else NEVER,
                   next_checkpoint=cfg.checkpoint_every if cfg.checkpoint_every else NEVER)

    @classmethod
    def from_checkpoint(cls, loop: dict) -> Counters:
        """From a checkpoint's `loop` entry (its per-seed keys left out)."""
        return cls(**{f.name: loop[f.name] for f in dataclasses.fields(cls) if f.name in loop})

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        if self.refill_until is None:
            del out["refill_until"]
        return out


@dataclasses.dataclass
class Catchup:
    """A catch-up that a stop cut short: the updates done, the agent step's actions (N, ...) (chosen before the
    catch-up, by the policy as it was then) and the seeds' metric sums so far; at the stop also the env RNG states
    of before the episode's reset (the replay already holds the reset frame)."""
    done: int
    action: Any
    acc: dict
    rngs: list | None = None


@dataclasses.dataclass
class Episode:
    """The training episode in progress: its per-env returns ((N,) or (N, W); a device array with the mjx backend
    until the episode's end), agent steps, and the host time spent in env steps and in act + update."""
    ret: Any
    steps: int = 0
    t_env: float = 0.0
    t_learn: float = 0.0
    t_start: float = dataclasses.field(default_factory=time.time)


@dataclasses.dataclass
class LoopState:
    """Everything the loop changes as it runs."""
    state: Any  # the seeds' learner.TrainState, stacked
    buffer: Any  # their device replays, stacked
    act_keys: Any  # (N,) exploration keys
    np_rngs: list  # per seed: the host RNG of its random actions (the seed phase)
    metric_names: list  # the learner metrics summed in `acc`
    counters: Counters
    last_eval: list  # per seed: its last eval return (None: none yet)
    alive: np.ndarray  # per seed: False once its metrics turned non-finite (dropped)
    pending: Catchup | None = None  # a resumed catch-up, to finish first
    acc: dict | None = None  # the seeds' metric sums this episode, on the device
    obs: Any = None
    history: Any = None  # what the policy reads (agents.init_history / push_history; AMBS: obs itself)
    before_reset: list | None = None  # the env RNG states of before this episode's reset
    episode: Episode | None = None
    timings: Timings = dataclasses.field(default_factory=Timings)
    wall0: float = 0.0  # the time.time() at which the run's wall_time was 0
    session_start: float = 0.0


@dataclasses.dataclass
class Run:
    """What a session fixes before its loop starts: the seeds' configs and run directories, where their arrays
    live and the jitted programs for them, their checkpointers and env pool, and the numbers these decide."""
    cfg: RunConfig
    cfgs: list
    dirs: list
    resumed: bool
    placement: Placement
    step_fn: Callable  # make_step_fn's
    act_fn: Callable  # exploration (several worlds per seed: explore_worlds)
    act_eval_fn: Callable
    ckpts: list
    latest: int | None  # the seeds' latest checkpoint (agent step; None: none)
    pool: EnvPool
    replay_capacity: int | None  # a resumed run's, from its config.json
    say: Callable
    pse: Any = None  # drq_pses: the trajectory pairs (pses.PSEData) every update reads; None for other agents
    # decided by the above (__post_init__)
    n: int = dataclasses.field(init=False)  # seeds
    ar: int = dataclasses.field(init=False)  # action repeat
    obs_shape: tuple = dataclasses.field(init=False)
    action_dim: int = dataclasses.field(init=False)
    max_episode: int = dataclasses.field(init=False)  # agent steps of an episode
    frame_shape: tuple = dataclasses.field(init=False)
    worlds: int = dataclasses.field(init=False)
    spa: int = dataclasses.field(init=False)
    per_step: int = dataclasses.field(init=False)
    per_env: tuple = dataclasses.field(init=False)
    seed_agent_steps: int = dataclasses.field(init=False)
    total_agent_steps: int = dataclasses.field(init=False)
    capacity: int = dataclasses.field(init=False)
    catchup_n: int = dataclasses.field(init=False)  # updates of the catch-up that begins learning
    where: Path = dataclasses.field(init=False)  # the run directory, or the seeds' group directory
    result: Any = dataclasses.field(init=False)

    def __post_init__(self):
        cfg = self.cfg
        self.n = len(self.cfgs)
        self.ar, self.obs_shape, self.action_dim, self.max_episode = self.pool.spaces()
        self.frame_shape = self.obs_shape[:2] + (3,)
        self.worlds = W = cfg.worlds_per_seed  # worlds per seed, stepped together: an agent step is W transitions
        self.spa = self.ar * W  # env steps per agent step (all of a seed's worlds)
        self.per_step = cfg.updates_per_step or W  # updates per agent step once learning runs
        self.per_env = (self.n, W) if W > 1 else (self.n,)  # the shape of the loop's per-env rewards (and returns)
        self.seed_agent_steps = math.ceil(cfg.seed_steps / W)
        self.total_agent_steps = math.ceil(cfg.env_steps / self.spa)
        # the buffer never holds more than the run's transitions; a resumed (possibly extended) run keeps its size
        self.capacity = self.replay_capacity or min(cfg.capacity, self.total_agent_steps * W + 1)
        self.catchup_n = cfg.seed_steps if cfg.catchup_updates is None else cfg.catchup_updates
        self.where = self.dirs[0] if self.n == 1 else self.dirs[0].parent
        self.result = self.dirs[0] if self.n == 1 else self.dirs  # what train returns


# ----------------------------------------------------------------------------------------------------------
# resume
# ----------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _released_on_error(pool, ckpts):
    """Close the env pool and the checkpointers if the body raises (a refused resume leaves no workers)."""
    try:
        yield
    except BaseException:
        pool.close()
        for ck in ckpts:
            ck.close()
        raise


PER_SEED_LOOP_KEYS = ("env_rng", "eval_rng", "np_rng", "last_eval_return", "catchup")


def restore_seeds(ckpts, state, buffer, placement, pool, np_rngs, last_eval, save_replay: bool):
    """Each seed's latest checkpoint into the stacked `state` / `buffer`, its env RNGs into `pool`, its host RNG
    into `np_rngs` and its last eval return into `last_eval` -> (state, buffer, Counters of seed 0, the seeds'
    "catchup" entries (None unless a stop inside the catch-up wrote the checkpoint: see `pending_catchup`),
    whether every checkpoint held a replay)."""
    restored_all, loop, catchups = True, None, []
    for k, ck in enumerate(ckpts):
        s_k, loop_k, r_k = ck.restore(seed_abstract(state, placement),
                                     seed_abstract(buffer, placement) if save_replay else None)
        state = put_seed(state, k, s_k)
        if r_k is not None:
            buffer = put_seed(buffer, k, r_k)
        restored_all &= r_k is not None
        pool.set_rng_state(k, (loop_k["env_rng"], loop_k["eval_rng"]))
        np_rngs[k].bit_generator.state = loop_k["np_rng"]
        last_eval[k] = loop_k.get("last_eval_return")
        catchups.append(loop_k.get("catchup"))
        if k == 0:
            loop = Counters.from_checkpoint({key: v for key, v in loop_k.items() if key not in PER_SEED_LOOP_KEYS})
        del s_k, r_k
    return state, buffer, loop, (catchups if catchups[0] is not None else None), restored_all


def pending_catchup(per_seed, restored_all: bool, placement) -> Catchup | None:
    """The catch-up a resumed run must finish first, or None. Its checkpoint was written by a stop between the
    catch-up updates that begin an episode: `per_seed` (the seeds' "catchup" entries) holds the updates done,
    each seed's action of that agent step and its metric sums so far, and the env RNGs are those of before the
    episode's reset. -> its `Catchup` (action (N, ...) float32, the sums on the device). Without the replay (the
    run refills it first) the catch-up starts afresh."""
    if not per_seed or not restored_all:
        return None
    acc = {name: jnp.asarray([p["acc"][name] for p in per_seed], jnp.int32 if name == "n_updates" else jnp.float32)
           for name in per_seed[0]["acc"]}
    return Catchup(done=int(per_seed[0]["done"]), action=np.asarray([p["action"] for p in per_seed], np.float32),
                   acc=placement.put(acc))


def seed_loop_state(counters: Counters, k: int, rngs, np_rng, last_eval_k, catchup: Catchup | None = None,
                    sums=None) -> dict:
    """Seed k's checkpointed loop state: the shared `counters`, its env (rngs: (train, eval)) and host RNG states
    and last eval return; with `catchup` (a stop between catch-up updates) and `sums` (the metric sums so far, on
    the host), what `pending_catchup` reads back."""
    out = dict(counters.to_dict(), env_rng=rngs[0], eval_rng=rngs[1], np_rng=np_rng.bit_generator.state,
               last_eval_return=last_eval_k, mid_episode=False)
    if catchup is not None:
        out["catchup"] = {"done": catchup.done, "action": np.asarray(catchup.action)[k].tolist(),
                          "acc": {name: v[k].item() for name, v in sums.items()}}
    return out


# ----------------------------------------------------------------------------------------------------------
# stops, progress, waiting for the device
# ----------------------------------------------------------------------------------------------------------
class _Stop:
    """SIGINT / SIGTERM. The first asks for a clean stop: the loop checkpoints and exits at the end of the
    episode in progress (at most 1,000 env steps away), or between the catch-up updates that begin an episode,
    so a resume continues exactly. A second one stops at once (KeyboardInterrupt), keeping the last checkpoint."""

    def __init__(self, say=print):
        self.signal = None
        self.say = say
        self._old = {}
        self._noted = False

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.signal is not None:  # second signal: give up at once
            print(f"\n[run] received a second {name}: stopping at once; the last checkpoint is kept", flush=True)
            raise KeyboardInterrupt
        self.signal = signum
        print(f"\n[run] received {name}: checkpointing and stopping at the end of this episode (in a catch-up that "
              f"begins one: after the update in progress); send it again to stop at once, keeping the last "
              f"checkpoint", flush=True)

    def note(self, text: str) -> None:
        """Say once how far the clean stop is."""
        if not self._noted:
            self._noted = True
            self.say(text)

    def episode_left(self, agent_steps: int, spa: int) -> None:
        """If a stop was asked for: say (once) that it comes at this episode's end, `agent_steps` away."""
        if self.signal is not None:
            self.note(f"[run] stopping at this episode's end, {agent_steps:,} agent steps ({agent_steps * spa:,} env "
                      "steps) away")

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


class _Progress:
    """The run's tqdm bar (nothing without `enabled`): env frames done, the phase in its postfix (seed, catch-up
    k/N, learning, eval) and the rate of the current phase only. The rate restarts when the phase changes (the
    seed phase's random actions run many times faster than learning), and the seed and catch-up phases show no
    ETA (their rates say nothing of the learning phase's)."""

    NO_ETA = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]"

    def __init__(self, enabled: bool, total: int, initial: int, desc: str, file=None):
        self.bar, self.work, self.stats, self.shown = None, None, {}, None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="frame", dynamic_ncols=True, desc=desc,
                            mininterval=1.0, file=file)

    def set_phase(self, phase: str, detail: str | None = None) -> None:
        """Show `phase` (detail: its text, e.g. "catch-up 10/1000"); seed, catch-up and learning restart the
        rate when they begin, eval keeps it (its time is part of the learning phase's)."""
        b = self.bar
        if b is None or self.shown == (phase, detail):  # called every learning step: draws only a change
            return
        self.shown = (phase, detail)
        if phase != "eval" and phase != self.work:
            from tqdm.std import EMA

            self.work = phase
            b.bar_format = None if phase == "learning" else self.NO_ETA
            b._ema_dn, b._ema_dt = EMA(b.smoothing), EMA(b.smoothing)  # tqdm's rate: these EMAs, else n / elapsed
            b.initial = b.last_print_n = b.n
            b.last_print_t = b._time()
        b.set_postfix({"phase": detail or phase}, **self.stats)  # the phase first

    def set_stats(self, **stats) -> None:
        self.stats, self.shown = stats, None
        if self.bar is not None:
            self.set_phase(self.work or "learning")

    def advance(self, frames: int) -> None:
        if self.bar is not None:
            self.bar.update(frames)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _catch_up(step_fn, state, buffer, acc, schedule_step: int, done: int, total: int, batch_size: int, stop,
              progress, stoppable: bool):
    """Catch-up updates `done`..`total`-1, all at `schedule_step`. Dispatch runs ahead of the device and a
    signal handler runs only between Python bytecodes, so the host waits for the device about every 0.5 s
    (at most CATCHUP_POLL updates) to show the progress and look for a stop. Returns (state, acc, updates done):
    fewer than `total` when a stop came and the catch-up may stop there (`stoppable`: it began an episode, so
    a resume can redo the reset); one that began mid-episode runs to its end first (the stop is at the episode's)."""
    poll, sched = 1, int(schedule_step)
    while done < total:
        t0, k = time.time(), min(poll, total - done)
        for _ in range(k):
            state, acc = step_fn(state, buffer, acc, sched, batch_size=batch_size)
        wait_ready(acc)
        done += k
        per = (time.time() - t0) / k
        poll = max(1, min(CATCHUP_POLL, int(0.5 / max(per, 1e-9))))
        progress.set_phase("catch-up", f"catch-up {done}/{total} ({per:.2g} s/update)")
        if stop.signal is not None and done < total:
            if stoppable:
                break
            stop.note(f"[run] this catch-up began mid-episode: its {total - done:,} remaining updates run first, "
                      "then the episode's steps; send the signal again to stop at once")
    return state, acc, done


def wait_ready(tree, poll_s: float = 1e-3):
    """Wait for the device arrays of `tree` in short sleeps, not in one blocking call: Python runs a signal
    handler only between bytecodes, so while block_until_ready waits (an update of the full network takes
    ~20 s on a 2-core CPU) a SIGINT would go unanswered until it returns."""
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if isinstance(x, jax.Array)]
    while not all(x.is_ready() for x in leaves):
        time.sleep(poll_s)
    return tree


# ----------------------------------------------------------------------------------------------------------
# setting a session up
# ----------------------------------------------------------------------------------------------------------
def _checked_config(cfg: RunConfig, seed_update: str, update_schedule: str) -> RunConfig:
    """`cfg` validated, the mjx backend's physics resolved (config.json records the simulator this run uses, not
    "auto"); the session's choices refused before anything is written."""
    cfg.validate()
    if cfg.env_backend == "mjx":
        cfg = cfg.replace(mjx_physics=resolve_mjx_physics(cfg.mjx_physics))
    if seed_update not in SEED_UPDATES:
        raise ValueError(f"seed_update={seed_update!r}: choose one of {SEED_UPDATES}")
    resolve_update_schedule(update_schedule)
    if cfg.learner.representation == "pses":
        pses_data.check_policy_dir(cfg)  # a one-line refusal before anything is built or written
    return cfg


def _session_configs(cfg: RunConfig, resume, seeds):
    """(the seeds' configs, their run directories (None for a fresh run: made once the placement is checked),
    the resumed runs' replay capacity (None for a fresh run))."""
    if resume is None:
        return seed_configs(cfg, [cfg.seed] if seeds is None else seeds), None, None
    dirs = expand_resume_dirs(resume)
    cfgs = resume_configs(cfg, dirs)
    if seeds is not None and list(seeds) != [c.seed for c in cfgs]:
        raise ResumeError(f"--seeds {list(seeds)} differs from the resumed runs' seeds {[c.seed for c in cfgs]}")
    return cfgs, dirs, resumed_replay_capacity(dirs)


def _open_checkpoints(dirs, resumed: bool):
    """(the seeds' checkpointers, their latest step); a resume whose seeds' latest checkpoints differ is refused
    before any env or state is built."""
    ckpts = [Checkpointer(d / "checkpoints") for d in dirs]
    latest = [ck.latest_step() for ck in ckpts]
    if resumed and len(set(latest)) > 1:
        for ck in ckpts:
            ck.close()
        raise ResumeError("the seeds' latest checkpoints are at different agent steps ("
                          + ", ".join(f"{d}: {s}" for d, s in zip(dirs, latest)) + "): resume them one by one")
    return ckpts, latest[0]


def _open_env_pool(cfg: RunConfig, cfgs, dirs, ckpts, workers: bool | None, fresh: bool) -> EnvPool:
    """`open_pool`; if it fails, the checkpointers are closed and a fresh run leaves no empty run directory (a
    refused input, say a background source without frames)."""
    try:
        return open_pool(cfgs, workers, check_seed_phase=fresh)
    except BaseException:
        for ck in ckpts:
            ck.close()
        if fresh:
            for d in dirs:
                remove_empty_dirs(d / "checkpoints", stop_at=Path(cfg.log_dir))
        raise


def _open_run(cfg: RunConfig, resume, seeds, env_workers, shard_seeds, seed_update: str, update_schedule: str,
              say) -> Run:
    """The session's `Run`: every refusal (configs, placement, checkpoints, envs, budget) comes before
    config.json changes."""
    cfgs, dirs, replay_capacity = _session_configs(cfg, resume, seeds)
    placement = Placement(len(cfgs), shard_seeds)  # refuses an uneven split before anything is written
    pse = None
    if cfg.learner.representation == "pses":  # collected before any run directory is made (a resume: again)
        pse, _ = pses_data.collect(cfg, say=say, sharding=placement.one)
    if resume is None:
        dirs = make_run_dirs(cfgs)
    step_fn = make_step_fn(placement, seed_update, update_schedule, pse)
    explore_fn, explore_worlds_fn, act_eval_fn = make_act_fns(placement)
    ckpts, latest = _open_checkpoints(dirs, resume is not None)
    pool = _open_env_pool(cfg, cfgs, dirs, ckpts, env_workers, fresh=resume is None)
    run = Run(cfg, cfgs, dirs, resume is not None, placement, step_fn,
              explore_fn if cfg.worlds_per_seed == 1 else explore_worlds_fn, act_eval_fn, ckpts, latest, pool,
              replay_capacity, say, pse)
    if run.resumed and latest is not None:  # refused before config.json changes
        with _released_on_error(pool, ckpts):
            check_resume_budget(cfg.env_steps, latest, run.spa, run.where)
    W = run.worlds
    say(f"[run] {cfg.task}: action repeat {run.ar}, {cfg.env_steps:,} env steps = {run.total_agent_steps:,} agent "
        "steps" + (f" of {W} worlds per seed, {run.per_step} updates each" if W > 1 else "")
        + (f", {run.n} seeds {[c.seed for c in cfgs]}" if run.n > 1 else "")
        + f", device {placement.describe()}, run dir {run.where}")
    return run


def _fresh_learners(run: Run):
    """(every seed's new TrainState, stacked (a fresh run's conv trunk copied from cfg.init_encoder), their
    exploration keys (N,))."""
    states, act_keys = [], []
    for c in run.cfgs:
        k_learner, k_act = jax.random.split(jax.random.PRNGKey(c.seed))
        s = agents.learner_module(c.learner).create(c.learner, run.obs_shape, run.action_dim, k_learner)
        if c.init_encoder and not run.resumed:
            s = load_conv_trunk(s, c.init_encoder)
        states.append(s)
        act_keys.append(k_act)
    cfg = run.cfg
    if cfg.init_encoder and not run.resumed:
        run.say(f"[run] conv trunk initialised from {cfg.init_encoder}" + (" (frozen)" if cfg.learner.freeze_conv
                                                                             else ""))
    return stack(states), jnp.stack(act_keys)


def _start_state(run: Run, quiet: bool) -> LoopState:
    """The loop's state at the session's start: fresh learners and replays, then (a resume) every seed's latest
    checkpoint in them."""
    state, k_act = _fresh_learners(run)
    # made in place: with the seeds sharded, each device allocates only its own seeds' buffers
    buffer = jax.jit(partial(replay.init, run.capacity, run.frame_shape, run.action_dim, run.max_episode,
                             verbose=not quiet, n=run.n, devices=len(run.placement.devices), stride=run.worlds),
                     out_shardings=run.placement.stacked)()
    # committed to the device, as the arrays a checkpoint restores are: jit keys its cache on committedness, so a
    # fresh and a resumed run then share one compilation of each step (a mix compiled the update 3 times on resume)
    state, buffer, k_act = run.placement.put((state, buffer, k_act))  # one device: aliases, no copy
    s = LoopState(state=state, buffer=buffer, act_keys=k_act, np_rngs=[np.random.default_rng(c.seed) for c in run.cfgs],
                  metric_names=metric_names(state, run.obs_shape, run.action_dim, pse=run.pse),
                  counters=Counters.fresh(run.cfg),
                  last_eval=[None] * run.n, alive=np.ones(run.n, bool))
    if run.resumed and run.latest is not None:
        _restore(run, s)
    elif run.resumed:
        run.say(f"[run] {run.where} has no complete checkpoint yet: starting from scratch")
    return s


def _restore(run: Run, s: LoopState) -> None:
    """Every seed's latest checkpoint into `s` (a damaged one is refused before config.json changes), and what
    the session owes first: a catch-up that a stop cut short, or refilling a replay the checkpoint lacks."""
    with _released_on_error(run.pool, run.ckpts):
        s.state, s.buffer, s.counters, catchups, restored_all = restore_seeds(
            run.ckpts, s.state, s.buffer, run.placement, run.pool, s.np_rngs, s.last_eval, run.cfg.save_replay)
    s.pending = pending_catchup(catchups, restored_all, run.placement)
    c = s.counters
    if not restored_all:
        run.say("[run] checkpoint holds no replay: refilling it with seed_steps random actions before learning")
        c.refill_until = c.agent_step + run.seed_agent_steps
    run.say(f"[run] resumed from {run.where} at agent step {c.agent_step:,} (env step {c.agent_step * run.spa:,})"
            + (" (mid-episode: starting a new episode)" if c.mid_episode else "")
            + (f", {s.pending.done:,} catch-up updates done" if s.pending else ""))


def _open_logs(run: Run, names, truncate_after: int | None):
    """Every seed's train.csv, eval.csv (a resumed run's cut after its checkpoint) and TensorBoard writer."""
    fields_train = ["env_step", "agent_step", "episode", "episode_return", "fps", "env_ms", "learner_ms",
                    "n_updates", "wall_time"] + names
    train_csvs = [CSVLog(d / "train.csv", fields_train, truncate_after=truncate_after) for d in run.dirs]
    eval_csvs = [CSVLog(d / "eval.csv", ["env_step", "agent_step", "episode", "eval_return_mean",
                                         "eval_return_std", "eval_returns", "wall_time"],
                        truncate_after=truncate_after) for d in run.dirs]
    return train_csvs, eval_csvs, [TensorBoard(d / "tb") for d in run.dirs]


# ----------------------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------------------
class _Loop:
    """One session's agent steps: act, learn, step the envs and insert into the replay; at an episode's end log
    it, evaluate and checkpoint when due, stop if asked; at the budget's end finish (final eval, checkpoint,
    timing.json). `s` (a `LoopState`) is everything that changes."""

    def __init__(self, run: Run, s: LoopState, progress: bool, stop_after: int | None):
        self.run, self.s, self.stop_after, self.stop = run, s, stop_after, None
        c = s.counters
        self.train_csvs, self.eval_csvs, self.tbs = _open_logs(
            run, s.metric_names, c.agent_step * run.spa if run.resumed else None)
        need = (replay.nbytes(run.capacity, run.frame_shape, run.action_dim, run.max_episode, stride=run.worlds)
                if run.cfg.save_replay else 0)
        self.min_free_bytes = int(1.1 * need) + (64 << 20)
        s.acc = zero_acc(s.metric_names, run.n, run.placement) if s.pending is None else s.pending.acc
        s.episode = Episode(np.zeros(run.per_env))
        s.wall0 = time.time() - c.wall_time
        s.session_start = time.time()
        self.bar = _Progress(progress, run.total_agent_steps * run.spa, c.agent_step * run.spa,
                             run.cfg.task + (f" x{run.n} seeds" if run.n > 1 else ""))
        self.learn_from = max(run.seed_agent_steps, c.refill_until or 0)
        # the mjx backend keeps actions and rewards on the device, so the host queues agent steps without waiting
        # for them (it waits once an episode, for the metrics); the dmc backend's envs need host actions
        self.masked = jnp.where if run.pool.on_device else np.where
        self.rand_shape = (run.action_dim,) if run.worlds == 1 else (run.worlds, run.action_dim)

    def execute(self):
        """The session from its first reset to its end -> the run directory (one seed) or the list of them."""
        try:
            self.start_episode(first=True)
            with _Stop(self.run.say) as self.stop:
                finished = self.steps()
                if finished:
                    self.finish()
        finally:
            self.close()
        if finished:
            self.say_done()
        return self.run.result

    def steps(self) -> bool:
        """The agent steps up to the budget -> False if a stop (a signal, --stop-after) ended them first."""
        run, s, c = self.run, self.s, self.s.counters
        if c.agent_step == 0 and run.cfg.eval_every > 0:
            self.run_eval()  # the untrained policy, at env step 0 (as the released code)
        self.bar.set_phase("seed" if c.agent_step < self.learn_from else "learning")
        while c.agent_step < run.total_agent_steps:
            step = c.agent_step
            t0 = time.time()
            action = self.act(step)
            if step >= self.learn_from and not self.learn(step, action, t0):
                return False
            done = self.env_step(action, t0)
            if not done.all():
                self.stop.episode_left(run.max_episode - s.episode.steps, run.spa)  # a stop waits for the episode's end
                continue
            if not self.end_of_episode():
                return False
        return True

    def start_episode(self, first: bool = False) -> None:
        """Reset the training envs, keeping the RNG states of before the reset (for a stop in the catch-up that
        begins the episode), and start the episode in the replay (a resumed catch-up's replay holds it already)."""
        run, s = self.run, self.s
        if not first:
            s.episode.t_start = time.time()
        s.before_reset, s.obs = run.pool.get_rng_states(), run.pool.reset()
        s.history = agents.init_history(s.state, s.obs)
        if not (first and s.pending is not None):
            s.buffer = replay.start_episode_n(s.buffer, s.obs[..., -3:])

    def act(self, step: int):
        """Agent step `step`'s actions: uniform noise in the seed phase, else the policy's (or a resumed
        catch-up's)."""
        run, s = self.run, self.s
        if step < self.learn_from:
            return np.stack([r.uniform(-1.0, 1.0, self.rand_shape).astype(np.float32) for r in s.np_rngs])
        action = run.act_fn(s.state, s.history, s.act_keys, step) if s.pending is None else s.pending.action
        if not run.pool.on_device:  # waited for in sleeps only where a step is slow (CPU): a signal is seen
            action = np.asarray(wait_ready(action) if s.episode.t_learn > 0.2 * s.episode.steps else action)
        return action

    def learn(self, step: int, action, t0: float) -> bool:
        """Agent step `step`'s updates: the catch-up where learning begins, else `per_step` updates. False: a stop
        cut the catch-up short (checkpointed with it, see `pending_catchup`)."""
        run, s = self.run, self.s
        if step == self.learn_from and run.catchup_n > 0:
            s.state, s.acc, done = _catch_up(run.step_fn, s.state, s.buffer, s.acc, step,
                                             s.pending.done if s.pending else 0, run.catchup_n, run.cfg.batch_size,
                                             self.stop, self.bar, s.episode.steps == 0)
            s.pending = None
            if done < run.catchup_n:
                s.timings.learner_wait_s += time.time() - t0
                self.stop_now(catchup=Catchup(done, action, s.acc, s.before_reset))
                return False
        else:
            for _ in range(run.per_step):
                s.state, s.acc = run.step_fn(s.state, s.buffer, s.acc, step, batch_size=run.cfg.batch_size)
        self.bar.set_phase("learning")
        return True

    def env_step(self, action, t0: float):
        """Step every seed's envs with `action` and insert the transitions into the replay -> the dones."""
        run, s, ep = self.run, self.s, self.s.episode
        if not s.alive.all():  # a diverged seed's NaN actions would upset its simulator
            action = self.masked(s.alive.reshape((run.n,) + (1,) * (action.ndim - 1)), action, 0.0).astype(np.float32)
        t1 = time.time()
        s.obs, reward, done = run.pool.step_on_device(action)
        s.history = agents.push_history(s.state, s.history, action, s.obs)
        t2 = time.time()
        s.buffer = replay.add_n(s.buffer, action, reward.astype(np.float32), s.obs[..., -3:])
        ep.t_learn, ep.t_env = ep.t_learn + t1 - t0, ep.t_env + t2 - t1
        s.timings.learner_wait_s += t1 - t0
        s.timings.env_s += t2 - t1
        s.timings.agent_steps += 1
        ep.ret = ep.ret + reward  # a device array with the mjx backend, fetched at the episode's end
        ep.steps += 1
        s.counters.agent_step += 1
        self.bar.advance(run.spa)
        if done.any() and not done.all():
            raise RuntimeError("the seeds' episodes ended at different steps: several seeds in one process "
                               "need fixed-length episodes (every dm-control task has them)")
        return done

    def end_of_episode(self) -> bool:
        """Log the episode, evaluate and checkpoint when due, and start the next one. False: a stop (a signal,
        --stop-after) ends the session here, checkpointed."""
        run, s, c, cfg = self.run, self.s, self.s.counters, self.run.cfg
        env_step = c.agent_step * run.spa
        c.wall_time = time.time() - s.wall0
        self.log_episode(env_step)
        c.episode += run.worlds
        s.acc = zero_acc(s.metric_names, run.n, run.placement)
        s.episode = Episode(np.zeros(run.per_env))
        if env_step >= c.next_eval:
            self.run_eval()
            c.next_eval = (env_step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else NEVER
        if env_step >= c.next_checkpoint:
            self.checkpoint()
            c.next_checkpoint = (env_step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        more = c.agent_step < run.total_agent_steps
        if self.stop.signal is not None and more:
            self.stop_now()
            return False
        if self.stop_after is not None and env_step >= self.stop_after and more:
            self.stop_now(f"[run] stopped after {env_step:,} env steps (--stop-after: at the first episode end at "
                          f"or past {self.stop_after:,}); resume with --resume {run.where}")
            return False
        self.start_episode()
        return True

    def log_episode(self, env_step: int) -> None:
        """The episode's row in every live seed's train.csv and TensorBoard, its timings if it was a steady-state
        one, and the seeds whose metrics turned non-finite dropped."""
        run, s, c, ep = self.run, self.s, self.s.counters, self.s.episode
        m = jax.device_get(wait_ready(s.acc))  # with the mjx backend: the episode's queued steps
        ep_return = np.asarray(ep.ret, np.float64)
        n_done = int(m.pop("n_updates")[0])
        dt = time.time() - ep.t_start
        shared = {"env_step": env_step, "agent_step": c.agent_step, "episode": c.episode,
                  "fps": ep.steps * run.spa / max(dt, 1e-9), "env_ms": 1e3 * ep.t_env / ep.steps,
                  "learner_ms": 1e3 * ep.t_learn / ep.steps, "n_updates": n_done, "wall_time": c.wall_time}
        diverged = {}  # seed index -> its non-finite metric names
        for k in np.flatnonzero(s.alive):
            means = {name: float(v[k]) / n_done for name, v in m.items()} if n_done else {}
            bad = self.log_seed(k, dict(shared, episode_return=float(np.mean(ep_return[k])), **means), means)
            if bad:
                diverged[k] = bad
        if n_done == ep.steps * run.per_step:  # a steady-state episode: per_step updates per agent step, no catch-up
            s.timings.steady_fps.append(shared["fps"])
            s.timings.steady_env_ms.append(shared["env_ms"])
            s.timings.steady_learner_ms.append(shared["learner_ms"])
        self.drop_diverged(diverged, env_step)
        last = self.mean_last_eval()
        self.bar.set_stats(ret=f"{ep_return[s.alive].mean():.0f}", eval="-" if last is None else f"{last:.0f}",
                           fps=f"{shared['fps'] * s.alive.sum():.0f}")

    def log_seed(self, k: int, row: dict, means: dict) -> list:
        """Seed k's episode `row` in its train.csv and TensorBoard -> its non-finite metric names (then written
        to its divergence.json too)."""
        run, env_step = self.run, row["env_step"]
        self.train_csvs[k].write(row)
        self.tbs[k].scalars("train", {c: row[c] for c in ("episode_return", "fps", "env_ms", "learner_ms")} | means,
                            env_step)
        bad = sorted(name for name, v in means.items() if not np.isfinite(v))
        if bad:
            report = {"env_step": env_step, "agent_step": row["agent_step"], "seed": run.cfgs[k].seed,
                      "non_finite": bad, "metrics": {c: str(v) for c, v in means.items()},
                      "last_checkpoint": run.ckpts[k].latest_step()}
            (run.dirs[k] / "divergence.json").write_text(json.dumps(report, indent=2))
        return bad

    def drop_diverged(self, diverged: dict, env_step: int) -> None:
        """Stop logging and checkpointing the `diverged` seeds; DivergenceError once no seed is left."""
        run, s = self.run, self.s
        for k, bad in diverged.items():
            s.alive[k] = False
            msg = (f"non-finite learner metrics {bad} in the episode ending at env step {env_step:,}; "
                   f"stopped without saving this state. Report: {run.dirs[k] / 'divergence.json'}; last good "
                   f"checkpoint: agent step {run.ckpts[k].latest_step()}")
            if not s.alive.any():
                raise DivergenceError(msg if run.n == 1 else f"seed {run.cfgs[k].seed}, the last one left: {msg}")
            run.say(f"[run] seed {run.cfgs[k].seed} diverged and is dropped (the other seeds go on): {msg}")

    def run_eval(self) -> None:
        """Evaluate every live seed's policy: its eval.csv, TensorBoard, video, and a line of output."""
        run, s, c = self.run, self.s, self.s.counters
        t = time.time()
        self.bar.set_phase("eval")
        returns, frames = evaluate(s.state, run.pool, record=run.cfg.video, act=run.act_eval_fn)
        env_step = c.agent_step * run.spa
        for k in np.flatnonzero(s.alive):
            r = returns[k]
            s.last_eval[k] = float(r.mean())
            self.eval_csvs[k].write({"env_step": env_step, "agent_step": c.agent_step, "episode": c.episode,
                                     "eval_return_mean": r.mean(), "eval_return_std": r.std(),
                                     "eval_returns": " ".join(f"{x:.1f}" for x in r), "wall_time": c.wall_time})
            self.tbs[k].scalars("eval", {"return": r.mean()}, env_step)
            if frames:
                save_video(run.dirs[k] / "videos" / f"eval_{env_step:08d}.gif", frames[k])
        if run.n == 1:
            run.say(f"[eval] env step {env_step:,}: return {returns[0].mean():.1f} ± {returns[0].std():.1f} "
                    f"({time.time() - t:.1f} s)")
        else:
            per = returns[s.alive].mean(1)
            run.say(f"[eval] env step {env_step:,}: return {per.mean():.1f} ± {per.std():.1f} over {len(per)} seeds "
                    f"({' '.join(f'{x:.0f}' for x in per)}) ({time.time() - t:.1f} s)")
        s.timings.eval_s += time.time() - t
        self.bar.set_phase(self.bar.work or "seed")

    def checkpoint(self, catchup: Catchup | None = None) -> None:
        """Every live seed's checkpoint at this agent step. `catchup`: a stop between the catch-up updates that
        begin an episode, kept with the metric sums so far (see `pending_catchup`), replacing a checkpoint of the
        same step."""
        run, s = self.run, self.s
        tc = time.time()
        rngs = run.pool.get_rng_states() if catchup is None else catchup.rngs
        sums = None if catchup is None else jax.device_get(s.acc)
        for k in np.flatnonzero(s.alive):
            loop_k = seed_loop_state(s.counters, k, rngs[k], s.np_rngs[k], s.last_eval[k], catchup, sums)
            run.ckpts[k].save(s.counters.agent_step, seed_local(s.state, k), loop_k,
                              seed_local(s.buffer, k) if run.cfg.save_replay else None,
                              min_free_bytes=self.min_free_bytes, overwrite=catchup is not None)
        s.timings.checkpoint_s += time.time() - tc

    def write_timings(self) -> None:
        run, s = self.run, self.s
        for k in np.flatnonzero(s.alive):
            write_timing(run.dirs[k], run.cfgs[k], run.ar, s.timings, time.time() - s.session_start, n_seeds=run.n,
                         env_report=run.pool.env_report(k))

    def stop_now(self, why: str | None = None, catchup: Catchup | None = None) -> None:
        """An early stop: checkpoint, timing.json for this session so far, and say why (default: a signal)."""
        run, c = self.run, self.s.counters
        c.wall_time = time.time() - self.s.wall0
        self.checkpoint(catchup)
        self.write_timings()
        run.say(why or f"[run] checkpoint written at agent step {c.agent_step:,}" + (
            f" ({catchup.done:,} of {run.catchup_n:,} catch-up updates done)" if catchup else "")
            + f"; resume with --resume {run.where}")

    def finish(self) -> None:
        """The budget is done: a final evaluation (unless this step's is logged already), checkpoint, timing.json."""
        run, s, c = self.run, self.s, self.s.counters
        first_alive = int(np.flatnonzero(s.alive)[0])
        if eval_csv_last_step(run.dirs[first_alive]) != c.agent_step * run.spa:
            self.run_eval()
        c.wall_time = time.time() - s.wall0
        self.checkpoint()
        self.write_timings()

    def close(self) -> None:
        self.bar.close()
        for tb in self.tbs:
            tb.close()
        for ck in self.run.ckpts:
            ck.close()
        self.run.pool.close()

    def mean_last_eval(self) -> float | None:
        xs = [x for x, a in zip(self.s.last_eval, self.s.alive) if a and x is not None]
        return float(np.mean(xs)) if xs else None

    def say_done(self) -> None:
        run, c, last = self.run, self.s.counters, self.mean_last_eval()
        run.say(f"[run] done: {c.agent_step * run.spa:,} env steps in {c.wall_time:.0f} s; final eval return "
                + (f"{last:.1f}" if run.n == 1 else f"{last:.1f} (mean of {int(self.s.alive.sum())} seeds)")
                + f"; run dir {run.where}")


def train(cfg: RunConfig, resume=None, progress: bool = True, quiet: bool = False, stop_after: int | None = None,
          seeds=None, env_workers: bool | None = None, shard_seeds: bool | None = None, seed_update: str = "unroll",
          update_schedule: str = "auto"):
    """Train one agent per seed in one process; returns the run directory (one seed) or the list of them.

    `seeds`: e.g. [0, 1, 2, 3, 4] (default [cfg.seed]): the TrainStates and replay buffers are stacked on a
    leading axis and every update is ONE jitted call; each seed has its own envs (worker processes when
    `env_workers`, default: several dm-control seeds), run directory, CSVs, TensorBoard, checkpoints and
    videos, exactly as a one-seed run writes them. With several local devices the seed axis is sharded over
    them (`shard_seeds`, default: when the seeds split evenly). `seed_update`: "unroll" (default: every seed
    runs a one-seed run's kernels) or "vmap" (one batched graph; slower on GPU and CPU, see
    `steps.train_step_vmap`). `update_schedule`: how the every-2nd actor / target schedule is compiled
    (UPDATE_SCHEDULES; "auto": host-chosen variants on a GPU, a lax.cond elsewhere; every choice gives the same
    numbers). A seed whose metrics turn non-finite gets its divergence.json and is dropped from logging and
    checkpoints; the others go on (DivergenceError once none is left). `resume`: a run directory, a multi-seed
    group directory, or a list of run directories (cfg must match them, except env_steps, which may be raised;
    the replay keeps its capacity). `stop_after`: checkpoint and return once this many env steps are done;
    `--resume` continues exactly."""
    cfg = _checked_config(cfg, seed_update, update_schedule)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    run = _open_run(cfg, resume, seeds, env_workers, shard_seeds, seed_update, update_schedule, say)
    s = _start_state(run, quiet)  # fresh, or restored from the seeds' checkpoints
    for d, c in zip(run.dirs, run.cfgs):  # only now: every input, the checkpoints included, has been read and checked
        write_run_config(d, c, run.capacity)
    return _Loop(run, s, progress, stop_after).execute()
