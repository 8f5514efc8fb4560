"""Orbax checkpoints of a run: the TrainState, the replay buffer and the host loop's state.

A checkpoint is one step directory under `<run>/checkpoints/` holding three items:
    state   the TrainState pytree (params, targets, optimiser states, log alpha, step, RNG key)
    replay  the device replay buffer (optional; without it a resumed run refills by the documented policy)
    loop    JSON: agent/env step, episode, host RNG states, next eval/checkpoint steps, last eval return
Orbax writes each checkpoint to a temporary directory and renames it when complete, so a run killed mid-save
never leaves a torn checkpoint that `latest_step` would pick.
"""
from __future__ import annotations

import gc
import json
import os
import re
import shutil
import sys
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

    def save(self, step: int, state, loop: dict, replay=None, min_free_bytes: int = 0, overwrite: bool = False) -> None:
        """Write checkpoint `step` (a no-op if it exists: same step, same state; `overwrite`: replace it, for a
        checkpoint of the same agent step that has moved on, as one written inside the catch-up updates)."""
        exists = step in self.manager.all_steps()
        if exists and not overwrite:
            return
        free = shutil.disk_usage(self.directory).free
        if free < min_free_bytes:
            raise CheckpointError(
                f"only {free / 2**30:.2f} GiB free on the disk of {self.directory}, a checkpoint needs about "
                f"{min_free_bytes / 2**30:.2f} GiB: free some space or pass --no-save-replay; the last complete "
                f"checkpoint (step {self.latest_step()}) is kept")
        if exists:
            self.manager.delete(step)
        items = {"state": ocp.args.StandardSave(state), "loop": ocp.args.JsonSave(loop)}
        if replay is not None:
            items["replay"] = ocp.args.StandardSave(replay)
        self.manager.save(step, args=ocp.args.Composite(**items))
        self.manager.wait_until_finished()

    def restore(self, state_like, replay_like=None, step: int | None = None):
        """Restore (state, loop, replay or None) into the structure of `state_like` / `replay_like`. A damaged
        checkpoint (a missing or truncated file) or one of another configuration raises `CheckpointError`
        with a one-line message that names it and says what to do."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint under {self.directory}")
        has_replay = (self.directory / str(step) / "replay").exists()
        with_replay = replay_like is not None and has_replay
        self.verify(step, ("state", "loop") + (("replay",) if with_replay else ()))
        items = {"state": ocp.args.StandardRestore(_abstract(state_like)), "loop": ocp.args.JsonRestore()}
        if with_replay:
            items["replay"] = ocp.args.StandardRestore(_abstract(replay_like))
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(**items))
        except Exception as e:  # noqa: BLE001  orbax re-raises tensorstore's read errors as bare Exceptions
            err = self._restore_error(step, e)
            if err is None:
                raise
        else:
            return out["state"], out["loop"], out.get("replay") if "replay" in items else None
        _collect_quietly()  # outside the except block: the failed reads are garbage now
        raise err

    def verify(self, step: int, items=("state", "loop")) -> None:
        """Check that checkpoint `step` holds `items`, each with its metadata readable as JSON (what orbax reads
        first: a deleted or truncated one otherwise surfaces as a misleading pytree mismatch)."""
        step_dir = self.directory / str(step)
        for item in items:
            d = step_dir / item
            if not d.is_dir():
                raise self.damaged(step, f"is missing its {item}/ directory")
            meta = d / ("metadata" if item == "loop" else "_METADATA")
            if not meta.is_file():
                raise self.damaged(step, f"is missing its metadata (no file {meta})")
            try:
                json.loads(meta.read_bytes())
            except (ValueError, UnicodeDecodeError):
                raise self.damaged(step, f"is truncated: its metadata {meta} is not complete JSON "
                                         f"({meta.stat().st_size} bytes)") from None
            if item != "loop" and not (d / "manifest.ocdbt").is_file():
                raise self.damaged(step, f"is missing its index {d / 'manifest.ocdbt'}")

    def damaged(self, step: int, what: str) -> CheckpointError:
        """The one-line error for a damaged checkpoint `step`: what is wrong, and the way on (an earlier
        checkpoint this manager keeps, or a fresh start)."""
        step_dir = self.directory / str(step)
        earlier = [s for s in self.manager.all_steps() if s < step]
        if earlier:
            fix = (f"to continue from the previous checkpoint (step {max(earlier)}), move {step_dir} out of "
                   f"{self.directory} (e.g. mv {step_dir} {self.directory.parent / f'damaged_checkpoint_{step}'}) "
                   f"and resume again; or start afresh with another --run-name")
        else:
            fix = "no earlier checkpoint is kept: start afresh (another --run-name)"
        return CheckpointError(f"checkpoint {step_dir} {what}: {fix}")

    def _restore_error(self, step: int, e: Exception) -> CheckpointError | None:
        """The CheckpointError for an exception of orbax's restore: damaged data (a tensorstore read error), a
        checkpoint of another configuration (a ValueError, KeyError or TypeError), or None: not one of those."""
        detail = _store_error(e)
        if detail is not None:
            what = "is truncated" if re.search(r"byte range|truncat|does not match actual length", detail, re.I) \
                else "is damaged"
            return self.damaged(step, f"{what} (reading it failed: {detail})")
        if not isinstance(e, (ValueError, KeyError, TypeError)):
            return None
        first = str(e).strip().split("\n")[0][:300]
        return CheckpointError(
            f"checkpoint {self.directory / str(step)} does not match this configuration's parameter shapes "
            f"(was it written by another config or version?): {first}")

    def close(self):
        self.manager.close()


_STORE_CODES = ("OUT_OF_RANGE", "DATA_LOSS", "FAILED_PRECONDITION", "NOT_FOUND", "UNKNOWN", "INVALID_ARGUMENT")


def _store_error(e: BaseException) -> str | None:
    """The first line of a tensorstore read/decode error in `e`'s chain (without its spec), else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        line = str(e).strip().split("\n")[0]
        if line.startswith(_STORE_CODES) and re.search(r"Error (reading|opening|decoding)", line):
            return line.split(" [tensorstore_spec=")[0][:400]
        e = e.__cause__ or e.__context__
    return None


def _collect_quietly() -> None:
    """After a failed restore: collect its unfinished orbax read coroutines and, from now on, drop what its
    still-running tensorstore reads report when they finish into orbax's closed event loop. Both reach
    `sys.unraisablehook`, from tensorstore's threads too, as a hundred tracebacks after the one-line error."""
    if not getattr(sys.unraisablehook, "drops_restore_noise", False):
        old = sys.unraisablehook

        def hook(u):
            code = getattr(u.object, "cr_code", None)
            closed_loop = isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed"
            noise = (code is not None and "orbax" in code.co_filename) or (u.object is None and closed_loop)
            if not noise:
                old(u)

        hook.drops_restore_noise = True
        sys.unraisablehook = hook
    gc.collect()
