"""The jitted programs the training loop calls, each covering all N seeds in one call (the seed axis of
`ambs_jax.placement`): the update on a batch sampled from each seed's device replay, acting (exploration and
evaluation), and the per-episode metric sums. Seed k computes what a 1-seed run computes. The learner module is
the agent's (`ambs_jax.agents.learner_module`, chosen at trace time from the TrainState's static config).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ambs_jax import agents
from ambs_jax.config import UPDATE_SCHEDULES
from ambs_jax.placement import seed_slice, stack

SAMPLE_SALT = 0x5EED


def _train_step(state, buffer, acc, schedule_step, batch_size: int, due=None, pse=None):
    """One update of ONE seed on a fresh batch sampled from its device replay; metrics added to its sums.
    `due`: how the schedule is compiled (learner._update); `pse`: drq_pses's trajectory pairs (None otherwise),
    the same for every seed."""
    mod = agents.of(state)
    batch = mod.sample_batch(state, buffer, jax.random.fold_in(state.rng, SAMPLE_SALT), batch_size)
    state, m = mod._update(state, batch, schedule_step, due, pse)
    return state, _accumulate(acc, m)


def _accumulate(acc, m):
    """The running sums `acc` plus one update's metrics `m`."""
    return {k: acc[k] + m[k] for k in m} | {"n_updates": acc["n_updates"] + 1}


def _train_step_seeds(states, buffers, accs, schedule_step, batch_size: int, due=None, pse=None):
    """All seeds' updates in one program, the update UNROLLED over the seeds (n copies of the one-seed graph):
    each seed runs exactly the kernels of a one-seed run. The replay sampling is vmapped (a batched gather)."""
    n = accs["n_updates"].shape[0]
    mod = agents.of(states)
    batches = jax.vmap(lambda b, s: mod.sample_batch(s, b, jax.random.fold_in(s.rng, SAMPLE_SALT), batch_size))(
        buffers, states)
    outs = []
    for k in range(n):
        state, m = mod._update(seed_slice(states, k), seed_slice(batches, k), schedule_step, due, pse)
        outs.append((state, _accumulate(seed_slice(accs, k), m)))
    return stack([o[0] for o in outs]), stack([o[1] for o in outs])


def _train_step_seeds_vmap(states, buffers, accs, schedule_step, batch_size: int, due=None, pse=None):
    """The same, vmapped over the seeds: one batched graph; convolutions with per-seed weights become grouped
    convolutions, measured 2.1x slower per seed than one seed's update on an H100 (results/README.md)."""
    return jax.vmap(lambda s, b, a: _train_step(s, b, a, schedule_step, batch_size, due, pse))(states, buffers, accs)


# One update per call, not a lax.scan over K: on the CPU backend XLA runs a scanned update ~15x slower than
# separate calls (loop-carried copies of the whole state); the K catch-up updates are K calls.
train_step = jax.jit(_train_step_seeds, donate_argnums=(0, 2), static_argnames=("batch_size", "due"))
train_step.__doc__ = ("train_step(states, buffers, accs, schedule_step, batch_size, due=None, pse=None) -> (states, "
                      "accs): all seeds; `due` (static) as learner.update's; `pse` drq_pses's trajectory pairs.")
train_step_vmap = jax.jit(_train_step_seeds_vmap, donate_argnums=(0, 2), static_argnames=("batch_size", "due"))
SEED_UPDATES = ("unroll", "vmap")  # the first is the training loop's default (training.train's seed_update)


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

    def sharded(states, buffers, accs, schedule_step, batch_size, due=None, pse=None):
        shared = () if pse is None else (pse,)  # the trajectory pairs: replicated, every seed reads all of them

        def local(st, bu, ac, sc, *p):
            return body(st, bu, ac, sc, batch_size=batch_size, due=due, pse=p[0] if p else None)

        return jax.shard_map(local, mesh=placement.mesh,
                             in_specs=(P("seed"), P("seed"), P("seed"), P()) + (P(),) * len(shared),
                             out_specs=P("seed"))(states, buffers, accs, schedule_step, *shared)

    return jax.jit(sharded, donate_argnums=(0, 2), static_argnames=("batch_size", "due"))


