"""Orbax checkpoints of a run: the TrainState, the replay buffer and the host loop's state.

A checkpoint is one step directory under `<run>/checkpoints/` holding three items:
    state   the TrainState pytree (params, targets, optimiser states, log alpha, step, RNG key)
    replay  the device replay buffer (optional; without it a resumed run refills by the documented policy)
    loop    JSON: agent/env step, episode, host RNG states, next eval/checkpoint steps, last eval return
Orbax writes each checkpoint to a temporary directory and renames it when complete, so a run killed mid-save
never leaves a torn checkpoint that `latest_step` would pick.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import jax
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    pass


def _abstract(tree):
    return jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, tree)


class Checkpointer:
    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 2):
        self.directory = Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False),
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, loop: dict, replay=None, min_free_bytes: int = 0) -> None:
        """Write checkpoint `step` (a no-op if it exists: same step, same state)."""
        if step in self.manager.all_steps():
            return
        free = shutil.disk_usage(self.directory).free
        if free < min_free_bytes:
            raise CheckpointError(
                f"only {free / 2**30:.2f} GiB free on the disk of {self.directory}, a checkpoint needs about "
                f"{min_free_bytes / 2**30:.2f} GiB: free some space or pass --no-save-replay; the last complete "
                f"checkpoint (step {self.latest_step()}) is kept")
        items = {"state": ocp.args.StandardSave(state), "loop": ocp.args.JsonSave(loop)}
        if replay is not None:
            items["replay"] = ocp.args.StandardSave(replay)
        self.manager.save(step, args=ocp.args.Composite(**items))
        self.manager.wait_until_finished()

    def restore(self, state_like, replay_like=None, step: int | None = None):
        """Restore (state, loop, replay or None) into the structure of `state_like` / `replay_like`."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint under {self.directory}")
        items = {"state": ocp.args.StandardRestore(_abstract(state_like)), "loop": ocp.args.JsonRestore()}
        has_replay = (self.directory / str(step) / "replay").exists()
        if replay_like is not None and has_replay:
            items["replay"] = ocp.args.StandardRestore(_abstract(replay_like))
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(**items))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)} does not match this configuration's parameter shapes "
                f"(was it written by another config or version?): {e}") from e
        return out["state"], out["loop"], out.get("replay") if "replay" in items else None

    def close(self):
        self.manager.close()
