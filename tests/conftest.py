import os
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# No persistent XLA compilation cache in the suite: on a clean clone it saved nothing (1,782 s without it, 1,834 and
# 1,886 s with a directory per worker), and writing to it is one of the places where XLA's CPU code has killed a
# worker (compilation_cache.put_executable_and_time -> executable.serialize; see the crash reruns at the end). The
# directory variable stays set, so that a training run's --compile-cache default (this variable, else
# ~/.cache/ambs_jax/xla) makes its directory under the temporary directory, not the home;
# JAX_ENABLE_COMPILATION_CACHE=false keeps it unused.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "ambs_jax_test_xla_cache"))
os.environ.setdefault("JAX_ENABLE_COMPILATION_CACHE", "false")
# XLA's CPU backend at optimisation level 1 (LLVM's -O1; the default is 2): nearly all of the suite's time is XLA
# compiling small programs, and level 1 compiles the tiny-config update in 6.9 against 11.2 s, running it as fast
# (whole clean-clone runs: results/LOG.md, sessions 69-70). Level 0 saved no more at suite level and aborted a worker
# inside XLA compiling update_many. Level 1 rounds a few results differently (1 ulp), which a bit-equality claim
# between two compiled programs must allow for (tests/test_schedule.py's host-vs-cond training run). A level the
# caller set in XLA_FLAGS is kept.
LEVEL_FLAG = "--xla_backend_optimization_level"
TEST_LEVEL = f"{LEVEL_FLAG}=1"
if LEVEL_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_LEVEL}".strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ambs_jax import learner  # noqa: E402
from ambs_jax.checkpoint import Checkpointer  # noqa: E402
from ambs_jax.config import LearnerConfig  # noqa: E402


def tiny_config(**kw) -> LearnerConfig:
    """Small widths so CPU tests are fast; the structure (and 100-d embedding) is the real one."""
    base = dict(num_filters=8, hidden_dim=32, model_hidden_dim=32, meta_hidden_dim=16)
    base.update(kw)
    return LearnerConfig(**base)


def synthetic_batch(batch_size=8, obs_shape=(84, 84, 9), action_dim=6, seed=0) -> learner.Batch:
    rng = np.random.default_rng(seed)
    return learner.Batch(
        obs=jax.numpy.asarray(rng.integers(0, 256, (batch_size,) + obs_shape, dtype=np.uint8)),
        action=jax.numpy.asarray(rng.uniform(-1, 1, (batch_size, action_dim)).astype(np.float32)),
        reward=jax.numpy.asarray(rng.uniform(0, 2, (batch_size,)).astype(np.float32)),
        next_obs=jax.numpy.asarray(rng.integers(0, 256, (batch_size,) + obs_shape, dtype=np.uint8)),
    )


def state_template(cfg: LearnerConfig, obs_shape=(84, 84, 9), action_dim=6) -> learner.TrainState:
    """A TrainState of the right structure to restore a checkpoint into (its values are overwritten)."""
    return learner.create(cfg, obs_shape, action_dim, jax.random.PRNGKey(0))


def restore_latest(run_dir, state_like, replay_like=None):
    """(latest step, state, loop dict, replay or None) of a run directory's latest checkpoint."""
    ck = Checkpointer(os.path.join(run_dir, "checkpoints"))
    try:
        return (ck.latest_step(), *ck.restore(state_like, replay_like))
    finally:
        ck.close()


