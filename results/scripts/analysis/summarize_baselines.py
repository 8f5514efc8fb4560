"""Issue 78's learning checks (cut by the GPU budget): SLAC and DrQ + PSEs, 3 seeds each, against this project's
own runs of the same task and settings and DrQ's published 100K figures. One record per session's runs:
session 66 (H100; both tasks, both agents, no SLAC pre-training) -> results/learning/baselines_slac_pses.{png,json};
session 68 (H200; cartpole_swingup, SLAC with 20,000 model pre-training updates) ->
results/learning/baselines_slac_pses_s68.{png,json}; session 70 (H200; cartpole_swingup, DrQ + PSEs alone, to 100K)
-> results/learning/baselines_pses_s70.{png,json}; session 75 (H100; SLAC alone with 5,000 model pre-training
updates, to 100K: cartpole_swingup 3 seeds, cheetah_run 1 seed) -> results/learning/baselines_slac_s75.{png,json};
session 76 (H100; cheetah_run, DrQ + PSEs alone, 3 seeds to 100K) -> results/learning/baselines_pses_s76.{png,json};
session 76 (H100; cartpole_swingup, SLAC with 20,000 model pre-training updates, 1 seed to 100K) ->
results/learning/baselines_slac_s76.{png,json}; session 78 (H200; SLAC on cartpole_swingup at action repeat 4, 1 seed,
and DrQ + PSEs in the authors' form on cheetah_run, 3 seeds, at once) -> results/learning/baselines_s78.{png,json}; session 80 (H100; SLAC seeds 1-2 of
session 78's cartpole_swingup and session 75's cheetah_run configurations, seed 0 merged from those runs) ->
results/learning/baselines_slac_s80.{png,json}; session 82 (H200; cheetah_run, SLAC with the SLAC authors' whole
protocol: 10,000 random-action agent steps, 100,000 model pre-training updates, to 140K env steps, 1 seed) ->
results/learning/baselines_slac_s82.{png,json}.
A record's "merge" adds an earlier run's seeds of the same configuration to a run's (its JSON says which);
"run_dirs" names a run's folder where it is not <task>-<agent> (gpu_baselines.sh's chains with a first seed:
<task>-<agent>-seed<N>); "seed_phase" puts a SLAC curve on the SLAC authors' x axis. Each JSON
names the card, date, the device checkout's commit and the command. Every SLAC panel also draws the SLAC authors'
own runs to 100K (results/reference/slac_released.json, from slac_reference.py).

    python results/scripts/analysis/summarize_baselines.py
"""
from __future__ import annotations

import functools
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ambs_jax.logging import read_csv  # noqa: E402

