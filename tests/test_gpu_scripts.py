"""The GPU scripts' process handling, on the CPU with stand-ins for python, nohup and nvidia-smi."""
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "results" / "scripts" / "gpu"


def _stub(path: Path, body: str) -> None:
    path.write_text("#!/usr/bin/env bash\n" + body + "\n")
    path.chmod(0o755)


@pytest.mark.skipif(not all(shutil.which(t) for t in ("setsid", "nohup", "ps", "pgrep")), reason="needs procps")
def test_baselines_start_waits_for_chains_whose_python_has_not_started_yet(tmp_path):
    """gpu_baselines.sh start launches detached chains and waits for them. The wait follows the PIDs the launch
    wrote, so a chain whose python has not started yet counts as running (session 82's start looked for python
    processes at once, found none and returned while its run went on). Here nohup takes 2 s to start the chain
    and python runs 2 s: the call returns after both, saying the runs ended."""
    bin_, root, out = tmp_path / "bin", tmp_path / "runs", tmp_path / "out"
    for d in (bin_, out):
        d.mkdir()
    _stub(bin_ / "nohup", f'sleep 2; exec {shutil.which("nohup")} "$@"')
    _stub(bin_ / "python", "sleep 2")
    _stub(bin_ / "nvidia-smi", "echo stand-in GPU")
    env = {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}", "DIAG_ROOT": str(root), "OUT": str(out),
           "POLL_S": "0.5", "PAIRS": "slac:cheetah_run:1:0 slac:cheetah_run:1:1"}
    t0 = time.monotonic()
    done = subprocess.run(["bash", str(SCRIPTS / "gpu_baselines.sh"), "start", "1000", "1", "100", "60"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=90)
    took = time.monotonic() - t0
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("[baselines] run cheetah_run cheetah_run-slac-seed") == 2
    assert "[diag] all runs ended" in done.stdout
    assert 4.0 <= took < 60, took  # after the chains (2 s + 2 s), well before the wait's 60 s
    assert len((root / "pids").read_text().split()) == 2
    assert (out / "diag.tgz").exists()
