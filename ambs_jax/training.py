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
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import sys
import time
from datetime import datetime
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ambs_jax
from ambs_jax import learner, replay
from ambs_jax.checkpoint import Checkpointer
from ambs_jax.config import UPDATE_SCHEDULES, RunConfig, config_diff, resolve_mjx_physics, run_config_from_dict, to_dict
from ambs_jax.envs import make_env
from ambs_jax.envs.pool import Group, InProcessPool, ProcessPool, Worlds
from ambs_jax.logging import CSVLog, TensorBoard, save_video

SAMPLE_SALT = 0x5EED
WORLD_SEED_OFFSET = 20_000  # world w > 0 of seed s trains in an env seeded s + 20,000 + w (evaluation: s + 10,000 + i)
CATCHUP_POLL = 10  # catch-up updates between checks for a stop signal
NEVER = 2**62  # "no further evaluation / checkpoint" (JSON-safe, unlike inf)


class DivergenceError(RuntimeError):
    pass


class ResumeError(ValueError):
    pass


# ----------------------------------------------------------------------------------------------------------
# jitted pieces of the loop. Everything on the device carries a leading SEED axis (one seed: length 1); each
# function covers all seeds in one call, and seed k computes what a 1-seed run computes.
# ----------------------------------------------------------------------------------------------------------
def _train_step(state, buffer, acc, schedule_step, batch_size: int, due=None):
    """One update of ONE seed on a fresh batch sampled from its device replay; metrics added to its sums.
    `due`: how the schedule is compiled (learner._update)."""
    batch = replay.sample(buffer, jax.random.fold_in(state.rng, SAMPLE_SALT), batch_size)
    state, m = learner._update(state, batch, schedule_step, due)
    return state, _accumulate(acc, m)


def _accumulate(acc, m):
    """The running sums `acc` plus one update's metrics `m`."""
    return {k: acc[k] + m[k] for k in m} | {"n_updates": acc["n_updates"] + 1}


def _train_step_seeds(states, buffers, accs, schedule_step, batch_size: int, due=None):
    """All seeds' updates in one program, the update UNROLLED over the seeds (n copies of the one-seed graph):
    each seed runs exactly the kernels of a one-seed run. The replay sampling is vmapped (a batched gather)."""
    n = accs["n_updates"].shape[0]
    batches = jax.vmap(lambda b, s: replay.sample(b, jax.random.fold_in(s.rng, SAMPLE_SALT), batch_size))(
        buffers, states)
    outs = []
    for k in range(n):
        state, m = learner._update(seed_slice(states, k), seed_slice(batches, k), schedule_step, due)
        outs.append((state, _accumulate(seed_slice(accs, k), m)))
    return stack([o[0] for o in outs]), stack([o[1] for o in outs])


def _train_step_seeds_vmap(states, buffers, accs, schedule_step, batch_size: int, due=None):
    """The same, vmapped over the seeds: one batched graph; convolutions with per-seed weights become grouped
    convolutions, measured 2.1x slower per seed than one seed's update on an H100 (results/README.md)."""
    return jax.vmap(lambda s, b, a: _train_step(s, b, a, schedule_step, batch_size, due))(states, buffers, accs)


# One update per call, not a lax.scan over K: on the CPU backend XLA runs a scanned update ~15x slower than
# separate calls (loop-carried copies of the whole state); the K catch-up updates are K calls.
train_step = jax.jit(_train_step_seeds, donate_argnums=(0, 2), static_argnames=("batch_size", "due"))
train_step.__doc__ = ("train_step(states, buffers, accs, schedule_step, batch_size, due=None) -> (states, accs): all "
                      "seeds; `due` (static) as learner.update's.")
train_step_vmap = jax.jit(_train_step_seeds_vmap, donate_argnums=(0, 2), static_argnames=("batch_size", "due"))
SEED_UPDATES = ("unroll", "vmap")


def resolve_update_schedule(schedule: str) -> str:
    """learner.SCHEDULES entry for `schedule`; "auto": "host" on a GPU (a lax.cond there makes the host wait on
    the device inside every update: docs/PERFORMANCE.md), else "cond" (one program, where a branch is cheap)."""
    if schedule not in UPDATE_SCHEDULES:
        raise ValueError(f"update_schedule={schedule!r}: choose one of {UPDATE_SCHEDULES} (--update-schedule)")
    if schedule != "auto":
        return schedule
    return "host" if jax.default_backend() in ("gpu", "cuda", "rocm") else "cond"


def _jitted_step(placement, seed_update: str):
    """The jitted all-seeds update for this placement, (states, buffers, accs, schedule_step, batch_size, due).
    Seeds sharded over several devices: `shard_map` over the seed axis, so each device runs the update of its own
    seeds only (no communication)."""
    if len(placement.devices) == 1:
        return train_step if seed_update == "unroll" else train_step_vmap
    from jax.sharding import PartitionSpec as P

    body = _train_step_seeds if seed_update == "unroll" else _train_step_seeds_vmap

    def sharded(states, buffers, accs, schedule_step, batch_size, due=None):
        return jax.shard_map(partial(body, batch_size=batch_size, due=due), mesh=placement.mesh,
                             in_specs=(P("seed"), P("seed"), P("seed"), P()), out_specs=P("seed"))(
            states, buffers, accs, schedule_step)

    return jax.jit(sharded, donate_argnums=(0, 2), static_argnames=("batch_size", "due"))


def make_step_fn(placement, seed_update: str, schedule: str = "auto"):
    """step(states, buffers, accs, schedule_step: int, batch_size) -> (states, accs): one update of every seed, the
    every-k actor / target schedule at the agent step `schedule_step` compiled as `schedule` (UPDATE_SCHEDULES;
    "host": the host picks the variant, learner.due_at)."""
    jitted, schedule = _jitted_step(placement, seed_update), resolve_update_schedule(schedule)

    def step(states, buffers, accs, schedule_step: int, batch_size: int):
        due = learner.due_at(states.cfg, schedule_step) if schedule == "host" else schedule
        return jitted(states, buffers, accs, jnp.int32(schedule_step), batch_size=batch_size, due=due)

    return step


def _explore(states, obs, keys, step):
    """Stochastic actions (N, A) for agent step `step` (each seed's key folded with the step: resumable)."""
    return jax.vmap(lambda s, o, k: learner.act(s, o, jax.random.fold_in(k, step)))(states, obs, keys)