RES = Path(__file__).resolve().parents[2]
SESSIONS = {
    "baselines_slac_pses": dict(
        raw=RES / "raw" / "h100_20261223_s66_baselines", card="NVIDIA H100 80GB HBM3", date="2026-12-23",
        commit="6b4ba42 (the working tree of 5910587)",
        tasks=("cartpole_swingup", "cheetah_run"), slac="SLAC (batch 256)",
        command="bash results/scripts/gpu/gpu_baselines.sh start 100000 3 30000 530, then gpu_baselines.sh wait 415 "
                "(cut: the session's device budget)"),
    "baselines_slac_pses_s68": dict(
        raw=RES / "raw" / "h200_20261224_s68_baselines", card="NVIDIA H200", date="2026-12-24",
        commit="106afec (its working tree plus scripts/gpu/gpu_conv_impl.sh)",
        tasks=("cartpole_swingup",), slac="SLAC (batch 256, 20K pre-training updates)",
        command='SLAC_EXTRA="--catchup-updates 20000 --slac-pretrain-updates 20000" bash '
                "results/scripts/gpu/gpu_baselines.sh start 100000 3 30000 260 cartpole_swingup, then "
                "gpu_baselines.sh wait 515, gpu_baselines.sh stop (cut: the session's device budget)"),
    "baselines_pses_s70": dict(
        raw=RES / "raw" / "h200_20261224_s70_baselines", card="NVIDIA H200", date="2026-12-24",
        commit="5db6789 (the tests of 4478ed2, no library change)",
        tasks=("cartpole_swingup",), agents=("drq_pses",), cut=False, slac=None,
        command="BASELINES=drq_pses bash results/scripts/gpu/gpu_baselines.sh start 100000 3 30000 520 "
                "cartpole_swingup, then gpu_baselines.sh wait 230, gpu_baselines.sh stop (all runs had ended)"),
    "baselines_slac_s75": dict(
        raw=RES / "raw" / "h100_20261224_s75_slac", card="NVIDIA H100 80GB HBM3", date="2026-12-24",
        commit="10a43a3",
        tasks=("cartpole_swingup", "cheetah_run"), agents=("slac",), cut=False,
        slac="SLAC (batch 256, 5K pre-training updates)",
        command='SLAC_EXTRA="--catchup-updates 5000 --slac-pretrain-updates 5000" BASELINES=slac bash '
                "results/scripts/gpu/gpu_baselines.sh start 100000 3 30000 520 cartpole_swingup, then "
                "gpu_baselines.sh wait 240; the same with SEEDS 1 and cheetah_run (wait 540), then wait 110 "
                "(all runs ended)"),
    "baselines_pses_s76": dict(
        raw=RES / "raw" / "h100_20261225_s76_pses", card="NVIDIA H100 80GB HBM3", date="2026-12-25",
        commit="516f146",
        tasks=("cheetah_run",), agents=("drq_pses",), cut=False, slac=None,
        command="BASELINES=drq_pses bash results/scripts/gpu/gpu_baselines.sh start 100000 3 30000 540 "
                "cheetah_run, then gpu_baselines.sh wait 560 (all runs ended)"),
    "baselines_slac_s76": dict(
        raw=RES / "raw" / "h100_20261225_s76_slac", card="NVIDIA H100 80GB HBM3", date="2026-12-25",
        commit="516f146",
        tasks=("cartpole_swingup",), agents=("slac",), cut=False,
        slac="SLAC (batch 256, 20K pre-training updates)",
        command='DIAG_ROOT=/tmp/slac20k SLAC_EXTRA="--catchup-updates 20000 --slac-pretrain-updates 20000" '
                "BASELINES=slac bash results/scripts/gpu/gpu_baselines.sh start 100000 1 30000 555 "
                "cartpole_swingup, then gpu_baselines.sh wait 105 (the run ended)"),
    "baselines_s78": dict(
        raw=RES / "raw" / "h200_20261225_s78_baselines", card="NVIDIA H200", date="2026-12-25",
        commit="e91bdf1",
        tasks=("cartpole_swingup", "cheetah_run"), cut=False,
        task_agents={"cartpole_swingup": ("slac",), "cheetah_run": ("drq_pses",)},
        slac="SLAC (batch 256, 20K pre-training updates, action repeat 4)",
        pses="DrQ + PSEs (actor form, the authors')",
        also={"cheetah_run": ("DrQ + PSEs, critic form (3 seeds, session 76)",
                              RES / "raw" / "h100_20261225_s76_pses" / "cheetah_run-drq_pses")},
        command='PAIRS="drq_pses:cheetah_run:3 slac:cartpole_swingup:1" SLAC_EXTRA="--catchup-updates 20000 '
                '--slac-pretrain-updates 20000 --action-repeat 4" bash results/scripts/gpu/gpu_baselines.sh start '
                "100000 3 30000 530, then gpu_baselines.sh wait 570, wait 530 (all runs ended)"),
    "baselines_slac_s80": dict(
        raw=RES / "raw" / "h100_20261225_s80_baselines", date="2026-12-25",
        card="NVIDIA H100 80GB HBM3; cartpole_swingup's seed 0 NVIDIA H200 (session 78)",
        commit="c6c8fd8 (the decoder's strided kernel gradients, 4676f85: the same maths as the earlier seeds')",
        tasks=("cartpole_swingup", "cheetah_run"), agents=("slac",), cut=False,
        task_slac={"cartpole_swingup": "SLAC (batch 256, 20K pre-training updates, action repeat 4)",
                   "cheetah_run": "SLAC (batch 256, 5K pre-training updates)"},
        slac="SLAC (batch 256)",
        merge={"cartpole_swingup": {"slac": [RES / "raw" / "h200_20261225_s78_baselines" / "cartpole_swingup-slac"]},
               "cheetah_run": {"slac": [RES / "raw" / "h100_20261224_s75_slac" / "cheetah_run-slac"]}},
        command='PAIRS="slac:cartpole_swingup:2" SLAC_EXTRA="--seed 1 --catchup-updates 20000 '
                '--slac-pretrain-updates 20000 --action-repeat 4" bash results/scripts/gpu/gpu_baselines.sh start '
                '100000 2 30000 0; PAIRS="slac:cheetah_run:2" SLAC_EXTRA="--seed 1 --catchup-updates 5000 '
                '--slac-pretrain-updates 5000" bash results/scripts/gpu/gpu_baselines.sh start 100000 2 30000 540, '
                "then gpu_baselines.sh wait 560, wait 280 (all runs ended); seeds 1-2, seed 0 merged from the "
                "earlier run of each configuration"),
    "baselines_slac_s82": dict(
        raw=RES / "raw" / "h200_20261225_s82_baselines", card="NVIDIA H200", date="2026-12-25", commit="b40ee3e",
        tasks=("cheetah_run",), agents=("slac",), cut=False,
        run_dirs={"cheetah_run": {"slac": "cheetah_run-slac-seed0"}},
        slac="SLAC (batch 256, the authors' protocol: 10K random agent steps, 100K pre-training updates)",
        command='PAIRS="slac:cheetah_run:1:0" SLAC_EXTRA="--seed-steps 10000 --catchup-updates 100000 '
                '--slac-pretrain-updates 100000" bash results/scripts/gpu/gpu_baselines.sh start 140000 1 30000 530, '
                "then gpu_baselines.sh wait 540, wait 420 (the run ended)"),
}
AGENTS = ("slac", "drq_pses")  # a session's default (a record's "task_agents" names them per task)
# drq: DrQ run alongside, the same-settings reference; slac_authors_order: SLAC with --slac-update-order released
# (PAIRS only; "slac_released" is the SLAC authors' own runs' key)
KNOWN = AGENTS + ("drq", "slac_authors_order")
SLAC_AGENTS = ("slac", "slac_authors_order")
DRQ_PUBLISHED_100K = {"cartpole_swingup": (759, 92), "cheetah_run": (344, 67)}  # Yarats et al. 2021, Table 1
# SLAC with one update per agent step ("SLACv1"), as reported in CURL's Table 1 (Laskin et al. 2020), 100K env
# steps
SLAC_PUBLISHED_100K = {"cheetah_run": (319, 56)}
# the SLAC authors' own runs (NeurIPS 2020 / arXiv v4 result files; slac_reference.py): 10 trials, their curve
SLAC_RELEASED = RES / "reference" / "slac_released.json"
# the random-action agent steps before the authors' training (their train_eval's initial_collect_steps default);
# whether their files' x axis counts them is not on record (docs/SLAC.md), so the figures draw both readings
RANDOM_AGENT_STEPS = 10_000
# this project's earlier runs, same settings (the AMBS paper's optimiser, batch 128), for the same env steps
REFERENCES = {
    "cartpole_swingup": ("AMBS (3 seeds, session 15)", RES / "learning" / "cartpole_swingup_ambs_f32_3seeds_100k"),
    "cheetah_run": ("DrQ (2 seeds, session 63)", RES / "raw" / "h100_20261222_s63_diag" / "drq"),
}


