"""How fast can α fall? Adam on log α, gradient of one sign throughout, against the α our runs logged.

With the policy's entropy above its target (-|A|) the α loss's gradient with respect to log α, α·(H - target), stays
positive, so every Adam step is close to its largest, lr, whatever the gradient's size. The actor (and α) update
every 2nd agent step, and all 1,000 catch-up updates at agent step 1,000 update it (docs/SPEC.md §4). This replays that
schedule with optax's own Adam (β1 and β2 from the run's config, ε optax's default, as the learner's) on a gradient taken from the logged entropy, and
prints the simulated α beside the logged one at every 10K env steps. If they agree, α's path was set by the
learning rate alone, and the step at which α reaches a given value can be read off without a run.

usage: PYTHONPATH=. python results/scripts/analysis/alpha_schedule.py RUN_DIR [RUN_DIR ...] [--reach 0.01]
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ambs_jax.logging import read_csv


ACTION_DIM = {"cartpole_swingup": 1, "finger_spin": 2, "cheetah_run": 6, "walker_walk": 6, "reacher_easy": 2,
              "ball_in_cup_catch": 2}


def simulate(cfg: dict, entropy: float, agent_steps: int):
    """α after each agent step, our schedule: catch-up at the first learning step, then every actor_every-th."""
    lr, b1 = float(cfg["alpha_lr"]), float(cfg["alpha_beta1"])
    opt = optax.adam(lr, b1=b1, b2=float(cfg["adam_beta2"]))
    log_a = jnp.log(jnp.float32(cfg["init_temperature"]))
    st = opt.init(log_a)
    target = -float(cfg["action_dim"])
    learn_from = int(cfg["seed_steps"])  # agent steps (one world per seed), as the released init_steps
    catchup = int(cfg["seed_steps"] if cfg.get("catchup_updates") is None else cfg["catchup_updates"])
    every = int(cfg.get("actor_update_every", 2))

    @jax.jit
    def step(log_a, st):
        g = jnp.exp(log_a) * (entropy - target)
        u, st = opt.update(g, st, log_a)
        return optax.apply_updates(log_a, u), st

    out = {}
    for t in range(agent_steps + 1):
        if t == learn_from:
            for _ in range(catchup):
                log_a, st = step(log_a, st)
        elif t > learn_from and t % every == 0:
            log_a, st = step(log_a, st)
        out[t] = float(jnp.exp(log_a))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--reach", type=float, default=0.01, help="report the env step at which α would reach this")
    a = p.parse_args(argv)
    for run in a.runs:
        seed_dir = sorted(run.glob("seed*"))[0] if list(run.glob("seed*")) else run
        run_cfg = json.loads((seed_dir / "config.json").read_text())["run"]
        cols = read_csv(seed_dir / "train.csv")
        # env steps per agent step: the action repeat (one world per seed, as every run this reads)
        repeat = int(cols["env_step"][0]) // int(cols["agent_step"][0])
        keep = np.isfinite(cols["alpha"])
        logged = [(int(t), float(al), float(h))
                  for t, al, h in zip(cols["agent_step"][keep], cols["alpha"][keep], cols["entropy"][keep])]
        entropy = sum(h for _, _, h in logged[:5]) / min(5, len(logged))
        cfg = {**run_cfg["learner"], "action_dim": ACTION_DIM[run_cfg["task"]], "seed_steps": run_cfg["seed_steps"],
               "catchup_updates": run_cfg["catchup_updates"]}
        sim = simulate(cfg, entropy, logged[-1][0])
        print(f"== {run}  (alpha_lr {cfg['alpha_lr']}, init {cfg['init_temperature']}, entropy {entropy:.2f} "
              f"from the first logged episodes, action repeat {repeat})")
        shown = set()
        for t, alpha, h in logged:  # the first logged episode at or past each 10K env steps
            mark = t * repeat // 10000
            if mark not in shown and mark > 0:
                shown.add(mark)
                print(f"  {t * repeat / 1000:>5.1f}K env steps: logged α {alpha:.4f}  simulated {sim[t]:.4f}  "
                      f"(ratio {alpha / sim[t]:.3f}; logged entropy {h:.2f})")
        below = [t for t, alpha, _ in logged if alpha <= a.reach]
        if below:
            print(f"  logged α reached {a.reach} at {below[0] * repeat / 1000:.1f}K env steps")
            continue
        # past the run: each further α update multiplies α by at most about exp(-lr)
        lr = float(cfg["alpha_lr"])
        t_last = logged[-1][0]
        n_more = math.log(sim[t_last] / a.reach) / lr
        every = int(cfg.get("actor_update_every", 2))
        print(f"  α = {a.reach} at the earliest ~{(t_last + n_more * every) * repeat / 1000:.0f}K env steps "
              f"({n_more:.0f} more α updates of at most ~lr each past {t_last * repeat / 1000:.1f}K)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