def _explore_worlds(states, obs, keys, step):
    """`explore` for several worlds per seed: obs (N, W, ...) -> actions (N, W, A), world w's key folded in too."""
    def one_seed(s, o, k):
        k = jax.random.fold_in(k, step)
        return jax.vmap(lambda ow, w: learner.act(s, ow, jax.random.fold_in(k, w)))(o, jnp.arange(o.shape[0]))
    return jax.vmap(one_seed)(states, obs, keys)


def _act_eval(states, obs):
    """Deterministic actions (N, E, A) for obs (N, E, H, W, C): each seed's policy on its E eval envs."""
    return jax.vmap(lambda s, o: learner.act(s, o, jax.random.PRNGKey(0), deterministic=True))(states, obs)


explore, explore_worlds, act_eval = jax.jit(_explore), jax.jit(_explore_worlds), jax.jit(_act_eval)


def make_act_fns(placement):
    """(explore, explore_worlds, act_eval) for this placement. Seeds sharded: each a `shard_map` over the seed
    axis, as the update, so every device acts for its own seeds only. Left to XLA's partitioner, the vmapped
    convolutions all-gathered their weights and inputs across devices, and on the CPU backend those collectives
    could deadlock (a 2-core CI machine: an all-reduce rendezvous that one device never joined)."""
    if len(placement.devices) == 1:
        return explore, explore_worlds, act_eval
    from jax.sharding import PartitionSpec as P

    def per_seed(f, *in_specs):
        return jax.jit(jax.shard_map(f, mesh=placement.mesh, in_specs=in_specs, out_specs=P("seed")))

    s = P("seed")
    return per_seed(_explore, s, s, s, P()), per_seed(_explore_worlds, s, s, s, P()), per_seed(_act_eval, s, s)


def stack(trees):
    """N pytrees of the same structure -> one with a leading axis of N."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def seed_slice(tree, k: int):
    """Seed k of a stacked pytree (a copy)."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


def seed_local(tree, k: int):
    """Seed k of a stacked pytree, read on the device that holds it: with the seeds sharded, `x[k]` would be a
    program over all devices (a masked all-reduce), this is a slice of one device's shard."""
    def one(x):
        if len(x.sharding.device_set) == 1:
            return x[k]
        for shard in x.addressable_shards:
            rows = range(x.shape[0])[shard.index[0]]
            if k in rows:
                return shard.data[k - rows.start]
        raise ValueError(f"seed {k} is on no device of this process")
    return jax.tree_util.tree_map(one, tree)


def seed_abstract(tree, placement):
    """Shapes/dtypes of ONE seed of a stacked pytree, placed by `placement` (a restore template that allocates
    nothing)."""
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype, sharding=placement.one), tree)


class Placement:
    """Where the seed-stacked arrays live: all on the first device, or the seed axis sharded over `devices`
    (a 1-D mesh; each device holds its seeds' TrainState and replay and updates them without communication).
    `stacked`: the sharding of seed-stacked arrays; `one`: that of one seed's arrays."""

    def __init__(self, n_seeds: int, shard: bool | None = None):
        devices = jax.devices()
        if shard is None:
            shard = len(devices) > 1 and n_seeds % len(devices) == 0
        if shard and len(devices) > 1:
            if n_seeds % len(devices):
                raise ValueError(f"{n_seeds} seeds cannot be split evenly over {len(devices)} devices: pass a "
                                 f"multiple of {len(devices)} seeds, or --shard-seeds off")
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            self.mesh = mesh = Mesh(np.array(devices), ("seed",))
            self.devices = devices
            self.stacked, self.one = NamedSharding(mesh, PartitionSpec("seed")), NamedSharding(mesh, PartitionSpec())
        else:
            self.devices = devices[:1]
            self.stacked = self.one = jax.sharding.SingleDeviceSharding(devices[0])

    def put(self, tree):
        return jax.device_put(tree, self.stacked)

    def describe(self) -> str:
        d = self.devices[0]
        return (f"{len(self.devices)} x {d.device_kind}, seeds sharded" if len(self.devices) > 1
                else f"{d.device_kind}") + f" ({jax.default_backend()})"


@partial(jax.jit, donate_argnums=0)
def put_seed(tree, k, sub):
    """`tree` with seed k replaced by `sub` (in place: the stacked tree is donated)."""
    return jax.tree_util.tree_map(lambda x, y: x.at[k].set(y), tree, sub)


def metric_names(states, obs_shape, action_dim, batch_size=2) -> list[str]:
    b = learner.Batch(obs=jnp.zeros((batch_size,) + obs_shape, jnp.uint8),
                      action=jnp.zeros((batch_size, action_dim)), reward=jnp.zeros((batch_size,)),
                      next_obs=jnp.zeros((batch_size,) + obs_shape, jnp.uint8))
    _, m = jax.eval_shape(lambda s, b: learner._update(seed_slice(s, 0), b), states, b)
    return sorted(m)


def zero_acc(names, n: int, placement):
    acc = {k: jnp.zeros((n,), jnp.float32) for k in names} | {"n_updates": jnp.zeros((n,), jnp.int32)}
    return placement.put(acc)  # committed, like the update's outputs: one compilation


# ----------------------------------------------------------------------------------------------------------
# evaluation
# ----------------------------------------------------------------------------------------------------------
def evaluate(states, pool, record: bool, act=act_eval):
    """One deterministic episode in each eval env of each seed, stepped in lockstep with ONE batched act call
    per step (`act`: `act_eval` or the placement's one from `make_act_fns`). Returns returns (N, E) and, if
    `record`, the frames of each seed's first eval env."""
    obs = pool.eval_reset()
    n, e = obs.shape[:2]
    returns = np.zeros((n, e))
    done = np.zeros((n, e), bool)
    frames = [[np.array(obs[k, 0, ..., -3:])] for k in range(n)] if record else None
    while not done.all():
        actions = np.asarray(act(states, obs))
        obs, r, d = pool.eval_step(obs, actions, ~done)
        returns += np.where(done, 0.0, r)
        done |= d
        if record:
            for k in range(n):
                if not done[k, 0]:
                    frames[k].append(np.array(obs[k, 0, ..., -3:]))
    return returns, frames