def eval_curve(run: Path) -> dict[int, float]:
    cols = read_csv(run / "eval.csv")
    return {int(t): float(r) for t, r in zip(cols["env_step"], cols["eval_return_mean"])}


def seeds_curve(run: Path, *more: Path) -> dict:
    """env step -> the seeds' returns, at the steps every seed reached (a one-seed run has no seed* folders); `more`
    are earlier runs of the same configuration whose seeds join this run's (a record's "merge")."""
    dirs = [d for r in (*more, run) for d in (sorted(r.glob("seed*")) or [r])]
    curves = [eval_curve(s) for s in dirs if (s / "eval.csv").exists()]
    steps = sorted(set.intersection(*(set(c) for c in curves)))
    return {"steps": steps, "returns": [[c[t] for c in curves] for t in steps], "n_seeds": len(curves)}


def on_authors_axis(curve: dict, seed_phase: int) -> dict:
    """A SLAC curve on the SLAC authors' x axis, which starts after the random-action seed phase (`seed_phase` env
    steps, e.g. --seed-steps 10000 at action repeat 4: 40,000): its steps less that, those before it dropped."""
    keep = [i for i, t in enumerate(curve["steps"]) if t >= seed_phase]
    return {**curve, "steps": [curve["steps"][i] - seed_phase for i in keep],
            "returns": [curve["returns"][i] for i in keep], "seed_phase_env_steps": seed_phase,
            "x_axis": "env steps after the seed phase (the SLAC authors' axis)"}