def make_step_fn(placement, seed_update: str, schedule: str = "auto", pse=None):
    """step(states, buffers, accs, schedule_step: int, batch_size) -> (states, accs): one update of every seed, the
    every-k actor / target schedule at the agent step `schedule_step` compiled as `schedule` (UPDATE_SCHEDULES;
    "host": the host picks the variant, learner.due_for; it counts the updates, which SLAC's pre-training switch
    reads, from the states' step at the first call). `pse`: drq_pses's trajectory pairs (a pses.PSEData,
    replicated on the placement's devices), given to every update; None for every other agent."""
    jitted, schedule = _jitted_step(placement, seed_update), resolve_update_schedule(schedule)
    extra = {} if pse is None else {"pse": pse}  # no pse: the call (and its compiled program) exactly as before
    done = []  # the updates so far (every seed's state.step), read from the states once, then counted here

    def step(states, buffers, accs, schedule_step: int, batch_size: int):
        if not done:
            done.append(int(jax.device_get(states.step).ravel()[0]))
        due = agents.of(states).due_for(states.cfg, schedule, schedule_step, updates_done=done[0])
        out = jitted(states, buffers, accs, jnp.int32(schedule_step), batch_size=batch_size, due=due, **extra)
        done[0] += 1
        return out

    return step


def _explore(states, obs, keys, step):
    """Stochastic actions (N, A) for agent step `step` (each seed's key folded with the step: resumable). `obs`:
    what the agent's `act` reads (its history, `agents.init_history`; AMBS: the frame stacks)."""
    act = agents.of(states).act
    return jax.vmap(lambda s, o, k: act(s, o, jax.random.fold_in(k, step)))(states, obs, keys)


def _explore_worlds(states, obs, keys, step):
    """`explore` for several worlds per seed: obs (N, W, ...) -> actions (N, W, A), world w's key folded in too."""
    act = agents.of(states).act

    def one_seed(s, o, k):
        k = jax.random.fold_in(k, step)
        worlds = jax.tree_util.tree_leaves(o)[0].shape[0]
        return jax.vmap(lambda ow, w: act(s, ow, jax.random.fold_in(k, w)))(o, jnp.arange(worlds))
    return jax.vmap(one_seed)(states, obs, keys)


def _act_eval(states, obs):
    """Deterministic actions (N, E, A) for obs (N, E, H, W, C): each seed's policy on its E eval envs."""
    act = agents.of(states).act
    return jax.vmap(lambda s, o: act(s, o, jax.random.PRNGKey(0), deterministic=True))(states, obs)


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


def _first_seed_update(states, batch, pse):
    """Seed 0's update: what `metric_names` traces. A module-level function, not a lambda, so that JAX's trace
    cache serves every later call with the same config and shapes (a resume, a second run in one process): the
    trace of the whole update, ~1.3 s on a CPU, is paid once."""
    return agents.of(states)._update(seed_slice(states, 0), batch, pse=pse)


def metric_names(states, obs_shape, action_dim, batch_size=2, pse=None) -> list[str]:
    """The names of the metrics one update returns (the sums `train_step` keeps), sorted."""
    b = agents.of(states).example_batch(states.cfg, obs_shape, action_dim, batch_size)
    _, m = jax.eval_shape(_first_seed_update, states, b, pse)
    return sorted(m)


def zero_acc(names, n: int, placement):
    """All seeds' metric sums at zero, `n_updates` included, placed as the seed-stacked arrays."""
    acc = {k: jnp.zeros((n,), jnp.float32) for k in names} | {"n_updates": jnp.zeros((n,), jnp.int32)}
    return placement.put(acc)  # committed, like the update's outputs: one compilation