def evaluate_envs(state, envs, record: bool):
    """`evaluate` for one TrainState (no seed axis) on a list of envs -> (returns (E,), frames or None)."""
    pool = InProcessPool([Group(None, envs)])
    returns, frames = evaluate(stack([state]), pool, record)
    return returns[0], (frames[0] if frames else None)


def make_envs(cfg: RunConfig):
    """The training env (a `Worlds` of cfg.worlds_per_seed envs when several) and `eval_episodes` evaluation
    envs, each with its own background (disjoint clips)."""
    if cfg.task.startswith("synthetic"):
        if cfg.background != "none":
            raise ValueError("backgrounds need a dm-control task, not the synthetic one")
        kw = {"episode_agent_steps": cfg.episode_agent_steps}
        return (train_env(cfg, **kw),
                [make_env(cfg.task, cfg.seed + 10_000 + i, cfg.action_repeat, **kw) for i in range(cfg.eval_episodes)])
    train_bg, eval_bgs = None, [None] * cfg.eval_episodes
    if cfg.background != "none":
        from ambs_jax.envs.dmc.backgrounds import make_background, make_backgrounds

        kw = {} if cfg.eval_background_source is None else {"eval_source": cfg.eval_background_source}
        train_bg, first_eval = make_backgrounds(cfg.background, cfg.background_source, seed=cfg.seed,
                                                allow_overlap=cfg.allow_background_overlap, **kw)
        eval_source = cfg.eval_background_source if cfg.eval_background_source is not None else cfg.background_source
        eval_bgs = [first_eval] + [make_background(cfg.background, "eval", eval_source, seed=cfg.seed + 10_000 + i)
                                   for i in range(1, cfg.eval_episodes)]
    env = train_env(cfg, background=train_bg)
    evals = [make_env(cfg.task, cfg.seed + 10_000 + i, cfg.action_repeat, background=bg)
             for i, bg in enumerate(eval_bgs)]
    return env, evals


def train_env(cfg: RunConfig, **kw):
    """The seed's training env: one, or a `Worlds` of cfg.worlds_per_seed envs (each its own env seed)."""
    if cfg.worlds_per_seed == 1:
        return make_env(cfg.task, cfg.seed, cfg.action_repeat, **kw)
    return Worlds([make_env(cfg.task, world_seed(cfg.seed, w), cfg.action_repeat, **kw)
                   for w in range(cfg.worlds_per_seed)])


def world_seed(seed: int, w: int) -> int:
    """The env seed of training world w of `seed` (world 0: the seed itself, as a one-world run)."""
    return seed if w == 0 else seed + WORLD_SEED_OFFSET + w


def make_pool(cfgs, workers: bool | None = None):
    """The seeds' environments: one worker process per seed (default for several dm-control seeds: their
    rendering runs in parallel) or all in this process."""
    if cfgs[0].env_backend == "mjx":  # all seeds' worlds simulated and rendered on the device, in this process
        if workers:
            raise ValueError("--env-workers on needs --env-backend dmc: the mjx backend steps every seed's worlds "
                             "in one device call")
        from ambs_jax.envs.mjx.pool import MJXPool

        return MJXPool(cfgs)
    if workers is None:
        workers = len(cfgs) > 1 and not cfgs[0].task.startswith("synthetic")
    if workers:
        return ProcessPool(cfgs)
    groups = []
    try:
        for c in cfgs:
            groups.append(Group(*make_envs(c)))
    except BaseException:
        for g in groups:
            g.close()
        raise
    return InProcessPool(groups)


# ----------------------------------------------------------------------------------------------------------
# run directories
# ----------------------------------------------------------------------------------------------------------
def _default_name(cfg: RunConfig, seeds: str) -> str:
    bg = "" if cfg.background == "none" else f"_{cfg.background}"
    abl = "".join(f"-{a}" for a in cfg.learner.ablations)
    return f"{cfg.task}/{cfg.learner.agent}{abl}_{cfg.learner.loss_form}{bg}_{seeds}_{datetime.now():%Y%m%d-%H%M%S}"


def seed_configs(cfg: RunConfig, seeds) -> list[RunConfig]:
    """One config per seed. Several seeds share a group directory, one `seed<k>` run directory each."""
    seeds = list(seeds)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds} repeat a seed")
    if len(seeds) == 1:
        return [dataclasses.replace(cfg, seed=seeds[0])]
    group = cfg.run_name or _default_name(cfg, f"{len(seeds)}seeds")
    return [dataclasses.replace(cfg, seed=s, run_name=f"{group}/seed{s}") for s in seeds]


def run_dir_of(cfg: RunConfig) -> Path:
    return Path(cfg.log_dir) / (cfg.run_name or _default_name(cfg, f"seed{cfg.seed}"))


def make_run_dirs(cfgs) -> list[Path]:
    dirs = [run_dir_of(c) for c in cfgs]
    for d in dirs:  # refuse before creating any
        if (d / "config.json").exists():
            raise FileExistsError(f"run directory {d} already holds a run: pass --resume {d} to continue it, "
                                  f"or another --run-name")
    made = []
    for d in dirs:
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            for m in made:
                _remove_empty_dirs(m, stop_at=Path(cfgs[0].log_dir))
            root = Path(cfgs[0].log_dir)
            raise ValueError(f"--log-dir {root}: cannot create the run directory {d} "
                             f"({e.strerror or type(e).__name__}{f': {e.filename}' if e.filename else ''}); "
                             f"give a --log-dir you can write to") from None
        made.append(d)
    return dirs


def make_run_dir(cfg: RunConfig) -> Path:
    return make_run_dirs([cfg])[0]


def expand_resume_dirs(resume) -> list[Path]:
    """--resume arguments -> run directories: a run directory stays itself; a multi-seed group directory (one
    holding seed<k>/config.json) becomes its seeds' directories, in seed order."""
    out = []
    for r in [resume] if isinstance(resume, (str, Path)) else list(resume):
        r = Path(r)
        seeds = sorted(r.glob("seed*/config.json"), key=lambda p: int("".join(ch for ch in p.parent.name if ch.isdigit()) or 0))
        if not (r / "config.json").exists() and seeds:
            out += [p.parent for p in seeds]
        else:
            out.append(r)
    return out