@functools.cache
def _released_tasks() -> dict:
    return json.loads(SLAC_RELEASED.read_text())["tasks"]


def slac_released(task: str, upto: int = 100_000) -> dict:
    """The SLAC authors' runs of `task` (slac_released.json), their curve cut at `upto` env steps (the runs' last
    step, at least 100K; the file has 500K), and what they read at 100K of all env steps if their x axis leaves out
    their random-action phase (RANDOM_AGENT_STEPS at their action repeat): their row at 100K less that phase."""
    published = _released_tasks()[task]
    n = sum(step <= upto for step in published["curve"]["steps"])
    shift = int(RANDOM_AGENT_STEPS * published["action_repeat"])
    steps, returns = published["curve"]["steps"], published["curve"]["returns"]
    at = np.array(returns[steps.index(100_000 - shift)])
    return {"source": str(SLAC_RELEASED.relative_to(RES.parent)),
            **{k: published[k] for k in ("action_repeat", "decoder_var", "100k", "100k_by_decoder_var")},
            "curve": {k: v[:n] for k, v in published["curve"].items()},
            "if_x_leaves_out_random_phase": {
                "random_phase_env_steps": shift, "their_row": 100_000 - shift,
                "at_100k_env_steps_in_all": {"mean": round(float(at.mean()), 1),
                                             "std": round(float(at.std(ddof=1)), 1)}}}


