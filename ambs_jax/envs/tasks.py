"""The task table: the paper's tasks and their action repeats, every dm_control suite task by name, and the
names' checks (`UnknownTaskError` with the closest matches).
"""
from __future__ import annotations

import difflib
from ambs_jax.envs.dmc.gl import ensure_gl_backend




# Action repeat per task, as in PlaNet / DrQ / DBC / AMBS.
ACTION_REPEAT = {
    "cartpole_swingup": 8,
    "finger_spin": 2,
    "cheetah_run": 4,
    "walker_walk": 2,
    "reacher_easy": 4,
    "ball_in_cup_catch": 4,
}

# Default action repeat for any other suite task.  PlaNet (Hafner et al., 2019)
# and DrQ (Kostrikov et al., 2020) use 2 for every task outside their tuned
# list (walker, finger), so we follow that convention.
DEFAULT_ACTION_REPEAT = 2

# The six tasks of the paper, listed first in error messages / valid_tasks().
PAPER_TASKS = tuple(ACTION_REPEAT)

# Suite episodes are 1000 simulator (control) steps.  Used as our own time limit
# for the few tasks whose time limit is infinite (lqr).
SUITE_EPISODE_SIM_STEPS = 1000


class UnknownTaskError(ValueError):
    """The task name is not a dm_control suite task (``<domain>_<task>``)."""


# --------------------------------------------------------------------------
# Task names
# --------------------------------------------------------------------------


def suite_module():
    ensure_gl_backend()
    from dm_control import suite  # noqa: PLC0415  (lazy: after the GL backend is set)

    return suite


def _task_table() -> dict[str, tuple[str, str]]:
    table: dict[str, tuple[str, str]] = {}
    for domain, task in suite_module().ALL_TASKS:
        table.setdefault(f"{domain}_{task}", (domain, task))
    return table


def valid_tasks(include_synthetic: bool = False) -> list[str]:
    """Accepted task names: the six paper tasks first, then every other
    ``dm_control.suite.ALL_TASKS`` entry as ``<domain>_<task>``.  With
    ``include_synthetic`` also the synthetic test tasks accepted by `make_env`."""
    names = list(PAPER_TASKS) + [n for n in _task_table() if n not in PAPER_TASKS]
    if include_synthetic:
        names += ["synthetic", "synthetic_short"]
    return names


def split_task_name(name: str) -> tuple[str, str]:
    """``"ball_in_cup_catch" -> ("ball_in_cup", "catch")`` (domains may contain
    underscores, so the split is found by matching the suite's task list)."""
    table = _task_table()
    if name in table:
        return table[name]
    names = valid_tasks()
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    if len(close) > 1:
        hint += f" (other close matches: {', '.join(repr(c) for c in close[1:])})"
    others = [n for n in names if n not in PAPER_TASKS]
    raise UnknownTaskError(
        f"Unknown task {name!r}.{hint}\n"
        f"Paper tasks: {', '.join(PAPER_TASKS)}.\n"
        "Every dm_control.suite.ALL_TASKS entry is accepted as '<domain>_<task>': "
        f"{', '.join(others)}.\n"
        "('synthetic*' names are accepted by make_env for rendering-free tests.)"
    )
