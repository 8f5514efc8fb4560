"""The environments of N seeds, built from their `RunConfig`s and stepped together: in this process, or one worker
process per seed.

Each seed owns a `Group`: its training env and its evaluation envs. A pool calls the same `Group` method on
every seed at once. `InProcessPool` calls them one after another (one seed, or envs that need no rendering);
`ProcessPool` sends the call to every worker first and then collects the answers, so the seeds' physics and
rendering run in parallel, each worker with its own GL context. Both return NumPy arrays with a leading seed axis.
A seed's training env may be a `Worlds` (several envs stepped as one: `RunConfig.worlds_per_seed`); training
observations, rewards and dones then have a second, world axis.

Workers are started with the "spawn" method (forking a process that has initialised JAX or a GL context is
unsafe); a worker builds its envs itself from the seed's `RunConfig` (`make_envs`) and never touches the
accelerator.

`EnvPool` is what the training loop asks of a pool; `ambs_jax.envs.mjx.pool.MJXPool` (every seed's worlds simulated
and rendered on the device) answers it too, and `make_pool` picks one of the three for a run.
"""
from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import signal
import traceback
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from ambs_jax.envs import make_env

if TYPE_CHECKING:
    from ambs_jax.config import RunConfig


@runtime_checkable
class EnvPool(Protocol):
    """The environments of N seeds as the training loop and `ambs_jax.evaluation` use them. Arrays carry a
    leading seed axis (N); a seed's training observations, rewards and dones a second, world axis when it trains
    in several worlds (`RunConfig.worlds_per_seed`); evaluation arrays are (N, E, ...) for E evaluation envs.

    What differs between pools is declared, not probed: `on_device` says where observations and rewards live,
    `step_on_device` is the step the loop calls (a host pool's is `step`), and `env_report` is None where a pool
    has nothing to add to timing.json."""

    n: int  # seeds
    on_device: bool  # observations are device arrays and `step_on_device` leaves the rewards there too

    def spaces(self) -> tuple:
        """(action repeat, observation shape (H, W, 3k), action dim, agent steps per episode)."""

    def reset(self):
        """Start every seed's training episode -> observations."""

    def step(self, actions):
        """-> (observations, rewards float64 on the host, dones on the host); waits for the step."""

    def step_on_device(self, actions):
        """The loop's step -> (observations, rewards, dones on the host). With `on_device`, nothing waits for
        the device (rewards stay there); a host pool's is its `step`."""

    def eval_reset(self):
        """Start every evaluation episode -> observations (N, E, ...)."""

    def eval_step(self, obs, actions, active):
        """Step the `active` evaluation envs -> (obs (N, E, ...), rewards (N, E), dones (N, E))."""

    def get_rng_states(self) -> list:
        """Per seed, its envs' RNG state (training, evaluation): what a checkpoint keeps."""

    def set_rng_state(self, k: int, state) -> None:
        """Seed k's envs back to an RNG state of `get_rng_states`."""

    def env_report(self, k: int) -> dict | None:
        """What the pool says about seed k's session, merged into its timing.json (None: nothing)."""

    def close(self) -> None:
        """Release the envs (worker processes, device state)."""


class Group:
    """One seed's environments: `train` (or None) and `evals` (a list)."""

    def __init__(self, train, evals):
        self.train, self.evals = train, list(evals)

    def spaces(self):
        e = self.train if self.train is not None else self.evals[0]
        return e.action_repeat, tuple(e.observation_shape), e.action_dim, e.max_episode_agent_steps

    def reset(self):
        return self.train.reset()

    def step(self, action):
        return self.train.step(action)

    def eval_reset(self):
        return np.stack([e.reset() for e in self.evals])

    def eval_step(self, actions, active):
        """Step the active eval envs; inactive ones report no observation (None), reward 0 and done."""
        out = [e.step(a) if on else (None, 0.0, True) for e, a, on in zip(self.evals, actions, active)]
        return [o for o, _, _ in out], np.array([r for _, r, _ in out]), np.array([d for _, _, d in out])

    def get_rng_state(self):
        return self.train.get_rng_state(), [e.get_rng_state() for e in self.evals]

    def set_rng_state(self, states):
        train, evals = states
        self.train.set_rng_state(train)
        for e, s in zip(self.evals, evals):
            e.set_rng_state(s)

    def close(self):
        for e in [self.train, *self.evals]:
            if e is not None:
                e.close()


def stack_steps(out):
    """[(obs, reward, done), ...] of several envs -> (obs, rewards float64, dones), each stacked on a new first
    axis."""
    return (np.stack([o for o, _, _ in out]), np.array([r for _, r, _ in out], np.float64),
            np.array([d for _, _, d in out]))


class Worlds:
    """W environments of one seed as one: reset() -> (W, ...) observations; step(actions (W, A)) -> (obs (W, ...),
    rewards (W,), dones (W,)). Their episodes have one fixed length, so they start and end together."""

    def __init__(self, envs):
        self.envs = list(envs)
        e = self.envs[0]
        self.action_repeat, self.observation_shape, self.action_dim = e.action_repeat, e.observation_shape, e.action_dim
        self.max_episode_agent_steps = e.max_episode_agent_steps

    def reset(self):
        return np.stack([e.reset() for e in self.envs])

    def step(self, actions):
        return stack_steps([e.step(a) for e, a in zip(self.envs, actions)])

    def get_rng_state(self):
        return [e.get_rng_state() for e in self.envs]

    def set_rng_state(self, states):
        for e, s in zip(self.envs, states):
            e.set_rng_state(s)

    def close(self):
        for e in self.envs:
            e.close()


