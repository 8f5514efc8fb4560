"""Shared by the summarize_*.py scripts: the steady-state loop numbers of a run's train.csv."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from ambs_jax.logging import read_csv  # noqa: E402

PREAMBLE = "bundle preamble of ../shared/device/bundle.sh tensorboardX==2.6.5 (+ scikit-video wheel), carry .whl .gl"


def steady(path, seed_phase: bool = False) -> dict:
    """Medians over the episodes with exactly one update per agent step (no seed phase, no catch-up); with
    `seed_phase`, also the frame rate of the seed phase's episodes (no updates; the first one left out)."""
    c = read_csv(path)
    steps_per_ep = np.diff(np.concatenate([[0], c["agent_step"]]))
    keep = c["n_updates"] == steps_per_ep
    out = {"episodes": int(keep.sum()), "env_frames_per_s": float(np.median(c["fps"][keep])),
           "env_ms_per_agent_step": float(np.median(c["env_ms"][keep])),
           "learner_wait_ms_per_agent_step": float(np.median(c["learner_ms"][keep]))}
    if seed_phase:
        out["seed_phase_env_frames_per_s"] = float(np.median(c["fps"][c["n_updates"] == 0][1:]))
    return out
