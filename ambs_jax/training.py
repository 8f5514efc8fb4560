"""The host-side training loop (SPEC §4): seed steps, catch-up updates, one update per agent step,
evaluation, logging, checkpoints, resume. No maths here: the learner and the replay are jitted pure functions.

Per agent step the host (1) gets the action (the policy's jitted `act`, or uniform noise in the seed phase),
(2) dispatches ONE jitted call that samples a batch from the device replay and runs the update (returning
immediately: JAX dispatch is asynchronous), (3) steps dm-control on the CPU while the device computes, and
(4) dispatches the replay insertion of the new frame. The update samples before the new transition is added,
the released code's order. Learner metrics are summed on the device and fetched once per episode.
"""
from __future__ import annotations

import json
import math
import signal
import time
from datetime import datetime
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ambs_jax
from ambs_jax import learner, replay
from ambs_jax.checkpoint import Checkpointer
from ambs_jax.config import RunConfig, config_diff, run_config_from_dict, to_dict
from ambs_jax.envs import make_env
from ambs_jax.logging import CSVLog, TensorBoard, save_video

SAMPLE_SALT = 0x5EED
CATCHUP_POLL = 10  # catch-up updates between checks for a stop signal
NEVER = 2**62  # "no further evaluation / checkpoint" (JSON-safe, unlike inf)


class DivergenceError(RuntimeError):
    pass


class ResumeError(ValueError):
    pass


# ----------------------------------------------------------------------------------------------------------
# jitted pieces of the loop
# ----------------------------------------------------------------------------------------------------------
def _train_step(state, buffer, acc, schedule_step, batch_size: int):
    """One update on a fresh batch sampled from the device replay; its metrics added to the running sums."""
    batch = replay.sample(buffer, jax.random.fold_in(state.rng, SAMPLE_SALT), batch_size)
    state, m = learner._update(state, batch, schedule_step)
    acc = {k: acc[k] + m[k] for k in m} | {"n_updates": acc["n_updates"] + 1}
    return state, acc


# One update per call, not a lax.scan over K: on the CPU backend XLA runs a scanned update ~15x slower than
# separate calls (loop-carried copies of the whole state); the K catch-up updates are K calls.
train_step = jax.jit(_train_step, donate_argnums=(0, 2), static_argnames="batch_size")


@jax.jit
def explore(state, obs, key, step):
    """A stochastic action for agent step `step` (key folded with the step: resumable, no host RNG)."""
    return learner.act(state, obs, jax.random.fold_in(key, step))


def metric_names(state, obs_shape, action_dim, batch_size=2) -> list[str]:
    b = learner.Batch(obs=jnp.zeros((batch_size,) + obs_shape, jnp.uint8),
                      action=jnp.zeros((batch_size, action_dim)), reward=jnp.zeros((batch_size,)),
                      next_obs=jnp.zeros((batch_size,) + obs_shape, jnp.uint8))
    _, m = jax.eval_shape(learner._update, state, b)
    return sorted(m)


def zero_acc(names):
    acc = {k: jnp.zeros((), jnp.float32) for k in names} | {"n_updates": jnp.zeros((), jnp.int32)}
    return jax.device_put(acc, jax.devices()[0])  # committed, like the update's outputs: one compilation


# ----------------------------------------------------------------------------------------------------------
# evaluation
# ----------------------------------------------------------------------------------------------------------
def evaluate(state, envs, record: bool):
    """One deterministic episode in each env, stepped in lockstep with ONE batched act call per step."""
    obs = np.stack([e.reset() for e in envs])
    returns = np.zeros(len(envs))
    done = np.zeros(len(envs), bool)
    frames = [obs[0, ..., -3:].copy()] if record else None
    while not done.all():
        actions = np.asarray(learner.act(state, obs, jax.random.PRNGKey(0), deterministic=True))
        for i, e in enumerate(envs):
            if done[i]:
                continue
            o, r, d = e.step(actions[i])
            obs[i] = o
            returns[i] += r
            done[i] = d
        if record and not done[0]:
            frames.append(obs[0, ..., -3:].copy())
    return returns, frames


