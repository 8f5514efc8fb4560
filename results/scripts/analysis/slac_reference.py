"""SLAC's published learning curves, from the authors' own result files, as the reference issue 78 compares with.

The SLAC authors released every evaluation of their DeepMind Control runs (NeurIPS 2020 / arXiv 1907.00953v4) as
CSV files in github.com/alexlee-gk/slac, `data/slac/dm_control_<task>_slac.csv`: 10 trials for each of five decoder
variances (0.004, 0.01, 0.04, 0.1, 0.4), an evaluation every 10,000 env steps to 2M. Their plotting notebook
(`data/dm_control_plot.ipynb`) shows per task the decoder variance whose mean return over the rows below 500K env
steps is highest; this script applies that rule, keeps that variance's 10 trials up to MAX_STEPS and writes
results/reference/slac_released.json (sample std, ddof 1, as the notebook's seaborn "sd" band). Only numbers are
taken from those files.

Reading of the files' x axis: each trial's rows count 10 episodes every 10,000 env steps from 0, so either the axis
leaves out the random-action steps (10,000 agent steps in the released `train_eval` defaults, 40 cheetah_run
episodes) and counts the policy's own steps, or those runs had a random phase of at most 10 episodes; this
project's env steps count its seed phase. The files' `OriginalEnvironmentSteps` column is not one the released
`train_eval` writes, so neither that nor whether their first row comes before or after the model's pre-training is
on record (docs/SLAC.md weighs both readings). Besides the picked variance's curve, every variance's 100K mean and std are kept ("100k_by_decoder_var").

    git clone https://github.com/alexlee-gk/slac /tmp/slac
    python results/scripts/analysis/slac_reference.py /tmp/slac/data/slac --commit "$(git -C /tmp/slac rev-parse HEAD)"
"""
from __future__ import annotations

import argparse
import csv
import json
import statistics
from collections import defaultdict
from pathlib import Path

RES = Path(__file__).resolve().parents[2]
TASKS = ("cartpole_swingup", "cheetah_run", "walker_walk", "finger_spin", "reacher_easy", "ball_in_cup_catch")
CURVE_TASKS = ("cartpole_swingup", "cheetah_run")  # issue 78's: their whole curve to MAX_STEPS is kept
MAX_STEPS = 500_000
TRIALS = 10


def read_runs(path: Path) -> tuple[float, dict[str, dict[int, dict[int, float]]]]:
    """(action repeat, {decoder variance: {trial: {env step: return}}}) from one task's file."""
    runs: dict[str, dict[int, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
    repeats = set()
    with path.open() as f:
        for row in csv.DictReader(f):
            repeats.add(float(row["action_repeat"]))
            step = int(float(row["OriginalEnvironmentSteps"]))
            runs[row["decoder_var"]][int(row["trial_id"])][step] = float(row["AverageReturnEvalPolicy"])
    if len(repeats) != 1:
        raise SystemExit(f"{path}: several action repeats {sorted(repeats)}; expected one per task")
    for var, trials in runs.items():
        if len(trials) != TRIALS:
            raise SystemExit(f"{path}: decoder variance {var} has {len(trials)} trials, expected {TRIALS}")
    return repeats.pop(), runs


def best_variance(runs: dict[str, dict[int, dict[int, float]]]) -> tuple[str, dict[str, float]]:
    """The notebook's rule: the variance with the highest mean return over all rows below 500K env steps."""
    means = {var: statistics.fmean(r for t in trials.values() for s, r in t.items() if s < 500_000)
             for var, trials in runs.items()}
    return max(means, key=means.get), means


def at(trials: dict[int, dict[int, float]], step: int) -> dict:
    vals = [trials[k][step] for k in sorted(trials)]
    return {"mean": round(statistics.fmean(vals), 1), "std": round(statistics.stdev(vals), 1),
            "trials": [round(v, 1) for v in vals]}


def summarize(data: Path) -> dict:
    out = {}
    for task in TASKS:
        repeat, runs = read_runs(data / f"dm_control_{task}_slac.csv")
        var, means = best_variance(runs)
        trials = runs[var]
        by_var = {k: round(means[k], 1) for k in sorted(means, key=float)}
        t = {"action_repeat": repeat, "decoder_var": float(var), "mean_below_500k_by_decoder_var": by_var,
             "100k": at(trials, 100_000), "500k": at(trials, 500_000),
             "100k_by_decoder_var": {k: {x: at(runs[k], 100_000)[x] for x in ("mean", "std")}
                                     for k in sorted(runs, key=float)}}
        if task in CURVE_TASKS:
            steps = sorted(s for s in set.intersection(*(set(x) for x in trials.values())) if s <= MAX_STEPS)
            t["curve"] = {"steps": steps, "returns": [[round(trials[k][s], 1) for k in sorted(trials)] for s in steps]}
        out[task] = t
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="the SLAC repository's data/slac folder (its dm_control_*_slac.csv)")
    ap.add_argument("--commit", default="", help="the SLAC repository's commit the files were read at")
    ap.add_argument("--out", type=Path, default=RES / "reference" / "slac_released.json")
    args = ap.parse_args()
    missing = [t for t in TASKS if not (args.data / f"dm_control_{t}_slac.csv").exists()]
    if missing:
        raise SystemExit(f"{args.data}: no dm_control_{missing[0]}_slac.csv; pass the SLAC repository's data/slac "
                         "folder")
    tasks = summarize(args.data)
    doc = {"source": "github.com/alexlee-gk/slac, data/slac/dm_control_<task>_slac.csv (NeurIPS 2020 / arXiv v4 runs)",
           "commit": args.commit, "rule": "per task the decoder variance with the highest mean return over the rows "
           "below 500K env steps (the authors' data/dm_control_plot.ipynb); sample std (ddof 1) over its 10 trials",
           "x_axis": "10 episodes every 10,000 env steps from 0: either the policy's own collection (the random-action "
           "steps not counted) or all env steps with a random phase of at most 10 episodes, which is not on record; "
           "whether the first row precedes the model's pre-training is not on record either",
           "command": "python results/scripts/analysis/slac_reference.py SLAC/data/slac --commit COMMIT",
           "tasks": tasks}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    for task, t in tasks.items():
        a, b = t["100k"], t["500k"]
        print(f"{task:18s} repeat {t['action_repeat']:.0f} var {t['decoder_var']:<5} 100K {a['mean']:6.1f} ± "
              f"{a['std']:5.1f}   500K {b['mean']:6.1f} ± {b['std']:5.1f}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
