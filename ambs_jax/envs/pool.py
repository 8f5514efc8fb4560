"""The environments of N seeds, stepped together: in this process, or one worker process per seed.

Each seed owns a `Group`: its training env and its evaluation envs. A pool calls the same `Group` method on
every seed at once. `InProcessPool` calls them one after another (one seed, or envs that need no rendering);
`ProcessPool` sends the call to every worker first and then collects the answers, so the seeds' physics and
rendering run in parallel, each worker with its own GL context. Both return NumPy arrays with a leading seed axis.
A seed's training env may be a `Worlds` (several envs stepped as one: `RunConfig.worlds_per_seed`); training
observations, rewards and dones then have a second, world axis.

Workers are started with the "spawn" method (forking a process that has initialised JAX or a GL context is
unsafe); a worker builds its envs itself from the seed's `RunConfig` and never touches the accelerator.
"""
from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import signal
import traceback

import numpy as np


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
    n: int

    def _call(self, method: str, per_seed_args=None) -> list:
        raise NotImplementedError

    def spaces(self):
        return self._call("spaces")[0]

    def reset(self) -> np.ndarray:
        return np.stack(self._call("reset"))

    def step(self, actions):
        return stack_steps(self._call("step", [(a,) for a in actions]))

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
        from ambs_jax import training

        group = Group(*training.make_envs(cfg))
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