def _remove_empty_dirs(d: Path, stop_at: Path) -> None:
    """rmdir `d` and its parents below `stop_at` while they are empty."""
    stop_at = stop_at.absolute()
    d = d.absolute()
    while d != stop_at and stop_at in d.parents:
        try:
            d.rmdir()
        except OSError:
            return
        d = d.parent


_NOTED: set = set()  # config.json files whose ignored field was already reported (host-side, once a process)


def load_run_config(run_dir) -> RunConfig:
    run_dir = Path(run_dir)
    path = run_dir / "config.json"
    if not path.is_file():
        raise ResumeError(f"cannot resume from {run_dir}: no config.json there (is it a run directory made by "
                          f"experiments.run?)")
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ResumeError(f"cannot resume from {run_dir}: config.json is not valid JSON ({e})") from e
    version = saved.pop("ambs_jax_version", None)
    if version != ambs_jax.__version__:
        raise ResumeError(f"cannot resume from {run_dir}: it was written by ambs_jax {version}, this is "
                          f"{ambs_jax.__version__}")
    try:
        cfg = run_config_from_dict(saved["run"])
    except (TypeError, ValueError, KeyError) as e:
        raise ResumeError(f"cannot resume from {run_dir}: its config does not fit this version: {e}") from e
    if cfg.episode_length_ignored:
        # runs made before RunConfig.validate refused it: on a dm-control task the field was never used
        if str(path) not in _NOTED:
            _NOTED.add(str(path))
            print(f"[run] note: {path} sets episode_agent_steps={cfg.episode_agent_steps}, which {cfg.task} never "
                  "used (dm-control episodes are 1,000 simulator steps); reading it as unset", file=sys.stderr,
                  flush=True)
        cfg = dataclasses.replace(cfg, episode_agent_steps=None)
    return cfg


def check_resume_config(saved: RunConfig, requested: RunConfig, allowed=("env_steps",)) -> None:
    diff = config_diff(saved, requested, ignore=allowed)
    if diff:
        lines = "\n".join(f"  {k}: run has {a!r}, you asked for {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ResumeError(f"the resume directory was made with another configuration; fields that differ:\n{lines}\n"
                          f"Drop those flags to resume with the run's own configuration.")


def _resume_configs(cfg: RunConfig, dirs: list[Path]) -> list[RunConfig]:
    """The seeds' configs of a resumed run: `cfg` with each directory's own seed (several directories) must
    equal what that directory was made with."""
    cfgs = []
    for d in dirs:
        saved = load_run_config(d)
        want = cfg if len(dirs) == 1 else dataclasses.replace(cfg, seed=saved.seed, run_name=saved.run_name)
        try:
            check_resume_config(saved, want)
        except ResumeError as e:
            raise ResumeError(f"{d}: {e}") from None
        cfgs.append(want)
    return cfgs


def check_resume_budget(env_steps: int, done_agent_steps: int, spa: int, where) -> None:
    """Refuse to resume a run with a budget below what it has already done."""
    done = done_agent_steps * spa
    if env_steps < done:
        raise ResumeError(f"--env-steps {env_steps:,} is below what {where} has already done: {done:,} env steps "
                          f"(agent step {done_agent_steps:,}, its latest checkpoint); pass --env-steps {done} or "
                          f"more, or leave it out to keep the run's budget")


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


def restore_seeds(ckpts, state, buffer, placement, pool, np_rngs, last_eval, save_replay: bool):
    """Each seed's latest checkpoint into the stacked `state` / `buffer`, its env RNGs into `pool`, its host RNG
    into `np_rngs` and its last eval return into `last_eval` -> (state, buffer, loop of seed 0, whether every
    checkpoint held a replay). A checkpoint written by a stop inside the catch-up: the loop's "catchup" is the
    list of the seeds' entries (see `pending_catchup`)."""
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
            loop = {key: v for key, v in loop_k.items() if key not in PER_SEED_LOOP_KEYS}
        del s_k, r_k
    if catchups[0] is not None:
        loop["catchup"] = catchups
    return state, buffer, loop, restored_all


def pending_catchup(loop, restored_all: bool, placement):
    """The catch-up a resumed run must finish first, or None. Its checkpoint was written by a stop between the
    catch-up updates that begin an episode: it holds the updates done, each seed's action of that agent step
    (chosen before the catch-up, by the policy as it was then) and its metric sums so far, and the env RNGs of
    before the episode's reset (the replay already holds the reset frame). -> {"done", "action" (N, ...) float32,
    "acc": the sums, on the device}. Without the replay (the run refills it first) the catch-up starts afresh."""
    per_seed = loop.pop("catchup", None)
    if not per_seed or not restored_all:
        return None
    acc = {name: jnp.asarray([p["acc"][name] for p in per_seed], jnp.int32 if name == "n_updates" else jnp.float32)
           for name in per_seed[0]["acc"]}
    return {"done": int(per_seed[0]["done"]), "action": np.asarray([p["action"] for p in per_seed], np.float32),
            "acc": placement.put(acc)}


def seed_loop_state(loop: dict, k: int, rngs, np_rng, last_eval_k, catchup=None, sums=None) -> dict:
    """Seed k's checkpointed loop state: the shared `loop`, its env (rngs: (train, eval)) and host RNG states and
    last eval return; with `catchup` (a stop between catch-up updates: (updates done, the step's actions (N, ...),
    ...)) and `sums` (the metric sums so far, on the host), what `pending_catchup` reads back."""
    out = dict(loop, env_rng=rngs[0], eval_rng=rngs[1], np_rng=np_rng.bit_generator.state,
               last_eval_return=last_eval_k, mid_episode=False)
    if catchup is not None:
        out["catchup"] = {"done": catchup[0], "action": np.asarray(catchup[1])[k].tolist(),
                          "acc": {name: v[k].item() for name, v in sums.items()}}
    return out


def open_pool(cfgs, workers: bool | None, check_seed_phase: bool):
    """`make_pool`, then (a fresh run) refuse a seed phase that takes the whole budget: only the pool knows the
    action repeat for sure (the task's preset when unset)."""
    pool = make_pool(cfgs, workers)
    if check_seed_phase:
        with _released_on_error(pool, []):
            cfgs[0].check_seed_phase(pool.spaces()[0])
    return pool


# ----------------------------------------------------------------------------------------------------------
# the loop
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


