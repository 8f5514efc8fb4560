"""Run directories: their names and creation, the config.json a run is resumed from and the checks a resume
makes against it, timing.json, and reading another run's checkpoint (the conv trunk a transfer starts from).

A run directory holds config.json (the RunConfig, the ambs_jax version, the replay capacity), train.csv,
eval.csv, tb/, checkpoints/, videos/ and timing.json; several seeds share a group directory, one `seed<k>`
run directory each.
"""
from __future__ import annotations

import dataclasses
import json
import sys
from datetime import datetime
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ambs_jax
from ambs_jax import learner
from ambs_jax.checkpoint import Checkpointer
from ambs_jax.config import RunConfig, config_diff, run_config_from_dict, to_dict


class ResumeError(ValueError):
    pass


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
                remove_empty_dirs(m, stop_at=Path(cfgs[0].log_dir))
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


def remove_empty_dirs(d: Path, stop_at: Path) -> None:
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


def resume_configs(cfg: RunConfig, dirs: list[Path]) -> list[RunConfig]:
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


def resumed_replay_capacity(dirs) -> int | None:
    """The replay capacity the resumed runs were made with (config.json; None: not recorded), which the
    resumed session keeps; refused if the seeds' differ."""
    caps = {json.loads((Path(d) / "config.json").read_text()).get("replay_capacity") for d in dirs}
    if len(caps) > 1:
        raise ResumeError(f"the resumed runs have different replay capacities {sorted(caps)}")
    return caps.pop()


def write_run_config(run_dir, cfg: RunConfig, replay_capacity: int) -> None:
    """config.json: what `load_run_config` and a resume read back."""
    (Path(run_dir) / "config.json").write_text(json.dumps(
        {"ambs_jax_version": ambs_jax.__version__, "replay_capacity": replay_capacity, "run": to_dict(cfg)}, indent=2))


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



@dataclasses.dataclass
class Timings:
    """Where a session's host time went (seconds), for timing.json: stepping the envs, waiting on act + update
    dispatch, evaluating, checkpointing; and per steady-state episode (one update per agent step, no catch-up)
    its frame rate and per-agent-step env and learner milliseconds."""
    env_s: float = 0.0
    learner_wait_s: float = 0.0
    eval_s: float = 0.0
    checkpoint_s: float = 0.0
    agent_steps: int = 0
    steady_fps: list = dataclasses.field(default_factory=list)
    steady_env_ms: list = dataclasses.field(default_factory=list)
    steady_learner_ms: list = dataclasses.field(default_factory=list)


def write_timing(run_dir, cfg, ar, totals: Timings, wall_s, n_seeds: int = 1, env_report: dict | None = None):
    """timing.json: where this session's wall time went, and the steady-state frame rate; written at the end of
    the run and at an early stop (a signal, --stop-after), so a chunked run reports each chunk. `env_report`:
    what the env pool says about this seed's session (the mjx pool: its physics and Warp's overflows)."""
    med = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    spa = ar * cfg.worlds_per_seed  # env steps per agent step
    out = {
        "device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "task": cfg.task,
        "action_repeat": ar, "worlds_per_seed": cfg.worlds_per_seed,
        "updates_per_agent_step": cfg.updates_per_step or cfg.worlds_per_seed, "batch_size": cfg.batch_size,
        "agent_steps": totals.agent_steps, "env_steps": totals.agent_steps * spa, "wall_s": wall_s,
        "env_s": totals.env_s, "learner_wait_s": totals.learner_wait_s, "eval_s": totals.eval_s,
        "checkpoint_s": totals.checkpoint_s,
        "n_seeds": n_seeds,
        "env_frames_per_s_overall": totals.agent_steps * spa / max(wall_s, 1e-9),
        "env_frames_per_s_overall_all_seeds": n_seeds * totals.agent_steps * spa / max(wall_s, 1e-9),
        "steady_state": {"episodes": len(totals.steady_fps), "env_frames_per_s": med(totals.steady_fps),
                         "env_frames_per_s_all_seeds": None if not totals.steady_fps
                         else n_seeds * med(totals.steady_fps),
                         "env_ms_per_agent_step": med(totals.steady_env_ms),
                         "learner_wait_ms_per_agent_step": med(totals.steady_learner_ms)},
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
    """The env step of eval.csv's last row (None: no evaluation yet)."""
    from ambs_jax.logging import read_csv

    cols = read_csv(Path(run_dir) / "eval.csv")
    return int(cols["env_step"][-1]) if cols else None
