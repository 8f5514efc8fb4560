"""Run-directory writers: CSV (append-safe, resumable), TensorBoard events, evaluation videos (gif)."""
from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Iterable

import numpy as np


class CSVLog:
    """A CSV with a fixed header. On resume, rows past `truncate_after` (by `key`) are dropped first."""

    def __init__(self, path: str | os.PathLike, fields: Iterable[str], truncate_after: float | None = None,
                 key: str = "env_step"):
        self.path = Path(path)
        self.fields = list(fields)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists:
            with open(self.path, newline="") as f:
                header = next(csv.reader(f))
            with open(self.path, newline="") as f:
                rows = list(csv.DictReader(f))
            self.fields = header + [k for k in self.fields if k not in header]
            if truncate_after is not None:
                rows = [r for r in rows if float(r[key]) <= truncate_after]
            self._rewrite(rows)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._rewrite([])

    def _rewrite(self, rows):
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, self.path)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            w.writerow({k: _fmt(v) for k, v in row.items()})
            f.flush()


def _fmt(v):
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}" if math.isfinite(v) else str(float(v))
    if isinstance(v, np.integer):
        return int(v)
    return v


def read_csv(path) -> dict[str, np.ndarray]:
    """Columns of a CSV as float arrays (non-numeric cells -> nan)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    out = {}
    for k in rows[0]:
        vals = []
        for r in rows:
            try:
                vals.append(float(r[k]))
            except (TypeError, ValueError):
                vals.append(float("nan"))
        out[k] = np.asarray(vals)
    return out


class TensorBoard:
    """Scalars to TensorBoard event files (tensorboardX: no TensorFlow needed); a no-op if unavailable."""

    def __init__(self, logdir):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:  # pragma: no cover
            self.writer = None
            print("[log] tensorboardX not installed: no TensorBoard events (pip install tensorboardX)")
            return
        self.writer = SummaryWriter(str(logdir), flush_secs=30)

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        if self.writer is None:
            return
        for k, v in values.items():
            if isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v):
                self.writer.add_scalar(f"{prefix}/{k}", float(v), step)

    def close(self):
        if self.writer is not None:
            self.writer.close()


def save_video(path, frames: list[np.ndarray], fps: int = 30, scale: int = 2) -> Path:
    """Write (H, W, 3) uint8 frames as an animated gif (nearest-neighbour upscaled by `scale`)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [np.repeat(np.repeat(f, scale, 0), scale, 1) for f in frames]
    imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    return path
