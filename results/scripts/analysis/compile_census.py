"""Where the test suite's time goes: a pytest plugin that writes, per worker, one JSON line for every JAX trace,
lowering and XLA compile, with the test that caused it, its seconds and (compiles) a hash of the program text, so
that a report can tell programs compiled once from the same program compiled again. Instrumentation only: the
suite does not load it. Run from the repository root, then report:

    CENSUS_DIR=/tmp/census PYTHONPATH=$PWD:results/scripts/analysis python -m pytest -p compile_census --durations=0
    python results/scripts/analysis/compile_census.py /tmp/census

Hashing a program's text (to find repeats) costs a little time of its own, so a census run is slower than a plain one.
"""
from __future__ import annotations

import collections
import glob
import hashlib
import json
import os
import sys

_test = {"id": "(collection)"}
_out = None


def _write(**row):
    _out.write(json.dumps({"test": _test["id"], **row}) + "\n")
    _out.flush()


def _on_duration(event: str, secs: float, **_):
    if event.startswith("/jax/core/compile/"):  # jaxpr_trace / jaxpr_to_mlir_module / backend_compile _duration
        _write(event=event.rsplit("/", 1)[-1].removesuffix("_duration"), s=round(secs, 5))


def _hashing(compile_fn):
    """compile_fn, also writing the hash of each program it is given (a private JAX function: wrapped if present)."""
    def wrapped(backend, computation, *args, **kw):
        try:
            text = computation.operation.get_asm(enable_debug_info=False, large_elements_limit=32)
            name = str(computation.operation.attributes["sym_name"]).strip('"')
        except Exception:  # another JAX version's object: no hash, the durations still come
            text, name = repr(computation), "?"
        _write(event="program", name=name, hash=hashlib.sha1(text.encode()).hexdigest()[:16])
        return compile_fn(backend, computation, *args, **kw)
    return wrapped


def pytest_configure(config):
    global _out
    import jax.monitoring
    from jax._src import compiler

    d = os.environ.get("CENSUS_DIR", "/tmp/census")
    os.makedirs(d, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    _out = open(os.path.join(d, f"census_{worker}_{os.getpid()}.jsonl"), "a")
    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    compiler.compile_or_get_cached = _hashing(compiler.compile_or_get_cached)


def pytest_runtest_setup(item):
    _test["id"] = item.nodeid


def report(d: str) -> None:
    """Totals per event, programs compiled once against again (the compile following each program line is its
    own: a worker compiles one program at a time), and the tests that spent most compiling."""
    total, count, per_test, seen, repeat = collections.Counter(), collections.Counter(), collections.Counter(), set(), 0.0
    for f in glob.glob(os.path.join(d, "census_*.jsonl")):
        last = None
        for r in map(json.loads, open(f)):
            if r["event"] == "program":
                last = r["hash"]
                continue
            total[r["event"]] += r["s"]
            count[r["event"]] += 1
            if r["event"] == "backend_compile":
                per_test[r["test"]] += r["s"]
                if last in seen:
                    repeat += r["s"]
                seen.add(last)
    for e in total:
        print(f"{e:22s} {total[e]:8.0f} s over {count[e]:6d}")
    print(f"compiled again (a program an earlier compile of any worker had): {repeat:.0f} s; "
          f"once: {total['backend_compile'] - repeat:.0f} s")
    for t, s in per_test.most_common(25):
        print(f"{s:7.1f} s compiling  {t}")


if __name__ == "__main__":
    report(sys.argv[1])