def summarize(rec: dict) -> dict:
    raw = rec["raw"]
    named = {a for v in rec.get("task_agents", {}).values() for a in v}  # a PAIRS session's agents, if any
    out = {"raw": str(raw.relative_to(RES.parent)), "card": rec["card"], "date": rec["date"],
           "commit": rec["commit"], "command": rec["command"], "slac_label": rec["slac"],
           "pses_label": rec.get("pses", "DrQ + PSEs (critic form)"),
           "agents": list(rec.get("agents", sorted(named, key=KNOWN.index) or AGENTS)), "cut": rec.get("cut", True),
           "tasks": {}}
    for task in rec["tasks"]:
        agents = rec.get("task_agents", {}).get(task, out["agents"])  # a PAIRS session: each task its own agents
        t = {}
        for agent in agents:
            more = rec.get("merge", {}).get(task, {}).get(agent, ())
            run = rec.get("run_dirs", {}).get(task, {}).get(agent, f"{task}-{agent}")  # a seed-named chain's
            c = seeds_curve(raw / run, *more)
            if more:
                c["merged_from"] = [str(m.relative_to(RES.parent)) for m in more]
            if agent in SLAC_AGENTS and task in rec.get("seed_phase", {}):
                c = on_authors_axis(c, rec["seed_phase"][task])
            last = c["returns"][-1]
            t[agent] = {**c, "last_step": c["steps"][-1], "last_mean": float(np.mean(last)),
                        "last_std": float(np.std(last))}
            if c["steps"][-1] > 100_000 and 100_000 in c["steps"]:  # a longer run: its 100K too
                at = c["returns"][c["steps"].index(100_000)]
                t[agent]["at_100k"] = {"mean": float(np.mean(at)), "std": float(np.std(at))}
        if "drq_pses" in agents:  # the policy its pairs came from
            t["drq_policy"] = eval_curve(raw / f"{task}-drq_policy")
        if task in rec.get("also", {}):  # an earlier run of the same task to compare with
            label, run = rec["also"][task]
            t["also"] = {"label": label, **seeds_curve(run)}
        if "drq" in agents:  # DrQ run alongside (gpu_baselines.sh's drq chain): the reference
            n = t["drq"]["n_seeds"]
            t["reference"] = {"label": f"DrQ ({n} seed{'s' if n != 1 else ''}, same settings and session)",
                              **{k: t["drq"][k] for k in ("steps", "returns", "n_seeds")}}
        else:
            label, ref = REFERENCES[task]
            t["reference"] = {"label": label, **seeds_curve(ref)}
        t["drq_published_100k"] = DRQ_PUBLISHED_100K[task]
        has_slac = any(a in SLAC_AGENTS for a in agents)
        if has_slac and task in SLAC_PUBLISHED_100K:
            t["slac_published_100k"] = SLAC_PUBLISHED_100K[task]
        if has_slac:
            upto = max([100_000] + [t[a]["last_step"] for a in SLAC_AGENTS if a in t])
            t["slac_released"] = slac_released(task, upto)
            t["slac_label"] = rec.get("task_slac", {}).get(task, rec["slac"])  # a task's own SLAC settings
        out["tasks"][task] = t
    return out