def make_envs(cfg: RunConfig):
    """The training env and `eval_episodes` evaluation envs, each with its own background (disjoint clips)."""
    if cfg.task.startswith("synthetic"):
        if cfg.background != "none":
            raise ValueError("backgrounds need a dm-control task, not the synthetic one")
        kw = {"episode_agent_steps": cfg.episode_agent_steps}
        return (make_env(cfg.task, cfg.seed, cfg.action_repeat, **kw),
                [make_env(cfg.task, cfg.seed + 10_000 + i, cfg.action_repeat, **kw) for i in range(cfg.eval_episodes)])
    train_bg, eval_bgs = None, [None] * cfg.eval_episodes
    if cfg.background != "none":
        from ambs_jax.envs.backgrounds import make_background, make_backgrounds

        kw = {} if cfg.eval_background_source is None else {"eval_source": cfg.eval_background_source}
        train_bg, first_eval = make_backgrounds(cfg.background, cfg.background_source, seed=cfg.seed,
                                                allow_overlap=cfg.allow_background_overlap, **kw)
        eval_source = cfg.eval_background_source if cfg.eval_background_source is not None else cfg.background_source
        eval_bgs = [first_eval] + [make_background(cfg.background, "eval", eval_source, seed=cfg.seed + 10_000 + i)
                                   for i in range(1, cfg.eval_episodes)]
    env = make_env(cfg.task, cfg.seed, cfg.action_repeat, background=train_bg)
    evals = [make_env(cfg.task, cfg.seed + 10_000 + i, cfg.action_repeat, background=bg)
             for i, bg in enumerate(eval_bgs)]
    return env, evals


# ----------------------------------------------------------------------------------------------------------
# run directory
# ----------------------------------------------------------------------------------------------------------
def make_run_dir(cfg: RunConfig) -> Path:
    bg = "" if cfg.background == "none" else f"_{cfg.background}"
    abl = "".join(f"-{a}" for a in cfg.learner.ablations)
    name = cfg.run_name or (f"{cfg.task}/{cfg.learner.agent}{abl}_{cfg.learner.loss_form}{bg}_seed{cfg.seed}_"
                            f"{datetime.now():%Y%m%d-%H%M%S}")
    d = Path(cfg.log_dir) / name
    if (d / "config.json").exists():
        raise FileExistsError(f"run directory {d} already holds a run: pass --resume {d} to continue it, "
                              f"or another --run-name")
    d.mkdir(parents=True, exist_ok=True)
    return d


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
        return run_config_from_dict(saved["run"])
    except (TypeError, ValueError, KeyError) as e:
        raise ResumeError(f"cannot resume from {run_dir}: its config does not fit this version: {e}") from e


def check_resume_config(saved: RunConfig, requested: RunConfig, allowed=("env_steps",)) -> None:
    diff = config_diff(saved, requested, ignore=allowed)
    if diff:
        lines = "\n".join(f"  {k}: run has {a!r}, you asked for {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ResumeError(f"the resume directory was made with another configuration; fields that differ:\n{lines}\n"
                          f"Drop those flags to resume with the run's own configuration.")