PER_SEED_LOOP_KEYS = ("env_rng", "eval_rng", "np_rng", "last_eval_return", "catchup")


def wait_ready(tree, poll_s: float = 1e-3):
    """Wait for the device arrays of `tree` in short sleeps, not in one blocking call: Python runs a signal
    handler only between bytecodes, so while block_until_ready waits (an update of the full network takes
    ~20 s on a 2-core CPU) a SIGINT would go unanswered until it returns."""
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if isinstance(x, jax.Array)]
    while not all(x.is_ready() for x in leaves):
        time.sleep(poll_s)
    return tree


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
    `train_step_vmap`). `update_schedule`: how the every-2nd actor / target schedule is compiled (UPDATE_SCHEDULES;
    "auto": host-chosen variants on a GPU, a lax.cond elsewhere; every choice gives the same numbers). A seed whose
    metrics turn non-finite gets its
    divergence.json and is dropped from logging and checkpoints; the others go on (DivergenceError once none is
    left). `resume`: a run directory, a multi-seed group directory, or a list of run directories (cfg must
    match them, except env_steps, which may be raised; the replay keeps its capacity). `stop_after`:
    checkpoint and return once this many env steps are done; `--resume` continues exactly."""
    cfg.validate()
    if cfg.env_backend == "mjx":  # config.json records the simulator this run uses, not "auto"
        cfg = cfg.replace(mjx_physics=resolve_mjx_physics(cfg.mjx_physics))
    if seed_update not in SEED_UPDATES:
        raise ValueError(f"seed_update={seed_update!r}: choose one of {SEED_UPDATES}")
    resolve_update_schedule(update_schedule)  # refused before anything is written
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    replay_capacity = None
    if resume is not None:
        dirs = expand_resume_dirs(resume)
        cfgs = _resume_configs(cfg, dirs)
        if seeds is not None and list(seeds) != [c.seed for c in cfgs]:
            raise ResumeError(f"--seeds {list(seeds)} differs from the resumed runs' seeds {[c.seed for c in cfgs]}")
        caps = {json.loads((d / "config.json").read_text()).get("replay_capacity") for d in dirs}
        if len(caps) > 1:
            raise ResumeError(f"the resumed runs have different replay capacities {sorted(caps)}")
        replay_capacity = caps.pop()
    else:
        cfgs = seed_configs(cfg, [cfg.seed] if seeds is None else seeds)
    n = len(cfgs)
    placement = Placement(n, shard_seeds)  # refuses an uneven split before anything is written
    if resume is None:
        dirs = make_run_dirs(cfgs)
    step_fn = make_step_fn(placement, seed_update, update_schedule)
    explore_fn, explore_worlds_fn, act_eval_fn = make_act_fns(placement)
    ckpts = [Checkpointer(d / "checkpoints") for d in dirs]
    latest = [ck.latest_step() for ck in ckpts]
    if resume is not None and len(set(latest)) > 1:  # refused before any env or state is built
        for ck in ckpts:
            ck.close()
        raise ResumeError("the seeds' latest checkpoints are at different agent steps ("
                          + ", ".join(f"{d}: {s}" for d, s in zip(dirs, latest)) + "): resume them one by one")

    try:
        pool = open_pool(cfgs, env_workers, check_seed_phase=resume is None)
    except BaseException:
        for ck in ckpts:
            ck.close()
        if resume is None:  # a refused input (say a background source without frames) leaves no empty run dir
            for d in dirs:
                _remove_empty_dirs(d / "checkpoints", stop_at=Path(cfg.log_dir))
        raise
    ar, obs_shape, action_dim, max_episode = pool.spaces()
    frame_shape = obs_shape[:2] + (3,)
    W = cfg.worlds_per_seed  # worlds per seed, stepped together: an agent step is W transitions
    spa = ar * W  # env steps per agent step (all of a seed's worlds)
    per_step = cfg.updates_per_step or W  # updates per agent step once learning runs
    seed_agent_steps = math.ceil(cfg.seed_steps / W)
    total_agent_steps = math.ceil(cfg.env_steps / spa)
    # the buffer never holds more than the run's transitions; a resumed (possibly extended) run keeps its size
    capacity = replay_capacity or min(cfg.capacity, total_agent_steps * W + 1)
    where = dirs[0] if n == 1 else dirs[0].parent
    if resume is not None and latest[0] is not None:  # refused before config.json changes
        with _released_on_error(pool, ckpts):
            check_resume_budget(cfg.env_steps, latest[0], spa, where)
    say(f"[run] {cfg.task}: action repeat {ar}, {cfg.env_steps:,} env steps = {total_agent_steps:,} agent steps"
        + (f" of {W} worlds per seed, {per_step} updates each" if W > 1 else "")
        + (f", {n} seeds {[c.seed for c in cfgs]}" if n > 1 else "")
        + f", device {placement.describe()}, run dir {where}")

    states, act_keys = [], []
    for c in cfgs:
        k_learner, k_act = jax.random.split(jax.random.PRNGKey(c.seed))
        s = learner.create(c.learner, obs_shape, action_dim, k_learner)
        if c.init_encoder and resume is None:
            s = load_conv_trunk(s, c.init_encoder)
        states.append(s)
        act_keys.append(k_act)
    if cfg.init_encoder and resume is None:
        say(f"[run] conv trunk initialised from {cfg.init_encoder}" + (" (frozen)" if cfg.learner.freeze_conv else ""))
    state, k_act = stack(states), jnp.stack(act_keys)
    del states
    # made in place: with the seeds sharded, each device allocates only its own seeds' buffers
    buffer = jax.jit(partial(replay.init, capacity, frame_shape, action_dim, max_episode, verbose=not quiet, n=n,
                             devices=len(placement.devices), stride=W), out_shardings=placement.stacked)()
    # committed to the device, as the arrays a checkpoint restores are: jit keys its cache on committedness, so a
    # fresh and a resumed run then share one compilation of each step (a mix compiled the update 3 times on resume)
    state, buffer, k_act = placement.put((state, buffer, k_act))  # one device: aliases, no copy
    names = metric_names(state, obs_shape, action_dim)
    np_rngs = [np.random.default_rng(c.seed) for c in cfgs]
    last_eval: list = [None] * n
    alive = np.ones(n, bool)

    loop = {"agent_step": 0, "episode": 0, "next_eval": cfg.eval_every if cfg.eval_every else NEVER,
            "next_checkpoint": cfg.checkpoint_every if cfg.checkpoint_every else NEVER,
            "mid_episode": False, "wall_time": 0.0}
    pending = None  # a catch-up that a stop interrupted, to finish first
    if resume is not None and latest[0] is not None:
        with _released_on_error(pool, ckpts):  # a damaged checkpoint is refused before config.json changes
            state, buffer, loop, restored_all = restore_seeds(ckpts, state, buffer, placement, pool, np_rngs,
                                                              last_eval, cfg.save_replay)
        pending = pending_catchup(loop, restored_all, placement)
        if not restored_all:
            say("[run] checkpoint holds no replay: refilling it with seed_steps random actions before learning")
            loop["refill_until"] = loop["agent_step"] + seed_agent_steps
        say(f"[run] resumed from {where} at agent step {loop['agent_step']:,} "
            f"(env step {loop['agent_step'] * spa:,})" + (" (mid-episode: starting a new episode)"
                                                        if loop.get("mid_episode") else "")
            + (f", {pending['done']:,} catch-up updates done" if pending else ""))
    elif resume is not None:
        say(f"[run] {where} has no complete checkpoint yet: starting from scratch")
    for d, c in zip(dirs, cfgs):  # only now: every input, the checkpoints included, has been read and checked
        (d / "config.json").write_text(json.dumps(
            {"ambs_jax_version": ambs_jax.__version__, "replay_capacity": capacity, "run": to_dict(c)}, indent=2))
    resumed_env_step = loop["agent_step"] * spa if resume is not None else None

    fields_train = ["env_step", "agent_step", "episode", "episode_return", "fps", "env_ms", "learner_ms",
                    "n_updates", "wall_time"] + names
    train_csvs = [CSVLog(d / "train.csv", fields_train, truncate_after=resumed_env_step) for d in dirs]
    eval_csvs = [CSVLog(d / "eval.csv", ["env_step", "agent_step", "episode", "eval_return_mean",
                                         "eval_return_std", "eval_returns", "wall_time"],
                        truncate_after=resumed_env_step) for d in dirs]
    tbs = [TensorBoard(d / "tb") for d in dirs]
    need = replay.nbytes(capacity, frame_shape, action_dim, max_episode, stride=W) if cfg.save_replay else 0

    def checkpoint(catchup=None):
        """Every live seed's checkpoint at this agent step. `catchup`: a stop between the catch-up updates that
        begin an episode: (updates done, this step's actions, the env RNG states of before the episode's reset),
        kept with the metric sums so far (see `pending_catchup`), replacing a checkpoint of the same step."""
        tc = time.time()
        rngs = pool.get_rng_states() if catchup is None else catchup[2]
        sums = None if catchup is None else jax.device_get(acc)
        for k in np.flatnonzero(alive):
            loop_k = seed_loop_state(loop, k, rngs[k], np_rngs[k], last_eval[k], catchup, sums)
            ckpts[k].save(loop["agent_step"], seed_local(state, k), loop_k,
                          seed_local(buffer, k) if cfg.save_replay else None, min_free_bytes=int(1.1 * need) + (64 << 20),
                          overwrite=catchup is not None)
        totals["checkpoint_s"] += time.time() - tc

    def run_eval():
        t = time.time()
        bar.set_phase("eval")
        returns, frames = evaluate(state, pool, record=cfg.video, act=act_eval_fn)
        env_step = loop["agent_step"] * spa
        for k in np.flatnonzero(alive):
            r = returns[k]
            last_eval[k] = float(r.mean())
            eval_csvs[k].write({"env_step": env_step, "agent_step": loop["agent_step"], "episode": loop["episode"],
                                "eval_return_mean": r.mean(), "eval_return_std": r.std(),
                                "eval_returns": " ".join(f"{x:.1f}" for x in r), "wall_time": loop["wall_time"]})
            tbs[k].scalars("eval", {"return": r.mean()}, env_step)
            if frames:
                save_video(dirs[k] / "videos" / f"eval_{env_step:08d}.gif", frames[k])
        if n == 1:
            say(f"[eval] env step {env_step:,}: return {returns[0].mean():.1f} ± {returns[0].std():.1f} "
                f"({time.time() - t:.1f} s)")
        else:
            per = returns[alive].mean(1)
            say(f"[eval] env step {env_step:,}: return {per.mean():.1f} ± {per.std():.1f} over {len(per)} seeds "
                f"({' '.join(f'{x:.0f}' for x in per)}) ({time.time() - t:.1f} s)")
        totals["eval_s"] += time.time() - t
        bar.set_phase(bar.work or "seed")

    def write_timings():
        for k in np.flatnonzero(alive):
            write_timing(dirs[k], cfgs[k], ar, totals, time.time() - session_start, n_seeds=n,
                         env_report=pool.env_report(k) if hasattr(pool, "env_report") else None)

    def stop_now(why: str | None = None, catchup=None):
        """An early stop: checkpoint, timing.json for this session so far, and say why (default: a signal)."""
        loop["wall_time"] = time.time() - wall0
        checkpoint(catchup)
        write_timings()
        say(why or f"[run] checkpoint written at agent step {loop['agent_step']:,}" + (f" ({catchup[0]:,} of "
            f"{catchup_n:,} catch-up updates done)" if catchup else "") + f"; resume with --resume {where}")
        return dirs[0] if n == 1 else dirs

    def mean_last_eval():
        xs = [x for x, a in zip(last_eval, alive) if a and x is not None]
        return float(np.mean(xs)) if xs else None

    acc = zero_acc(names, n, placement) if pending is None else pending["acc"]
    totals = {"env_s": 0.0, "learner_wait_s": 0.0, "eval_s": 0.0, "checkpoint_s": 0.0, "agent_steps": 0,
              "steady_fps": [], "steady_env_ms": [], "steady_learner_ms": []}
    t_env = t_learn = 0.0
    per_env = (n, W) if W > 1 else (n,)  # the shape of the loop's per-env rewards (and returns)
    ep_return, ep_steps = np.zeros(per_env), 0
    t_start_episode = time.time()
    wall0 = time.time() - loop["wall_time"]
    session_start = time.time()
    bar = _Progress(progress, total_agent_steps * spa, loop["agent_step"] * spa,
                    cfg.task + (f" x{n} seeds" if n > 1 else ""))
    before_reset, obs = pool.get_rng_states(), pool.reset()  # the RNGs: for a stop in a catch-up beginning it
    if pending is None:  # else the checkpoint's replay already holds this reset frame
        buffer = replay.start_episode_n(buffer, obs[..., -3:])
    catchup_n = cfg.seed_steps if cfg.catchup_updates is None else cfg.catchup_updates
    learn_from = max(seed_agent_steps, loop.get("refill_until", 0))
    act_fn = explore_fn if W == 1 else explore_worlds_fn
    # the mjx backend keeps actions and rewards on the device, so the host queues agent steps without waiting
    # for them (it waits once an episode, for the metrics); the dmc backend's envs need host actions
    on_device = hasattr(pool, "step_on_device")
    env_step_fn = pool.step_on_device if on_device else pool.step
    masked = jnp.where if on_device else np.where
    rand_shape = (action_dim,) if W == 1 else (W, action_dim)
    try:
        with _Stop(say) as stop:
            if loop["agent_step"] == 0 and cfg.eval_every > 0:
                run_eval()  # the untrained policy, at env step 0 (as the released code)
            bar.set_phase("seed" if loop["agent_step"] < learn_from else "learning")
            while loop["agent_step"] < total_agent_steps:
                step = loop["agent_step"]
                t0 = time.time()
                if step < learn_from:
                    action = np.stack([r.uniform(-1.0, 1.0, rand_shape).astype(np.float32) for r in np_rngs])
                else:
                    action = act_fn(state, obs, k_act, step) if pending is None else pending["action"]
                    if not on_device:  # waited for in sleeps only where a step is slow (CPU): a signal is seen
                        action = np.asarray(wait_ready(action) if t_learn > 0.2 * ep_steps else action)
                    if step == learn_from and catchup_n > 0:
                        state, acc, done_up = _catch_up(step_fn, state, buffer, acc, step, pending["done"] if pending
                                                        else 0, catchup_n, cfg.batch_size, stop, bar, ep_steps == 0)
                        pending = None
                        if done_up < catchup_n:
                            totals["learner_wait_s"] += time.time() - t0
                            return stop_now(catchup=(done_up, action, before_reset))
                    else:
                        for _ in range(per_step):
                            state, acc = step_fn(state, buffer, acc, step, batch_size=cfg.batch_size)
                    bar.set_phase("learning")
                if not alive.all():  # a diverged seed's NaN actions would upset its simulator
                    action = masked(alive.reshape((n,) + (1,) * (action.ndim - 1)), action, 0.0).astype(np.float32)
                t1 = time.time()
                obs, reward, done = env_step_fn(action)
                t2 = time.time()
                buffer = replay.add_n(buffer, action, reward.astype(np.float32), obs[..., -3:])
                t_learn, t_env = t_learn + t1 - t0, t_env + t2 - t1
                totals["learner_wait_s"] += t1 - t0
                totals["env_s"] += t2 - t1
                totals["agent_steps"] += 1
                ep_return = ep_return + reward  # a device array with the mjx backend, fetched at the episode's end
                ep_steps += 1
                loop["agent_step"] = step + 1
                bar.advance(spa)
                if done.any() and not done.all():
                    raise RuntimeError("the seeds' episodes ended at different steps: several seeds in one process "
                                       "need fixed-length episodes (every dm-control task has them)")
                if not done.all():
                    stop.episode_left(max_episode - ep_steps, spa)  # a stop waits for the episode's end
                    continue
                # ------------------------------ episode end ------------------------------------------
                env_step = loop["agent_step"] * spa
                loop["wall_time"] = time.time() - wall0
                m = jax.device_get(wait_ready(acc))  # with the mjx backend: the episode's queued steps
                ep_return = np.asarray(ep_return, np.float64)
                n_done = int(m.pop("n_updates")[0])
                dt = time.time() - t_start_episode
                shared = {"env_step": env_step, "agent_step": loop["agent_step"], "episode": loop["episode"],
                          "fps": ep_steps * spa / max(dt, 1e-9), "env_ms": 1e3 * t_env / ep_steps,
                          "learner_ms": 1e3 * t_learn / ep_steps, "n_updates": n_done, "wall_time": loop["wall_time"]}
                diverged = {}  # seed index -> its non-finite metric names
                for k in np.flatnonzero(alive):
                    means = {name: float(v[k]) / n_done for name, v in m.items()} if n_done else {}
                    row = dict(shared, episode_return=float(np.mean(ep_return[k])), **means)
                    train_csvs[k].write(row)
                    tbs[k].scalars("train", {c: row[c] for c in ("episode_return", "fps", "env_ms", "learner_ms")}
                                   | means, env_step)
                    bad = sorted(name for name, v in means.items() if not np.isfinite(v))
                    if bad:
                        report = {"env_step": env_step, "agent_step": loop["agent_step"], "seed": cfgs[k].seed,
                                  "non_finite": bad, "metrics": {c: str(v) for c, v in means.items()},
                                  "last_checkpoint": ckpts[k].latest_step()}
                        (dirs[k] / "divergence.json").write_text(json.dumps(report, indent=2))
                        diverged[k] = bad
                if n_done == ep_steps * per_step:  # a steady-state episode: per_step updates per agent step, no catch-up
                    totals["steady_fps"].append(shared["fps"])
                    totals["steady_env_ms"].append(shared["env_ms"])
                    totals["steady_learner_ms"].append(shared["learner_ms"])
                for k, bad in diverged.items():
                    alive[k] = False
                    msg = (f"non-finite learner metrics {bad} in the episode ending at env step {env_step:,}; "
                           f"stopped without saving this state. Report: {dirs[k] / 'divergence.json'}; last good "
                           f"checkpoint: agent step {ckpts[k].latest_step()}")
                    if not alive.any():
                        raise DivergenceError(msg if n == 1 else f"seed {cfgs[k].seed}, the last one left: {msg}")
                    say(f"[run] seed {cfgs[k].seed} diverged and is dropped (the other seeds go on): {msg}")
                last = mean_last_eval()
                bar.set_stats(ret=f"{ep_return[alive].mean():.0f}", eval="-" if last is None else f"{last:.0f}",
                              fps=f"{shared['fps'] * alive.sum():.0f}")
                loop["episode"] += W
                acc = zero_acc(names, n, placement)
                t_env = t_learn = 0.0
                ep_return, ep_steps = np.zeros(per_env), 0
                if env_step >= loop["next_eval"]:
                    run_eval()
                    loop["next_eval"] = (env_step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else NEVER
                if env_step >= loop["next_checkpoint"]:
                    checkpoint()
                    loop["next_checkpoint"] = (env_step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
                if stop.signal is not None and loop["agent_step"] < total_agent_steps:
                    return stop_now()
                if stop_after is not None and env_step >= stop_after and loop["agent_step"] < total_agent_steps:
                    return stop_now(f"[run] stopped after {env_step:,} env steps (--stop-after: at the first "
                                    f"episode end at or past {stop_after:,}); resume with --resume {where}")
                t_start_episode = time.time()
                before_reset, obs = pool.get_rng_states(), pool.reset()
                buffer = replay.start_episode_n(buffer, obs[..., -3:])
            # ------------------------------ end of run ---------------------------------------------------
            first_alive = int(np.flatnonzero(alive)[0])
            if eval_csv_last_step(dirs[first_alive]) != loop["agent_step"] * spa:
                run_eval()
            loop["wall_time"] = time.time() - wall0
            checkpoint()
            write_timings()
    finally:
        bar.close()
        for tb in tbs:
            tb.close()
        for ck in ckpts:
            ck.close()
        pool.close()
    last = mean_last_eval()
    say(f"[run] done: {loop['agent_step'] * spa:,} env steps in {loop['wall_time']:.0f} s; final eval return "
        + (f"{last:.1f}" if n == 1 else f"{last:.1f} (mean of {int(alive.sum())} seeds)") + f"; run dir {where}")
    return dirs[0] if n == 1 else dirs


def split_checkpoint_path(source) -> tuple[Path, int | None]:
    """A run directory -> (it, None: its latest checkpoint); <run>/checkpoints/<step> -> (run, step)."""
    path = Path(source)
    if path.parent.name == "checkpoints" and path.name.isdigit():
        return path.parent.parent, int(path.name)
    return path, None


def load_conv_trunk(state, source) -> "learner.TrainState":
    """Copy the conv trunk of another run's checkpoint (run dir or <run>/checkpoints/<step>) into `state`'s
    online and target encoders (transfer, docs/SPEC.md §6)."""
    path, step = split_checkpoint_path(source)
    src_cfg = load_run_config(path)
    template = learner.create(src_cfg.learner, state.obs_shape, state.action_dim, jax.random.PRNGKey(0))
    if jax.tree_util.tree_structure(template.encoder["trunk"]) != jax.tree_util.tree_structure(state.encoder["trunk"]):
        raise ResumeError(f"{source}: its conv trunk has another structure than this agent's")
    ck = Checkpointer(path / "checkpoints")
    try:
        src, _, _ = ck.restore(template, step=step)
    finally:
        ck.close()
    trunk = src.encoder["trunk"]
    for a, b in zip(jax.tree_util.tree_leaves(trunk), jax.tree_util.tree_leaves(state.encoder["trunk"])):
        if a.shape != b.shape:
            raise ResumeError(f"{source}: conv trunk shapes differ ({a.shape} vs {b.shape})")
    copy = lambda t: jax.tree_util.tree_map(jnp.array, t)  # noqa: E731
    return state.replace(encoder={**state.encoder, "trunk": copy(trunk)},
                         target_encoder={**state.target_encoder, "trunk": copy(trunk)})


def write_timing(run_dir, cfg, ar, totals, wall_s, n_seeds: int = 1, env_report: dict | None = None):
    """timing.json: where this session's wall time went, and the steady-state frame rate; written at the end of
    the run and at an early stop (a signal, --stop-after), so a chunked run reports each chunk. `env_report`:
    what the env pool says about this seed's session (the mjx pool: its physics and Warp's overflows)."""
    med = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    spa = ar * cfg.worlds_per_seed  # env steps per agent step
    out = {
        "device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "task": cfg.task,
        "action_repeat": ar, "worlds_per_seed": cfg.worlds_per_seed,
        "updates_per_agent_step": cfg.updates_per_step or cfg.worlds_per_seed, "batch_size": cfg.batch_size,
        "agent_steps": totals["agent_steps"], "env_steps": totals["agent_steps"] * spa, "wall_s": wall_s,
        "env_s": totals["env_s"], "learner_wait_s": totals["learner_wait_s"], "eval_s": totals["eval_s"],
        "checkpoint_s": totals["checkpoint_s"],
        "n_seeds": n_seeds,
        "env_frames_per_s_overall": totals["agent_steps"] * spa / max(wall_s, 1e-9),
        "env_frames_per_s_overall_all_seeds": n_seeds * totals["agent_steps"] * spa / max(wall_s, 1e-9),
        "steady_state": {"episodes": len(totals["steady_fps"]), "env_frames_per_s": med(totals["steady_fps"]),
                         "env_frames_per_s_all_seeds": None if not totals["steady_fps"]
                         else n_seeds * med(totals["steady_fps"]),
                         "env_ms_per_agent_step": med(totals["steady_env_ms"]),
                         "learner_wait_ms_per_agent_step": med(totals["steady_learner_ms"])},
        "notes": "per seed (this run directory) unless '_all_seeds'; " + (
            "env_s and learner_wait_s: host time dispatching the mjx env steps and act + update (the host does "
            "not wait for them: it queues an episode's steps and waits once, for its metrics), so with this "
            "backend only the frame rates compare with the dmc backend's; "
            if cfg.env_backend == "mjx" else
            "env_s: host time stepping the envs of all seeds (render + physics; parallel worker processes for "
            "several seeds); learner_wait_s: host time in act + update dispatch, i.e. waiting for the device (the "
            "update overlaps env.step); ") + "medians over episodes with exactly one update per agent step.",
    } | (env_report or {})
    (Path(run_dir) / "timing.json").write_text(json.dumps(out, indent=2))


def eval_csv_last_step(run_dir) -> int | None:
    from ambs_jax.logging import read_csv

    cols = read_csv(Path(run_dir) / "eval.csv")
    return int(cols["env_step"][-1]) if cols else None