def plot(s: dict, png: Path) -> None:
    n = len(s["tasks"])
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 5.6), squeeze=False)
    for ax, (task, t) in zip(axes[0], s["tasks"].items()):
        lines = [x for x in (("slac", t.get("slac_label"), "tab:purple"),
                             ("slac_authors_order", f"{t.get('slac_label')}, the authors' update order", "tab:pink"),
                             ("drq_pses", s["pses_label"], "tab:green"))
                 if x[0] in t] + [("reference", t["reference"]["label"], "tab:gray")]
        lines += [("also", t["also"]["label"], "tab:olive")] if "also" in t else []
        for key, label, color in lines:
            c = t[key]
            x, r = np.array(c["steps"]) / 1e3, np.array(c["returns"])
            n = c["n_seeds"]
            seeds = f"{n} seed{'s' if n != 1 else ''}"
            shifted = f", x less its {c['seed_phase_env_steps'] / 1e3:.0f}K-step seed phase" if "x_axis" in c else ""
            ax.plot(x, r.mean(1), color=color,
                    label=f"{label}, {seeds}{shifted}" if key in (*SLAC_AGENTS, "drq_pses") else label)
            ax.fill_between(x, r.mean(1) - r.std(1), r.mean(1) + r.std(1), color=color, alpha=0.2)
        if "drq_policy" in t:
            p = t["drq_policy"]
            ax.plot(np.array(list(p)) / 1e3, list(p.values()), "--", color="tab:green", alpha=0.6,
                    label="DrQ policy for the pairs (1 seed)")
        m, sd = t["drq_published_100k"]
        ax.errorbar([100], [m], yerr=[sd], fmt="o", color="black", capsize=4, label="DrQ published, 100K")
        if "slac_released" in t:
            on_own_axis = all("x_axis" not in t[a] for a in SLAC_AGENTS if a in t)
            released_curve(ax, t["slac_released"], shifted=on_own_axis)
        if "slac_published_100k" in t:
            m, sd = t["slac_published_100k"]
            ax.errorbar([101.5], [m], yerr=[sd], fmt="s", color="tab:purple", capsize=4,
                        label="SLAC published (CURL's Table 1), 100K")
        last = max(c["steps"][-1] for c in (t[k] for k, _, _ in lines)) / 1e3
        ax.set(title=f"{task} (clean background)", xlabel="env steps (K)", ylabel="eval return",
               xlim=(0, max(100, last) + 8))
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14))  # below: the curves stay visible
    cut = ", cut by the GPU budget" if s["cut"] else ""
    fig.suptitle(f"Issue 78 learning checks{cut} ({s['card']}, {s['date']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def released_curve(ax, ref: dict, shifted: bool = True) -> None:
    """The SLAC authors' 10 trials to the runs' last step (at least 100K; mean ± sample std), dotted, at their x as
    written; `shifted` (a curve
    of this project's on its own axis beside it): also dash-dotted at x + their random-action phase, the reading
    in which their x leaves that phase out."""
    r = np.array(ref["curve"]["returns"])  # (steps, 10 trials)
    m, sd = r.mean(1), r.std(1, ddof=1)
    x = np.array(ref["curve"]["steps"]) / 1e3
    ax.plot(x, m, ":", color="tab:purple", label=f"SLAC authors' runs (10 trials, action repeat "
            f"{ref['action_repeat']:.0f}; 100K: {ref['100k']['mean']:.0f} ± {ref['100k']['std']:.0f})")
    ax.fill_between(x, m - sd, m + sd, color="tab:purple", alpha=0.07)
    if shifted:
        alt = ref["if_x_leaves_out_random_phase"]
        k, at = alt["random_phase_env_steps"] / 1e3, alt["at_100k_env_steps_in_all"]
        keep = x + k <= x[-1]  # their curve shifted, to where it is drawn unshifted
        ax.plot(x[keep] + k, m[keep], "-.", color="tab:purple", alpha=0.55, lw=1,
                label=f"the same, x + their {k:.0f}K random-action env steps (if their x leaves them out; "
                      f"100K: {at['mean']:.0f} ± {at['std']:.0f})")
    others = {v: r for v, r in ref["100k_by_decoder_var"].items() if float(v) != ref["decoder_var"]}
    for i, (v, r) in enumerate(others.items()):  # the variances their notebook did not pick, side by side at 100K
        ax.errorbar([103.5 + 0.9 * i], [r["mean"]], yerr=[r["std"]], fmt="x", color="tab:purple", alpha=0.45,
                    capsize=2, label="SLAC authors' runs at their other decoder variances "
                    f"({', '.join(others)}), 100K" if i == 0 else None)


def main() -> None:
    for name, rec in SESSIONS.items():
        write(summarize(rec), RES / "learning" / name)


def write(s: dict, stem: Path) -> None:
    stem.with_suffix(".json").write_text(json.dumps(s, indent=1) + "\n")
    plot(s, stem.with_suffix(".png"))
    for task, t in s["tasks"].items():
        for agent in (name for name in KNOWN if name in t):
            a = t[agent]
            print(f"{task:17s} {agent:9s} {a['last_step']:>6,} env steps: {a['last_mean']:6.1f} ± {a['last_std']:5.1f} "
                  f"({', '.join(f'{v:.1f}' for v in a['returns'][-1])})")
    print(f"wrote {stem}.json / .png")


if __name__ == "__main__":
    main()
