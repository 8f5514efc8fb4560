"""The MJX backend's environment pool: every seed's training world and evaluation worlds simulated (mjx_env) and
ray-traced (mjx_render) on the device, frame stacks kept there, so pixels go from the renderer into the device
replay buffer without visiting the host (`experiments.run --env-backend mjx`).

It answers the same calls as `ambs_jax.envs.pool`'s pools (`spaces`, `reset`, `step`, `eval_reset`,
`eval_step`, RNG state for resume), so `training.train` runs it unchanged, with two differences: observations are
device arrays (uint8, (seeds, H, W, 3k), channels last, oldest frame first, as dm-control's), and `step_on_device`
(what the loop calls) leaves the rewards on the device too: episodes have a fixed length, so the host knows when
one ends without asking the device, and the host never waits for a training step (`step`, for callers that want
host rewards, does). Each seed trains in `worlds_per_seed` worlds (default one, the released code's one
environment; several: observations (seeds, W, H, W, 3k), rewards and dones (seeds, W)); the `eval_episodes`
evaluation worlds of every seed step together in one call.

Every world of a pool starts its episodes together and all episodes last 1,000 env steps, as the loop needs.
Randomness: seed s's training worlds draw their resets from jax.random.key(s), its evaluation worlds from
key(s + 10,000) (the dm-control backend seeds its eval envs from seed + 10,000 + i too); each reset splits the
key, and the keys are the RNG state a checkpoint keeps.
"""
from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

EVAL_SEED_OFFSET = 10_000


def _stack_of(frame, k: int):
    """The frame stack at reset: `frame` (..., H, W, 3) repeated k times -> (..., H, W, 3k)."""
    return jnp.concatenate([frame] * k, axis=-1)


def _pushed(stack, frame):
    return jnp.concatenate([stack[..., 3:], frame], axis=-1)


