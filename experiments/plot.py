"""Learning curves to PNG: evaluation return vs environment steps, mean ± std over seeds.

    python -m experiments.plot runs/cheetah_run/ambs_official_seed* --out cheetah.png
    python -m experiments.plot runs/cheetah_run/ambs_official_5seeds_20261213-170000 --out cheetah.png
    python -m experiments.plot runs/a* --label AMBS runs/d* --label DrQ --out cmp.png   (one group per --label)
    python -m experiments.plot RUN --metrics c,phi_r_norm,phi_d_norm --out c.png      (training metrics)

Each positional argument is a run directory (holding eval.csv / train.csv) or a multi-seed group directory
(`experiments.run --seeds`: all its seed<k> runs). Runs are grouped: every
--label closes the group of the run directories given before it; with no --label, all runs are one group.
"""
from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

import numpy as np


def _curves(run_dirs, csv_name, column):
    from ambs_jax.logging import read_csv

    out = []
    for d in run_dirs:
        path = Path(d) / csv_name
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist: is {d} a run directory of experiments.run?")
        cols = read_csv(path)
        if not cols or column not in cols:
            raise ValueError(f"{path} has no column {column!r}" + (f" (columns: {sorted(cols)})" if cols else ""))
        x, y = cols["env_step"], cols[column]
        keep = np.isfinite(y)
        out.append((x[keep], y[keep]))
    return out


def mean_std(curves):
    """Mean and std over runs on the env steps all runs reached (linear interpolation)."""
    if len(curves) == 1:
        x, y = curves[0]
        return x, y, np.zeros_like(y)
    end = min(c[0].max() for c in curves)
    x = np.unique(np.concatenate([c[0][c[0] <= end] for c in curves]))
    ys = np.stack([np.interp(x, cx, cy) for cx, cy in curves])
    return x, ys.mean(0), ys.std(0)


def parse_groups(argv_runs_labels):
    groups, current = [], []
    for kind, v in argv_runs_labels:
        if kind == "run":
            current.append(v)
        else:
            if not current:
                raise ValueError(f"--label {v!r} has no run directories before it")
            groups.append((v, current))
            current = []
    if current:
        groups.append((None, current))
    return groups


def parse_reference(text: str) -> tuple[float, str | None]:
    """'759' -> (759.0, None); '759:DrQ 100K' -> (759.0, 'DrQ 100K')."""
    value, _, label = text.partition(":")
    try:
        return float(value), (label or None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected VALUE or VALUE:LABEL, e.g. 759:DrQ") from None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories (a --label after them names the group)")
    p.add_argument("--label", action="append", default=[], help="name of the group of runs given before it")
    p.add_argument("--out", default="curves.png", help="output PNG (default curves.png)")
    p.add_argument("--metrics", default=None,
                   help="comma-separated train.csv columns to plot instead of the evaluation return, e.g. "
                        "c,phi_r_norm,phi_d_norm")
    p.add_argument("--title", default=None)
    p.add_argument("--reference", type=parse_reference, action="append", default=[], metavar="VALUE[:LABEL]",
                   help="a horizontal reference line (e.g. a published score), labelled in the legend when "
                        "LABEL is given ('759:DrQ 100K'); repeatable")
    # keep the order of runs and labels as typed
    ordered = []
    args_list = list(sys.argv[1:] if argv is None else argv)
    i = 0
    while i < len(args_list):
        a = args_list[i]
        if a == "--label":
            ordered.append(("label", args_list[i + 1]))
            i += 2
            continue
        if a.startswith("--label="):
            ordered.append(("label", a.split("=", 1)[1]))
        elif a in ("--out", "--metrics", "--title", "--reference"):
            i += 2
            continue
        elif not a.startswith("--"):
            ordered.append(("run", a))
        i += 1
    args = p.parse_intermixed_args(args_list)  # runs may follow a --label (one group per label)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        from ambs_jax.rundir import expand_resume_dirs

        # a multi-seed group directory (experiments.run --seeds) stands for its seed<k> run directories
        groups = [(label, [str(d) for d in expand_resume_dirs(runs)]) for label, runs in parse_groups(ordered)]
        metrics = args.metrics.split(",") if args.metrics else None
        panels = metrics or ["eval_return_mean"]
        fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
        for ax, col in zip(axes[0], panels):
            for label, runs in groups:
                csv_name = "train.csv" if metrics else "eval.csv"
                x, m, s = mean_std(_curves(runs, csv_name, col))
                parents = {Path(r).parent for r in runs}
                name = label or (Path(runs[0]).name if len(runs) == 1 else
                                 parents.pop().name if len(parents) == 1 else "runs")  # one group dir: its name
                name += f" (n={len(runs)})" if len(runs) > 1 else ""
                ax.plot(x, m, label=name)
                ax.fill_between(x, m - s, m + s, alpha=0.25)
            if not metrics:
                for (value, ref_label), ls in zip(args.reference, ("--", ":", "-.") * 10):
                    ax.axhline(value, ls=ls, c="grey", lw=1, label=ref_label)
            ax.set_xlabel("environment steps")
            ax.set_ylabel("evaluation return" if col == "eval_return_mean" else col)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        title = args.title or ", ".join(sorted({Path(r).parent.name for _, rs in groups for r in rs}))
        fig.suptitle(textwrap.fill(title, width=int(55 * fig.get_figwidth() / 6.4)))  # long titles wrap, not clip
        fig.tight_layout()
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out, dpi=120)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