def assert_equal_but_rounding(a, b):
    """Equal leaves, up to XLA's rounding at the suite's optimisation level 1: two programs of one schedule (cond,
    host variants, mask) are bit-equal at the default level but round a handful of elements 1 ulp apart at level 1
    (one of 8.9 million after test_schedule's training run), which Adam can carry forward over later updates. A
    wrong schedule moves every parameter."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    unequal = total = 0
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-6)
        unequal, total = unequal + int(np.sum(x != y)), total + x.size
    assert unequal <= 1e-5 * total, (unequal, total)


@pytest.fixture
def tiny_cfg():
    return tiny_config()


# The integration tests, marked `slow` here (pyproject.toml registers the marker): `python -m pytest -m "not slow"`
# is the quick subset for everyday work; a plain `python -m pytest` (what CI runs) still runs every test. A whole
# file by its name, or one test function (all its parametrizations) as "file::function". Slow here means one of:
# a training run end to end (its jitted update alone compiles for ~15 s on a CPU), a subprocess, a real signal,
# several devices, MuJoCo Warp (renders or physics), or MJX physics (~10-30 s to compile a task's reset or step).
SLOW_FILES = {
    "test_loop_replay.py",  # training runs, the replay checked against every env transition
    "test_multiseed.py",  # multi-seed training runs, env worker processes, a signal to the process group
    "test_sharding.py",  # two simulated devices in a subprocess: a sharded and a one-device two-seed run
}
SLOW_TESTS = {
    "test_agents.py": ["test_every_agent_and_ablation_updates",  # one update program per agent / ablation
                       "test_frozen_conv_unchanged_after_updates", "test_transfer_loads_the_trunk_of_another_run"],
    "test_benchmark.py": ["test_benchmark_quick"],
    "test_mjx_env.py": ["test_random_action_rollout_matches_dm_control", "test_time_limit_stops_at_1000_env_steps",
                        "test_cartpole_reset_distribution", "test_cheetah_reset_settles_like_dm_control",
                        "test_batched_worlds_are_independent_and_auto_reset_replaces_only_finished_ones",
                        "test_walker_reset_draws_dm_controls_joints_and_steps_its_control_timestep",
                        "test_reacher_target_is_world_state_and_touching_it_pays",
                        "test_finger_reset_is_collision_free_and_spinning_pays",
                        "test_ball_in_cup_reset_is_penetration_free_and_the_cup_pays"],
    "test_mjx_render.py": ["test_frame_matches_dm_control", "test_batched_worlds_render_independently",
                           "test_mjx_training_run_writes_everything"],
    "test_mjx_video.py": ["test_counter_starts_at_random_advances_wraps_and_is_not_rewound",
                          "test_counter_over_a_whole_episode_is_not_rewound",
                          "test_rendered_frame_composited_as_dm_control",
                          "test_pool_runs_video_and_keeps_counters_through_resets_and_resume"],
    "test_mjx_warp_physics.py": ["test_warp_physics_rollout_matches_dm_control",
                                 "test_warp_physics_is_chosen_and_refused_clearly"],
    "test_profile_update.py": ["test_tiny_cpu_run_end_to_end", "test_tiny_slac_pretraining_profile"],
    "test_pses.py": ["test_drq_run_then_drq_pses_run_pointing_at_it",  # two training runs
                     "test_benchmark_times_the_drq_pses_update", "test_update_with_pairs_runs_and_without_them_refuses"],
    "test_reliability.py": ["test_sigkill_mid_run_then_resume_loses_nothing",
                            "test_sigterm_checkpoints_exits_cleanly_and_resumes",
                            "test_signal_on_an_episodes_last_step_keeps_that_episode",
                            "test_divergence_stops_with_report_and_keeps_last_good_checkpoint",
                            "test_resume_refuses_a_run_of_another_version",
                            "test_full_disk_refuses_checkpoint_and_keeps_the_last",
                            "test_resume_refuses_a_damaged_checkpoint_before_writing",
                            "test_resume_refuses_a_budget_below_the_steps_done",
                            "test_signal_during_the_catch_up_is_honoured_and_resume_finishes_it"],
    "test_slac.py": ["test_slac_training_run_end_to_end", "test_benchmark_times_the_slac_update"],
    "test_schedule.py": ["test_the_three_schedules_give_bit_equal_updates",
                         "test_a_training_run_under_the_host_schedule_equals_the_cond_one"],
    "test_stages.py": ["test_update_is_the_composition_of_the_stages"],
    "test_stops.py": ["test_signals_mid_episode_twice_resume_as_if_never_stopped",
                      "test_stop_after_mid_episode_lands_on_the_episode_end",
                      "test_signals_inside_the_catch_up_stop_between_updates_and_resume_exactly",
                      "test_second_signal_stops_at_once_keeping_the_last_checkpoint"],
    "test_training.py": ["test_run_writes_everything", "test_parameters_changed_and_checkpoint_restores",
                         "test_resume_continues_at_the_right_step", "test_resume_is_exact",
                         "test_several_worlds_per_seed", "test_resume_refuses_other_config",
                         "test_compile_cache_flag", "test_plot_makes_png", "test_evaluate_cli_scores_a_checkpoint"],
}


def pytest_collection_modifyitems(config, items):
    """Mark the SLOW_FILES / SLOW_TESTS tests `slow`, and run them first (a stable sort: each file's tests keep
    their order): the two xdist workers then start the long tests early and end on short ones, instead of one
    worker finishing a 2-minute test while the other idles. A name in SLOW_TESTS that its file no longer has is
    a warning (the list is by name)."""
    modules = {}
    for item in items:
        file = item.path.name
        modules.setdefault(file, item.module)
        if file in SLOW_FILES or getattr(item, "originalname", item.name) in SLOW_TESTS.get(file, ()):
            item.add_marker(pytest.mark.slow)
    for file, module in modules.items():
        stale = [name for name in SLOW_TESTS.get(file, ()) if not hasattr(module, name)]
        if stale:
            config.issue_config_time_warning(pytest.PytestConfigWarning(
                f"tests/conftest.py SLOW_TESTS names tests that {file} does not have: {', '.join(stale)}"), 2)
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def pytest_sessionfinish(session):
    """Free JAX's compiled programs and collect garbage before pytest-xdist tells the controller this worker is
    done. Else pytest's own end-of-session collections (its unraisable-exception check) run after that message, and
    execnet interrupts a worker still busy 5 s after it (SIGINT), which lands in hypothesis's gc callback as a
    PytestUnraisableExceptionWarning: harmless, but it read like a failure."""
    import gc

    jax.clear_caches()
    for _ in range(3):  # measured: 6.7 and 8.5 s in the two workers of a full run
        gc.collect()


# A worker killed by a native crash. XLA's CPU compiler, on this suite's two workers, now and then kills one with a
# segfault or an abort inside its own code (jax 0.10.2: seen in backend_compile_and_load and in
# executable.serialize, each time in a test that passed when run again; in about half the clean-clone runs, CI's
# included, with or without the compile cache, at the default optimisation level and at level 0).
# pytest-xdist's group / file schedulers (--dist loadgroup) already run the crashed test's unfinished group again
# on the replacement worker, and that run reports the test's own result; the crash itself is reported as a rerun,
# not a failure, up to MAX_CRASH_RERUNS times per test (two: one test, test_slac's one-update test, crashed in two
# runs, its rerun passing each time). A further crash of the same test stays a failure, and so does every Python
# error.
MAX_CRASH_RERUNS = 2
CRASH_RERUNS: dict = {}  # nodeid -> the crash reports' texts, one per rerun


def pytest_handlecrashitem(crashitem, report, sched):
    """xdist's hook, on the controller, when a worker died in `crashitem` (`report`: its failed report)."""
    from xdist.scheduler.loadscope import LoadScopeScheduling  # LoadGroupScheduling is one

    if isinstance(sched, LoadScopeScheduling) and len(CRASH_RERUNS.get(crashitem, ())) < MAX_CRASH_RERUNS:
        CRASH_RERUNS.setdefault(crashitem, []).append(str(report.longrepr))
        report.outcome = "rerun"


def pytest_report_teststatus(report):
    if report.outcome == "rerun":
        return "rerun", "R", "RERUN"
    return None


def pytest_terminal_summary(terminalreporter):
    for nodeid, whys in CRASH_RERUNS.items():
        for why in whys:
            terminalreporter.write_line(f"RERUN {nodeid}: {why}; its group ran again on a fresh worker "
                                        "(tests/conftest.py)")