@functools.lru_cache(maxsize=8)
def programs(task: str, action_repeat: int | None, n_worlds: int, frame_stack: int, render, physics: str = "jax",
             video_frames: int = 0):
    """(env, renderer, reset, step) for `n_worlds` worlds of `task`, jitted; cached, so pools of the same shapes
    (a resumed run, evaluation worlds as many as the training ones, tests) share one compilation.
    reset(keys (n,)) -> (states, stacks (n, H, W, 3k) uint8); step(states, stacks, actions (n, A), live (n,)) ->
    (states, stacks, rewards (n,), dones (n,)); worlds not `live` stay as they are and report done.

    `video_frames` T > 0: the natural-video background (recoloured model, `EnvState.bg_frame`): reset(keys, clip,
    bg_frame) and step(states, stacks, actions, live, clip) take the clip (T, H, W) uint8 on the device (an
    argument, not a constant of the program) and each world's previous counter (< 0: a random start), and
    composite every rendered frame (`mjx_render.composite_video`)."""
    from ambs_jax.envs.mjx import env as mjx_env
    from ambs_jax.envs.mjx.render import MJXRenderer, video_observation

    env = mjx_env.MJXEnv(task, action_repeat, physics, worlds=n_worlds, video_frames=video_frames)
    renderer = MJXRenderer(env, n_worlds, render)

    def reset(keys, clip=None, bg_frame=None):
        states = jax.vmap(env.reset)(keys, bg_frame)
        return states, _stack_of(video_observation(renderer(states), states, clip), frame_stack)

    def step(states, stacks, actions, live, clip=None):
        new, reward, done = jax.vmap(env.step)(states, actions)
        keep = lambda a, b: jnp.where(live.reshape(live.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        new = jax.tree_util.tree_map(keep, new, states)  # finished evaluation worlds stay as they are
        stacks = keep(_pushed(stacks, video_observation(renderer(new), new, clip)), stacks)
        return new, stacks, jnp.where(live, reward, 0.0), done | ~live

    return env, renderer, jax.jit(reset), jax.jit(step)


def video_clips(cfg, size: int = 84):
    """(training clip, evaluation clip) of `cfg`'s ``--background video`` as device arrays (T, size, size) uint8:
    the backgrounds the dm-control backend's seed `cfg.seed` would make (`backgrounds.make_backgrounds`, the same
    sources, disjointness check and shuffled concatenation; its first evaluation env's for evaluation). All seeds'
    worlds share them, each world at its own frame."""
    from ambs_jax.envs.dmc.backgrounds import make_backgrounds
    from ambs_jax.envs.mjx.render import device_clip

    kw = {} if cfg.eval_background_source is None else {"eval_source": cfg.eval_background_source}
    train_bg, eval_bg = make_backgrounds("video", cfg.background_source, seed=cfg.seed,
                                         allow_overlap=cfg.allow_background_overlap, image_size=size, **kw)
    return jnp.asarray(device_clip(train_bg)), jnp.asarray(device_clip(eval_bg))


class MJXPool:
    """`ambs_jax.envs.pool.EnvPool` with every seed's worlds on the device (`on_device`)."""

    on_device = True  # device observations; `step_on_device` leaves the rewards there too

    def __init__(self, cfgs, frame_stack: int = 3, render=None):
        from ambs_jax.config import resolve_mjx_physics
        from ambs_jax.envs.mjx import env as mjx_env
        from ambs_jax.envs.mjx.render import render_config, require_warp

        cfg = cfgs[0]
        mjx_env.check_task(cfg.task)
        if cfg.background not in ("none", "video"):
            raise ValueError(f"--env-backend mjx renders clean or --background video backgrounds, not --background "
                             f"{cfg.background}; use --env-backend dmc for the skybox video")
        require_warp()
        self.n, self.e, self.k = len(cfgs), int(cfg.eval_episodes), int(frame_stack)
        self.w = int(cfg.worlds_per_seed)
        self.render_config = rc = render or render_config(cfg.task, samples_per_pixel=cfg.mjx_spp)
        # every input of the jitted reset / step is committed to this one device: jit compiles a program again
        # when an argument's placement changes from uncommitted (a fresh jnp array) to committed (a jitted
        # function's output, e.g. the learner's actions), which made the step compile three times in a run
        self.device = jax.local_devices()[0]
        # natural video: the training and evaluation clips (disjoint, as the dm-control backend's) on the device
        self.clips = tuple(map(self._put, video_clips(cfg, rc.size))) if cfg.background == "video" else (None, None)
        lengths = [0 if c is None else int(c.shape[0]) for c in self.clips]
        physics = resolve_mjx_physics(cfg.mjx_physics)
        build = lambda n, t: programs(cfg.task, cfg.action_repeat, n, self.k, rc, physics, t)  # noqa: E731
        self.env, _, *self._train_fns = build(self.n * self.w, lengths[0])
        self._eval_fns = build(self.n * self.e, lengths[1])[2:]
        # per seed, the frame counters of its training / evaluation worlds restored from a checkpoint (None: none)
        self._restored_frames = [[None, None] for _ in cfgs]
        self.keys = [[jax.random.key(c.seed), jax.random.key(c.seed + EVAL_SEED_OFFSET)] for c in cfgs]
        self._train = self._eval = None  # (EnvState batch, frame stacks) / EnvState batch
        self._t = 0  # agent steps since the training worlds' reset
        self._all_live = self._put(jnp.ones((self.n * self.w,), bool))  # the training worlds always step
        # per seed and kind of world: episodes in which Warp dropped something, and the OR of what (timing.json;
        # the first such episode of a kind is the one that warns)
        self.overflow_episodes = {w: np.zeros(self.n, np.int64) for w in ("training", "evaluation")}
        self.overflow_bits = {w: np.zeros(self.n, np.int64) for w in ("training", "evaluation")}

    def _put(self, x):
        """`x` (None, or arrays of any placement) committed to the pool's device."""
        return None if x is None else jax.device_put(x, self.device)

    def _check_overflow(self, states, which: str) -> None:
        """At an episode's end (the host reads the device then anyway): warn, once per kind of world, if MuJoCo
        Warp dropped contacts or constraint rows in any world this episode (`EnvState.overflow`)."""
        from ambs_jax.envs.mjx.env import DROPPED_OVERFLOWS, overflow_names

        bits = np.asarray(states.overflow) & DROPPED_OVERFLOWS
        per_seed = bits.reshape(self.n, -1)
        warned = self.overflow_episodes[which].any()
        self.overflow_episodes[which] += (per_seed != 0).any(axis=1)
        self.overflow_bits[which] |= np.bitwise_or.reduce(per_seed, axis=1)
        if warned or not bits.any():
            return
        names = ", ".join(overflow_names(np.bitwise_or.reduce(bits.ravel())))
        warnings.warn(f"MuJoCo Warp dropped {names} stepping the {bits.size} {which} worlds this episode "
                      f"({int((bits != 0).sum())} flagged), so their physics was not MuJoCo's. The pool sizes "
                      "Warp's buffers for its worlds from MJX's one-world defaults, which this model outgrew: "
                      "run with --mjx-physics jax (warned once)", RuntimeWarning, stacklevel=3)

    def env_report(self, k: int) -> dict:
        """Seed k's Warp overflows this session, for its timing.json: the training episodes and the evaluations
        (all their episodes) in which MuJoCo Warp dropped contacts or constraint rows in any of the seed's worlds,
        and what it dropped (zeros and empty lists: every step was MuJoCo's physics)."""
        from ambs_jax.envs.mjx.env import overflow_names

        ep, bits = self.overflow_episodes, self.overflow_bits
        return {"physics": self.env.physics, "warp_overflow": {
            "training_episodes": int(ep["training"][k]), "evaluations": int(ep["evaluation"][k]),
            "training_dropped": overflow_names(bits["training"][k]),
            "evaluation_dropped": overflow_names(bits["evaluation"][k])}}

    def _draw(self, which: int, per_seed: int):
        """Fresh reset keys (seeds * per_seed,) for the training (0) or evaluation (1) worlds; the seeds' keys
        move on."""
        out = []
        for ks in self.keys:
            ks[which], sub = jax.random.split(ks[which])
            out.append(jax.random.split(sub, per_seed))
        return self._put(jnp.concatenate(out))

    # -- the pool interface (ambs_jax.envs.pool.EnvPool) ------------------------------------------------------
    def spaces(self):
        size = self.render_config.size
        return (self.env.action_repeat, (size, size, 3 * self.k), self.env.action_dim,
                self.env.episode_agent_steps)

    def _per_seed(self, x):
        """(seeds * W, ...) -> (seeds, ...) for one world per seed, (seeds, W, ...) for several."""
        return x.reshape((self.n,) + ((self.w,) if self.w > 1 else ()) + x.shape[1:])

    def _bg_frames(self, which: int, states, per_seed: int):
        """The worlds' video frame counters for a reset: those of `states` (their last episode), else those a
        checkpoint restored, else -1 (a random start); None without a video background."""
        if self.clips[which] is None:
            return None
        if states is not None:
            return self._put(states.bg_frame)
        out = np.full((self.n, per_seed), -1, np.int32)
        for k, r in enumerate(self._restored_frames):
            if r[which] is not None:
                out[k] = np.resize(np.asarray(r[which], np.int32), per_seed)
        return self._put(out.ravel())

    def reset(self):
        prev = self._bg_frames(0, None if self._train is None else self._train[0], self.w)
        states, stacks = self._train_fns[0](self._draw(0, self.w), self.clips[0], prev)
        self._train, self._t = (states, stacks), 0
        return self._per_seed(stacks)

    def _step(self, actions):
        states, stacks = self._train
        actions = self._put(jnp.asarray(actions, jnp.float32).reshape((self.n * self.w, -1)))
        states, stacks, reward, done = self._train_fns[1](states, stacks, actions, self._all_live, self.clips[0])
        self._train = (states, stacks)
        self._t += 1
        return self._per_seed(stacks), self._per_seed(reward), self._per_seed(done)

    def step(self, actions):
        """(obs on the device, rewards (float64) and dones on the host): waits for the step."""
        obs, reward, done = self._step(actions)
        done = np.asarray(done)
        if done.all():
            self._check_overflow(self._train[0], "training")
        return obs, np.asarray(reward, np.float64), done

    def step_on_device(self, actions):
        """(obs, rewards (float32), both on the device, and dones on the host, from the step count: every world
        of the pool reset together and episodes last `episode_agent_steps`). Nothing waits for the device but
        the episode's last step, which checks the host's count against the simulator's time limit."""
        obs, reward, done = self._step(actions)
        ends = self._t >= self.env.episode_agent_steps
        if ends and not np.asarray(done).all():
            raise RuntimeError(f"the mjx worlds' episodes did not end at agent step {self._t} "
                               f"({self.env.episode_agent_steps} expected)")
        if ends:
            self._check_overflow(self._train[0], "training")
        return obs, reward, np.full(done.shape, ends)

    def eval_reset(self):
        prev = self._bg_frames(1, self._eval, self.e)
        states, stacks = self._eval_fns[0](self._draw(1, self.e), self.clips[1], prev)
        self._eval = states
        return stacks.reshape((self.n, self.e) + stacks.shape[1:])

    def eval_step(self, obs, actions, active):
        """Step the active evaluation worlds; returns (obs (N, E, ...), rewards (N, E), dones (N, E))."""
        m = self.n * self.e
        flat = lambda x: self._put(jnp.asarray(x).reshape((m,) + jnp.shape(x)[2:]))  # noqa: E731
        states, stacks, reward, done = self._eval_fns[1](self._eval, flat(obs), flat(actions).astype(jnp.float32),
                                                         flat(active), self.clips[1])
        self._eval = states
        shape = (self.n, self.e)
        done = np.asarray(done)
        if done.all():
            self._check_overflow(states, "evaluation")
        return (stacks.reshape(shape + stacks.shape[1:]), np.asarray(reward, np.float64).reshape(shape),
                done.reshape(shape))

    def get_rng_states(self) -> list:
        """Per seed [training, evaluation]: the reset key's data; with a video background a dict of it ("key")
        and the worlds' frame counters ("bg_frame", as dm-control's env RNG state keeps its background's index)."""
        out = []
        for k, ks in enumerate(self.keys):
            row = []
            for which, key in enumerate(ks):
                data = np.asarray(jax.random.key_data(key)).tolist()
                if self.clips[which] is not None:
                    states = self._train[0] if which == 0 and self._train is not None else (
                        self._eval if which == 1 else None)
                    per = self.w if which == 0 else self.e
                    frames = (np.asarray(states.bg_frame).reshape(self.n, per)[k].tolist() if states is not None
                              else self._restored_frames[k][which])
                    data = {"key": data, "bg_frame": frames}
                row.append(data)
            out.append(row)
        return out

    def set_rng_state(self, k: int, state) -> None:
        keys = []
        for which, s in enumerate(state):
            if isinstance(s, dict):
                self._restored_frames[k][which] = s.get("bg_frame")
                s = s["key"]
            keys.append(jax.random.wrap_key_data(jnp.asarray(s, jnp.uint32)))
        self.keys[k] = keys

    def close(self):
        self._train = self._eval = None