class _Pool:
    """The host pools' shared calls (`EnvPool`): NumPy observations, rewards and dones."""

    n: int
    on_device = False

    def _call(self, method: str, per_seed_args=None) -> list:
        raise NotImplementedError

    def spaces(self):
        return self._call("spaces")[0]

    def reset(self) -> np.ndarray:
        return np.stack(self._call("reset"))

    def step(self, actions):
        return stack_steps(self._call("step", [(a,) for a in actions]))

    def step_on_device(self, actions):
        """Nothing of a host pool is on the device: its `step`."""
        return self.step(actions)

    def eval_reset(self) -> np.ndarray:
        return np.stack(self._call("eval_reset"))

    def eval_step(self, obs, actions, active):
        """obs (N, E, ...) is updated in place where `active`; returns (obs, rewards (N, E), dones (N, E))."""
        out = self._call("eval_step", [(a, on) for a, on in zip(actions, active)])
        for k, (os_, _, _) in enumerate(out):
            for i, o in enumerate(os_):
                if o is not None:
                    obs[k, i] = o
        return obs, np.stack([r for _, r, _ in out]), np.stack([d for _, _, d in out])

    def get_rng_states(self) -> list:
        return self._call("get_rng_state")

    def set_rng_state(self, k: int, state) -> None:
        self._call_one(k, "set_rng_state", (state,))

    def env_report(self, k: int) -> None:
        """Nothing beyond the loop's own timings."""
        return None

    def _call_one(self, k, method, args):
        raise NotImplementedError


class InProcessPool(_Pool):
    def __init__(self, groups: list[Group]):
        self.groups = groups
        self.n = len(groups)

    def _call(self, method, per_seed_args=None):
        args = per_seed_args or [()] * self.n
        return [getattr(g, method)(*a) for g, a in zip(self.groups, args)]

    def _call_one(self, k, method, args):
        return getattr(self.groups[k], method)(*args)

    def close(self):
        for g in self.groups:
            g.close()


def _worker(conn, cfg):
    os.environ["JAX_PLATFORMS"] = "cpu"  # the worker only renders; the accelerator is the learner's
    # Ctrl-C and `timeout` signal the whole process group: the parent handles them (checkpoint, then close the
    # pool); a worker dying first would take its envs' RNG state with it. A worker ends on "close", when the
    # parent's end of the pipe closes (EOF), or by SIGKILL.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        group = Group(*make_envs(cfg))
        conn.send(("ok", None))
    except BaseException as e:  # noqa: BLE001  reported to the parent, which re-raises it
        conn.send(("error", (e, traceback.format_exc())))
        return
    while True:
        try:
            method, args = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if method == "close":
            group.close()
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", getattr(group, method)(*args)))
        except BaseException as e:  # noqa: BLE001
            conn.send(("error", (e, traceback.format_exc())))


class WorkerError(RuntimeError):
    pass


class ProcessPool(_Pool):
    """One spawned worker process per seed config; raises the worker's own exception if building envs fails.
    Workers ignore SIGINT/SIGTERM (the parent checkpoints, then closes them)."""

    def __init__(self, cfgs):
        ctx = mp.get_context("spawn")
        self.n = len(cfgs)
        self._conns, self._procs = [], []
        for cfg in cfgs:
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, cfg), daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        atexit.register(self.close)  # runs before multiprocessing's own exit handler would wait on the workers
        try:
            for c in self._conns:
                self._recv(c)
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _recv(conn):
        try:
            status, value = conn.recv()
        except EOFError as e:
            raise WorkerError("an environment worker process died (see its output above)") from e
        if status == "error":
            exc, tb = value
            if isinstance(exc, Exception):
                raise exc from WorkerError(f"in an environment worker:\n{tb}")
            raise WorkerError(f"an environment worker failed:\n{tb}")
        return value

    def _call(self, method, per_seed_args=None):
        args = per_seed_args or [()] * self.n
        for c, a in zip(self._conns, args):
            c.send((method, a))
        return [self._recv(c) for c in self._conns]

    def _call_one(self, k, method, args):
        self._conns[k].send((method, args))
        return self._recv(self._conns[k])

    def close(self):
        for c, p in zip(self._conns, self._procs):
            try:
                if p.is_alive():
                    c.send(("close", ()))
                    c.recv()
            except (OSError, EOFError, BrokenPipeError):
                pass
            p.join(timeout=10)
            if p.is_alive():
                p.kill()  # SIGTERM is ignored by workers
                p.join(timeout=5)
        self._conns, self._procs = [], []
        atexit.unregister(self.close)


# ----------------------------------------------------------------------------------------------------------
# building the envs of a run
# ----------------------------------------------------------------------------------------------------------
WORLD_SEED_OFFSET = 20_000  # world w > 0 of seed s trains in an env seeded s + 20,000 + w (evaluation: s + 10,000 + i)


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


def make_pool(cfgs, workers: bool | None = None) -> EnvPool:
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


def open_pool(cfgs, workers: bool | None, check_seed_phase: bool) -> EnvPool:
    """`make_pool`, then (a fresh run) refuse a seed phase that takes the whole budget: only the pool knows the
    action repeat for sure (the task's preset when unset)."""
    pool = make_pool(cfgs, workers)
    if check_seed_phase:
        try:
            cfgs[0].check_seed_phase(pool.spaces()[0])
        except BaseException:
            pool.close()
            raise
    return pool


