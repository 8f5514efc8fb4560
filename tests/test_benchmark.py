"""experiments.benchmark end to end on CPU at the smallest settings: JSON fields, finite positive numbers, a PNG."""
import json
import math

from experiments import benchmark


def _pos(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_benchmark_quick(tmp_path):
    out, png = tmp_path / "b.json", tmp_path / "b.png"
    rc = benchmark.main(["--quick", "--tiny-net", "--fused", "1,2", "--iters", "2", "--windows", "2",
                         "--warmup", "1", "--replay-capacity", "100", "--replay-iters", "5", "--breakdown",
                         "--out", str(out), "--plot", str(png)])
    assert rc == 0
    r = json.loads(out.read_text())
    for key in ("device_kind", "platform", "versions", "date", "command", "config", "records", "replay",
                "reference"):
        assert key in r, key
    for v in ("jax", "flax", "optax"):
        assert r["versions"][v]
    assert r["command"].startswith("python -m experiments.benchmark --quick")
    assert r["config"]["agent"] == "ambs" and r["config"]["precision"] == "float32"
    assert [(x["batch_size"], x["fused_k"]) for x in r["records"]] == [(8, 1), (8, 2)]
    for rec in r["records"]:
        for f in ("compile_s", "ms_per_update", "updates_per_s", "ms_per_call", "flops_per_update", "tflops_per_s"):
            assert _pos(rec[f]), (f, rec[f])
        assert math.isclose(rec["ms_per_update"] * rec["updates_per_s"], 1e3, rel_tol=1e-6)
        assert rec["metrics_finite"]
        assert rec["peak_bytes_in_use"] is None or rec["peak_bytes_in_use"] > 0
    for f in ("add_ms", "add_ms_device_inputs", "sample_ms"):
        assert _pos(r["replay"][f]), (f, r["replay"][f])
    assert r["replay"]["sample_batch_size"] == 128
    ref = r["reference"]
    assert math.isclose(ref["ms_per_update"], 1000 / 18.5, rel_tol=1e-3) and ref["speedup_b128_k1"] is None
    assert png.exists() and png.stat().st_size > 1000
    stages = {x["stage"]: x for x in r["stages"]}
    assert {"critic target", "critic loss + grad", "representation + model loss + grad"} <= set(stages)
    assert all(_pos(x["ms"]) for x in r["stages"])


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
