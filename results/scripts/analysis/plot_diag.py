"""The cheetah_run diagnosis of issue 73 (session 63): what the runs of `gpu_diag.sh` logged, one figure.

    python results/scripts/analysis/plot_diag.py results/raw/h100_20261222_s63_diag results/learning/cheetah_run_diag_metrics.png

Panels (training episodes' means of the update metrics, each seed a line, variants by colour): the embedding's
spread across a batch, Q's spread across states and across actions at one state, the step each loss's own Adam
takes on the conv trunk, the policy's entropy and the training return. Also writes <out>.json: per variant and
seed, the evaluation returns and the metrics' medians over the first 30K env steps.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from ambs_jax.logging import read_csv  # noqa: E402

VARIANTS = {  # name: (label, colour)
    "ambs": ("AMBS (released code)", "tab:red"),
    "fixed_c": ("AMBS, c fixed 0.5", "tab:orange"),
    "no_c": ("AMBS w/o c", "tab:brown"),
    "rep0": ("AMBS, representation weight 0", "tab:green"),
    "rep_head": ("AMBS, representation loss not into the trunk", "tab:blue"),
    "model0": ("AMBS, model loss weighted 0 (16K run)", "tab:purple"),
    "meta0": ("AMBS, meta-learner loss weighted 0 (16K run)", "tab:pink"),
    "drq": ("DrQ (same settings)", "black"),
}
PANELS = [  # (title, columns averaged into one value, log scale)
    ("embedding std across the batch", ("phi_r_batch_std", "phi_d_batch_std", "emb_batch_std"), True),
    ("Q std across states", ("q_state_std",), True),
    ("Q std across actions at a state", ("q_action_std",), True),
    ("trunk step: critic's Adam (solid), representation's (dashed)", ("critic_trunk_step",), True),
    ("policy entropy", ("entropy",), False),
    ("training episode return", ("episode_return",), False),
]


def series(cols, names):
    """Mean of the columns of `names` present in `cols`, rows where all of them are finite."""
    arr = [cols[n] for n in names if n in cols]
    y = np.mean(arr, axis=0)
    keep = np.isfinite(y)
    return cols["env_step"][keep], y[keep]


def summary(root: Path) -> dict:
    out = {}
    for v in VARIANTS:
        for s in sorted((root / v).glob("seed*")):
            cols, ev = read_csv(s / "train.csv"), read_csv(s / "eval.csv")
            early = cols["env_step"] <= 30_000
            med = {k: float(np.nanmedian(cols[k][early])) for k in cols
                   if k.endswith(("_std", "_step", "_grad", "_norm")) and np.isfinite(cols[k][early]).any()}
            out[f"{v}/{s.name}"] = {"eval": dict(zip(map(int, ev["env_step"]), map(float, ev["eval_return_mean"]))),
                                    "median_to_30k": med}
    return out


def main(root: str, out: str) -> None:
    root = Path(root)
    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    for ax, (title, names, log) in zip(axes.flat, PANELS):
        for v, (label, colour) in VARIANTS.items():
            for i, s in enumerate(sorted((root / v).glob("seed*"))):
                cols = read_csv(s / "train.csv")
                x, y = series(cols, names)
                ax.plot(x / 1e3, y, color=colour, lw=1.2, label=label if i == 0 else None)
                if names == ("critic_trunk_step",) and "rep_trunk_step" in cols:
                    x2, y2 = series(cols, ("rep_trunk_step",))
                    keep = y2 > 0
                    ax.plot(x2[keep] / 1e3, y2[keep], color=colour, lw=1.0, ls="--")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps (K)")
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8, loc="lower right")
    fig.suptitle("cheetah_run, why AMBS does not learn: per-episode means of the update's diagnostics "
                 "(2 seeds each, H100, session 63)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    Path(out).with_suffix(".json").write_text(json.dumps(summary(root), indent=1))
    print(f"wrote {out} and {Path(out).with_suffix('.json')}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
