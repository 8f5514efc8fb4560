"""experiments.benchmark end to end on CPU at the smallest settings: JSON fields, finite positive numbers, a PNG."""
import json
import math

import jax
import jax.numpy as jnp

from experiments import benchmark


def _pos(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_benchmark_quick(tmp_path):
    out, png = tmp_path / "b.json", tmp_path / "b.png"
    rc = benchmark.main(["--quick", "--tiny-net", "--fused", "1,2", "--iters", "2", "--windows", "2",
                         "--warmup", "1", "--replay-capacity", "100", "--replay-iters", "5", "--breakdown",
                         "--seeds", "2", "--seed-strategies", "unroll", "--schedules", "cond,host",
                         "--out", str(out), "--plot", str(png)])
    assert rc == 0
    r = json.loads(out.read_text())
    for key in ("device_kind", "platform", "versions", "date", "command", "config", "records", "replay",
                "reference"):
        assert key in r, key
    for v in ("jax", "flax", "optax"):
        assert r["versions"][v]
    assert r["command"].startswith("python -m experiments.benchmark --quick") and r["complete"] is True
    # the commit measured (a clean clone is a git checkout): 40 hex digits, "-dirty" with uncommitted changes
    assert len(r["git_commit"].removesuffix("-dirty")) == 40, r["git_commit"]
    assert r["config"]["agent"] == "ambs" and r["config"]["precision"] == "float32"
    # K = 1 under each schedule (host: the two compiled variants called in turn), then K = 2 (a scan: cond)
    assert [(x["batch_size"], x["fused_k"], x["schedule"], x["programs"]) for x in r["records"]] == [
        (8, 1, "cond", 1), (8, 1, "host", 2), (8, 2, "cond", 1)]
    assert r["config"]["schedules"] == ["cond", "host"] and "xla_flags" in r["config"]
    for rec in r["records"]:
        for f in ("compile_s", "ms_per_update", "updates_per_s", "ms_per_call", "flops_per_update", "tflops_per_s"):
            assert _pos(rec[f]), (f, rec[f])
        assert math.isclose(rec["ms_per_update"] * rec["updates_per_s"], 1e3, rel_tol=1e-6)
        assert rec["metrics_finite"]
        # the jaxpr count of convolutions + matmuls agrees with XLA's CPU count (which also has the elementwise ops:
        # at this tiny size those are ~5 % since the diagnostics' gradient norms square every trunk/head parameter)
        assert _pos(rec["model_flops_per_update"]) and _pos(rec["model_tflops_per_s"])
        assert math.isclose(rec["model_flops_per_update"], r["records"][0]["flops_per_update"], rel_tol=0.08)
        assert rec["peak_bytes_in_use"] is None or rec["peak_bytes_in_use"] > 0
    for f in ("add_ms", "add_ms_device_inputs", "sample_ms"):
        assert _pos(r["replay"][f]), (f, r["replay"][f])
    assert r["replay"]["sample_batch_size"] == 128
    ref = r["reference"]
    assert math.isclose(ref["ms_per_update"], 1000 / 18.5, rel_tol=1e-3) and ref["speedup_b128_k1"] is None
    assert png.exists() and png.stat().st_size > 1000
    # two seeds in one call (unrolled), under the first schedule (cond: one program, not host's two): twice one
    # update's work
    assert [(x["n_seeds"], x["strategy"], x["schedule"]) for x in r["seed_records"]] == [(2, "unroll", "cond")]
    for rec in r["seed_records"]:
        assert rec["metrics_finite"] and _pos(rec["ms_per_call"]) and _pos(rec["model_tflops_per_s"])
        assert math.isclose(rec["model_flops_per_call"], 2 * r["records"][0]["model_flops_per_update"], rel_tol=1e-9)
    stages = {x["stage"]: x for x in r["stages"]}
    # the learner's own public stage functions, each timed alone
    assert set(stages) == {"augment (4 views)", "critic_step", "representation_step", "actor_step", "target_step"}
    assert all(_pos(x["ms"]) for x in r["stages"])
    # a run cut short keeps its JSON (written after every record); --replot draws it
    r["complete"], r["replay"], r["seed_records"], r["records"] = False, None, [], r["records"][:1]
    part, png2 = tmp_path / "part.json", tmp_path / "part.png"
    part.write_text(json.dumps(r))
    assert benchmark.main(["--replot", str(part), "--plot", str(png2)]) == 0
    assert png2.read_bytes()[:4] == b"\x89PNG" and png2.stat().st_size > 1000


def test_bench_env_budget_json_and_replot(tmp_path):
    """experiments.bench_env without compiling anything: a spent --budget-s skips every measurement (the JSON says
    which), and --replot draws the bar plot of a results file."""
    from experiments import bench_env

    out = tmp_path / "env.json"
    assert bench_env.main(["--tasks", "cartpole_swingup,cheetah_run", "--worlds", "8,4", "--worlds-first",
                           "--budget-s", "-1", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["mjx"] == [] and r["variant"] == "task presets"
    assert [(s["task"], s["worlds"]) for s in r["skipped"]] == [("cartpole_swingup", 8), ("cheetah_run", 8),
                                                                  ("cartpole_swingup", 4), ("cheetah_run", 4)]
    r["mjx"] = [{"task": t, "worlds": n, "agent_steps_per_s": 1000.0 * n} for t in ("cartpole_swingup", "cheetah_run")
                for n in (4, 8)]
    r["dmc"] = [{"task": "cheetah_run", "agent_steps_per_s": 500.0}]
    out.write_text(json.dumps(r))
    png = tmp_path / "env.png"
    assert bench_env.main(["--replot", str(out), "--png", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 5000


def test_model_flops_counts_convs_and_matmuls():
    """model_flops against hand counts: 2 FLOPs per multiply-add, inside jit / vmap / scan, and a gradient as the
    convolutions autodiff writes (stride 1, VALID: the input gradient's full-padded convolution is counted)."""
    x, w = jnp.ones((2, 8, 8, 3)), jnp.ones((3, 3, 3, 4))

    def conv(x, w, s=1):
        return jax.lax.conv_general_dilated(x, w, (s, s), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")).sum()

    fwd = 2 * (2 * 6 * 6 * 4) * (3 * 3 * 3)
    assert benchmark.model_flops(jax.jit(conv), x, w) == fwd
    wgrad = fwd  # weight gradient: same multiply-adds as the forward
    xgrad = 2 * (2 * 8 * 8 * 3) * (3 * 3 * 4)  # input gradient: a full-padded conv back onto 8 x 8 x 3
    assert benchmark.model_flops(jax.grad(conv, argnums=(0, 1)), x, w) == fwd + wgrad + xgrad
    assert benchmark.model_flops(jax.vmap(conv), jnp.ones((3, 2, 8, 8, 3)), jnp.ones((3, 3, 3, 3, 4))) == 3 * fwd
    assert benchmark.model_flops(lambda x, w: conv(x, w, 2), jnp.ones((2, 9, 9, 3)), w) == 2 * (2 * 4 * 4 * 4) * 27
    a, b = jnp.ones((5, 7)), jnp.ones((7, 3))
    assert benchmark.model_flops(lambda a, b: a @ b, a, b) == 2 * 5 * 7 * 3
    scanned = lambda xs, b: jax.lax.scan(lambda c, x: (c, x @ b), 0.0, xs)[1]  # noqa: E731
    assert benchmark.model_flops(scanned, jnp.ones((4, 5, 7)), b) == 4 * 2 * 5 * 7 * 3
    assert benchmark.model_flops(lambda a: jnp.tanh(a).sum(), a) == 0  # elementwise ops are not counted


def test_git_commit_names_an_exported_tree_by_its_revision_file_never_by_the_enclosing_checkout(tmp_path):
    """A before tree (`git archive REV | tar -x -C .base`) unpacked inside a checkout used to report the enclosing
    checkout's HEAD as its own commit; it now reports its REVISION file's commit, or None without one."""
    import subprocess

    from experiments.timing import git_commit

    def git(*a):
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *a], cwd=tmp_path, check=True,
                              capture_output=True, text=True).stdout.strip()

    git("init", "-q")
    (tmp_path / "f.txt").write_text("x\n")
    git("add", "f.txt")
    git("commit", "-q", "-m", "one")
    head = git("rev-parse", "HEAD")
    assert git_commit(str(tmp_path)) == head
    nested = tmp_path / ".base"
    nested.mkdir()
    assert git_commit(str(nested)) is None  # untracked files made the checkout dirty; its HEAD is not the tree's
    (nested / "REVISION").write_text("525588e" + "0" * 33 + "\n")
    assert git_commit(str(nested)) == "525588e" + "0" * 33
    assert git_commit(str(tmp_path)) == head + "-dirty"


def test_seed_strategy_default_is_the_training_loops():
    """`--seeds N` alone times the seeds as the loop runs them (unrolled), not vmapped (grouped convolutions, which
    the loop never runs: 2-14x slower a seed-update on an H200)."""
    import inspect

    from ambs_jax import training

    ns = benchmark.resolve(benchmark.build_parser().parse_args(["--quick", "--seeds", "2"]))
    assert ns.seed_strategies == [inspect.signature(training.train).parameters["seed_update"].default] == ["unroll"]