# ----------------------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------------------
class _Stop:
    """SIGINT / SIGTERM -> checkpoint and exit cleanly at the next agent step."""

    def __init__(self):
        self.signal = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum, frame):
        if self.signal is not None:  # second signal: give up at once
            raise KeyboardInterrupt
        self.signal = signum
        print(f"\n[run] received {signal.Signals(signum).name}: checkpointing and stopping ...", flush=True)

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def train(cfg: RunConfig, resume: str | Path | None = None, progress: bool = True, quiet: bool = False,
          stop_after: int | None = None) -> Path:
    """Train one agent; returns the run directory. `resume`: a run directory to continue (cfg must match it,
    except env_steps, which may be raised to extend the run; the replay keeps its capacity).
    `stop_after`: checkpoint and return once this many env steps are done (a session-sized chunk of a long
    run, or a simulated interruption); `--resume` continues exactly."""
    cfg.validate()
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    replay_capacity = None
    if resume is not None:
        run_dir = Path(resume)
        check_resume_config(load_run_config(run_dir), cfg)
        replay_capacity = json.loads((run_dir / "config.json").read_text()).get("replay_capacity")
    else:
        run_dir = make_run_dir(cfg)

    try:
        env, eval_envs = make_envs(cfg)
    except BaseException:
        if resume is None:  # a refused input (say a background source without frames) leaves no empty run dir
            _remove_empty_dirs(run_dir, stop_at=Path(cfg.log_dir))
        raise
    ar = env.action_repeat
    obs_shape, frame_shape, action_dim = env.observation_shape, env.observation_shape[:2] + (3,), env.action_dim
    total_agent_steps = math.ceil(cfg.env_steps / ar)
    # the buffer never holds more than the run's transitions; a resumed (possibly extended) run keeps its size
    capacity = replay_capacity or min(cfg.capacity, total_agent_steps + 1)
    (run_dir / "config.json").write_text(json.dumps(
        {"ambs_jax_version": ambs_jax.__version__, "replay_capacity": capacity, "run": to_dict(cfg)}, indent=2))
    say(f"[run] {cfg.task}: action repeat {ar}, {cfg.env_steps:,} env steps = {total_agent_steps:,} agent steps, "
        f"device {jax.devices()[0].device_kind} ({jax.default_backend()}), run dir {run_dir}")

    key = jax.random.PRNGKey(cfg.seed)
    k_learner, k_act = jax.random.split(key)
    state = learner.create(cfg.learner, obs_shape, action_dim, k_learner)
    if cfg.init_encoder and resume is None:
        state = load_conv_trunk(state, cfg.init_encoder)
        say(f"[run] conv trunk initialised from {cfg.init_encoder}" + (" (frozen)" if cfg.learner.freeze_conv else ""))
    buffer = replay.init(capacity, frame_shape, action_dim, env.max_episode_agent_steps, verbose=not quiet)
    # committed to the device, as the arrays a checkpoint restores are: jit keys its cache on committedness, so a
    # fresh and a resumed run then share one compilation of each step (a mix compiled the update 3 times on resume)
    state, buffer = jax.device_put((state, buffer), jax.devices()[0])  # aliases: no copy
    names = metric_names(state, obs_shape, action_dim)
    np_rng = np.random.default_rng(cfg.seed)

    loop = {"agent_step": 0, "episode": 0, "next_eval": cfg.eval_every if cfg.eval_every else NEVER,
            "next_checkpoint": cfg.checkpoint_every if cfg.checkpoint_every else NEVER,
            "last_eval_return": None, "mid_episode": False, "wall_time": 0.0}
    ckpt = Checkpointer(run_dir / "checkpoints")
    if resume is not None and ckpt.latest_step() is not None:
        state, loop, restored = ckpt.restore(state, buffer if cfg.save_replay else None)
        if restored is not None:
            buffer = restored
        else:
            say("[run] checkpoint holds no replay: refilling it with seed_steps random actions before learning")
            loop["refill_until"] = loop["agent_step"] + cfg.seed_steps
        env.set_rng_state(loop["env_rng"])
        for e, s in zip(eval_envs, loop["eval_rng"]):
            e.set_rng_state(s)
        np_rng.bit_generator.state = loop["np_rng"]
        say(f"[run] resumed from {run_dir} at agent step {loop['agent_step']:,} "
            f"(env step {loop['agent_step'] * ar:,})" + (" (mid-episode: starting a new episode)"
                                                        if loop.get("mid_episode") else ""))
    elif resume is not None:
        say(f"[run] {run_dir} has no complete checkpoint yet: starting from scratch")
    resumed_env_step = loop["agent_step"] * ar if resume is not None else None

    fields_train = ["env_step", "agent_step", "episode", "episode_return", "fps", "env_ms", "learner_ms",
                    "n_updates", "wall_time"] + names
    train_csv = CSVLog(run_dir / "train.csv", fields_train, truncate_after=resumed_env_step)
    eval_csv = CSVLog(run_dir / "eval.csv", ["env_step", "agent_step", "episode", "eval_return_mean",
                                             "eval_return_std", "eval_returns", "wall_time"],
                      truncate_after=resumed_env_step)
    tb = TensorBoard(run_dir / "tb")

    def checkpoint(mid_episode=False):
        loop_state = dict(loop, env_rng=env.get_rng_state(), eval_rng=[e.get_rng_state() for e in eval_envs],
                          np_rng=np_rng.bit_generator.state, mid_episode=mid_episode)
        need = replay.nbytes(capacity, frame_shape, action_dim, env.max_episode_agent_steps) if cfg.save_replay else 0
        ckpt.save(loop["agent_step"], state, loop_state, buffer if cfg.save_replay else None,
                  min_free_bytes=int(1.1 * need) + (64 << 20))

    def run_eval():
        t = time.time()
        returns, frames = evaluate(state, eval_envs, record=cfg.video)
        env_step = loop["agent_step"] * ar
        loop["last_eval_return"] = float(returns.mean())
        row = {"env_step": env_step, "agent_step": loop["agent_step"], "episode": loop["episode"],
               "eval_return_mean": returns.mean(), "eval_return_std": returns.std(),
               "eval_returns": " ".join(f"{r:.1f}" for r in returns), "wall_time": loop["wall_time"]}
        eval_csv.write(row)
        tb.scalars("eval", {"return": returns.mean()}, env_step)
        if frames:
            save_video(run_dir / "videos" / f"eval_{env_step:08d}.gif", frames)
        say(f"[eval] env step {env_step:,}: return {returns.mean():.1f} ± {returns.std():.1f} "
            f"({time.time() - t:.1f} s)")

    acc = zero_acc(names)
    totals = {"env_s": 0.0, "learner_wait_s": 0.0, "eval_s": 0.0, "checkpoint_s": 0.0, "agent_steps": 0,
              "steady_fps": [], "steady_env_ms": [], "steady_learner_ms": []}
    t_env = t_learn = 0.0
    ep_return, ep_steps = 0.0, 0
    t_start_episode = time.time()
    wall0 = time.time() - loop["wall_time"]
    session_start = time.time()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total_agent_steps * ar, initial=loop["agent_step"] * ar, unit="frame", dynamic_ncols=True,
                   desc=cfg.task, mininterval=1.0)

    obs = env.reset()
    buffer = replay.start_episode(buffer, obs[..., -3:])
    catchup = cfg.seed_steps if cfg.catchup_updates is None else cfg.catchup_updates
    learn_from = max(cfg.seed_steps, loop.get("refill_until", 0))
    try:
        with _Stop() as stop:
            if loop["agent_step"] == 0 and cfg.eval_every > 0:
                run_eval()  # the untrained policy, at env step 0 (as the released code)
            while loop["agent_step"] < total_agent_steps:
                step = loop["agent_step"]
                t0 = time.time()
                if step < learn_from:
                    action = np_rng.uniform(-1.0, 1.0, action_dim).astype(np.float32)
                else:
                    action = np.asarray(explore(state, obs, k_act, step))
                    n = catchup if (step == learn_from and catchup > 0) else 1
                    sched = jnp.int32(step)
                    if loop.get("catchup_remaining"):  # a catch-up interrupted by a signal: finish it first
                        for _ in range(loop.pop("catchup_remaining")):
                            state, acc = train_step(state, buffer, acc, jnp.int32(loop["catchup_step"]),
                                                    batch_size=cfg.batch_size)
                    for i in range(n):
                        if n > 1 and i % CATCHUP_POLL == 0 and i:
                            jax.block_until_ready(acc)  # stay responsive to SIGINT/SIGTERM in a long catch-up
                            if stop.signal is not None:
                                loop["catchup_remaining"], loop["catchup_step"] = n - i, step
                                break
                        state, acc = train_step(state, buffer, acc, sched, batch_size=cfg.batch_size)
                t1 = time.time()
                obs, reward, done = env.step(action)
                t2 = time.time()
                buffer = replay.add(buffer, action, reward, obs[..., -3:])
                t_learn += t1 - t0
                t_env += t2 - t1
                totals["agent_steps"] += 1
                ep_return += reward
                ep_steps += 1
                loop["agent_step"] = step + 1
                if bar is not None:
                    bar.update(ar)
                if stop.signal is not None and not done:  # at an episode's end: log the episode first (below)
                    loop["wall_time"] = time.time() - wall0
                    checkpoint(mid_episode=True)
                    say(f"[run] checkpoint written at agent step {loop['agent_step']:,}; resume with "
                        f"--resume {run_dir}")
                    return run_dir
                if not done:
                    continue
                # ------------------------------ episode end ------------------------------------------
                env_step = loop["agent_step"] * ar
                loop["wall_time"] = time.time() - wall0
                m = jax.device_get(acc)
                n_up = int(m.pop("n_updates"))
                means = {k: float(v) / n_up for k, v in m.items()} if n_up else {}
                bad = {k: v for k, v in means.items() if not np.isfinite(v)}
                dt = time.time() - t_start_episode
                row = {"env_step": env_step, "agent_step": loop["agent_step"], "episode": loop["episode"],
                       "episode_return": ep_return, "fps": ep_steps * ar / max(dt, 1e-9),
                       "env_ms": 1e3 * t_env / ep_steps, "learner_ms": 1e3 * t_learn / ep_steps,
                       "n_updates": n_up, "wall_time": loop["wall_time"], **means}
                train_csv.write(row)
                totals["env_s"] += t_env
                totals["learner_wait_s"] += t_learn
                if n_up == ep_steps:  # a steady-state episode: one update per agent step, no catch-up
                    totals["steady_fps"].append(row["fps"])
                    totals["steady_env_ms"].append(row["env_ms"])
                    totals["steady_learner_ms"].append(row["learner_ms"])
                tb.scalars("train", {k: row[k] for k in ("episode_return", "fps", "env_ms", "learner_ms")} | means,
                           env_step)
                if bad:
                    report = {"env_step": env_step, "agent_step": loop["agent_step"], "non_finite": list(bad),
                              "metrics": {k: str(v) for k, v in means.items()},
                              "last_checkpoint": ckpt.latest_step()}
                    (run_dir / "divergence.json").write_text(json.dumps(report, indent=2))
                    raise DivergenceError(
                        f"non-finite learner metrics {sorted(bad)} in the episode ending at env step {env_step:,}; "
                        f"stopped without saving this state. Report: {run_dir / 'divergence.json'}; last good "
                        f"checkpoint: agent step {ckpt.latest_step()}")
                if bar is not None:
                    last = loop["last_eval_return"]
                    bar.set_postfix(ret=f"{ep_return:.0f}", eval="-" if last is None else f"{last:.0f}",
                                    fps=f"{row['fps']:.0f}")
                loop["episode"] += 1
                acc = zero_acc(names)
                t_env = t_learn = 0.0
                ep_return, ep_steps = 0.0, 0
                if env_step >= loop["next_eval"]:
                    te = time.time()
                    run_eval()
                    totals["eval_s"] += time.time() - te
                    loop["next_eval"] = (env_step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else NEVER
                if env_step >= loop["next_checkpoint"]:
                    tc = time.time()
                    checkpoint()
                    totals["checkpoint_s"] += time.time() - tc
                    loop["next_checkpoint"] = (env_step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
                if stop.signal is not None and loop["agent_step"] < total_agent_steps:
                    checkpoint()
                    say(f"[run] checkpoint written at agent step {loop['agent_step']:,}; resume with "
                        f"--resume {run_dir}")
                    return run_dir
                if stop_after is not None and env_step >= stop_after and loop["agent_step"] < total_agent_steps:
                    checkpoint()
                    say(f"[run] stopped after {env_step:,} env steps (--stop-after); resume with --resume {run_dir}")
                    return run_dir
                t_start_episode = time.time()
                obs = env.reset()
                buffer = replay.start_episode(buffer, obs[..., -3:])
            # ------------------------------ end of run ---------------------------------------------------
            if eval_csv_last_step(run_dir) != loop["agent_step"] * ar:
                run_eval()
            loop["wall_time"] = time.time() - wall0
            checkpoint(mid_episode=False)
            write_timing(run_dir, cfg, ar, totals, time.time() - session_start)
    finally:
        if bar is not None:
            bar.close()
        tb.close()
        ckpt.close()
        for e in [env, *eval_envs]:
            e.close()
    say(f"[run] done: {loop['agent_step'] * ar:,} env steps in {loop['wall_time']:.0f} s; "
        f"final eval return {loop['last_eval_return']:.1f}; run dir {run_dir}")  # noqa: E501
    return run_dir


def split_checkpoint_path(source) -> tuple[Path, int | None]:
    """A run directory -> (it, None: its latest checkpoint); <run>/checkpoints/<step> -> (run, step)."""
    path = Path(source)
    if path.parent.name == "checkpoints" and path.name.isdigit():
        return path.parent.parent, int(path.name)
    return path, None


def load_conv_trunk(state, source) -> "learner.TrainState":
    """Copy the conv trunk of another run's checkpoint (run dir or <run>/checkpoints/<step>) into `state`'s
    online and target encoders (transfer, SPEC §6)."""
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


def write_timing(run_dir, cfg, ar, totals, wall_s):
    """timing.json: where this session's wall time went, and the steady-state frame rate."""
    med = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    out = {
        "device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "task": cfg.task,
        "action_repeat": ar, "batch_size": cfg.batch_size, "agent_steps": totals["agent_steps"],
        "env_steps": totals["agent_steps"] * ar, "wall_s": wall_s,
        "env_s": totals["env_s"], "learner_wait_s": totals["learner_wait_s"], "eval_s": totals["eval_s"],
        "checkpoint_s": totals["checkpoint_s"],
        "env_frames_per_s_overall": totals["agent_steps"] * ar / max(wall_s, 1e-9),
        "steady_state": {"episodes": len(totals["steady_fps"]), "env_frames_per_s": med(totals["steady_fps"]),
                         "env_ms_per_agent_step": med(totals["steady_env_ms"]),
                         "learner_wait_ms_per_agent_step": med(totals["steady_learner_ms"])},
        "notes": "env_s: host time in env.step (render + physics); learner_wait_s: host time in act + update "
                 "dispatch, i.e. waiting for the device (the update overlaps env.step); medians over episodes "
                 "with exactly one update per agent step.",
    }
    (Path(run_dir) / "timing.json").write_text(json.dumps(out, indent=2))


def eval_csv_last_step(run_dir) -> int | None:
    from ambs_jax.logging import read_csv

    cols = read_csv(Path(run_dir) / "eval.csv")
    return int(cols["env_step"][-1]) if cols else None
