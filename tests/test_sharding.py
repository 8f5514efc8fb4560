"""The seed axis sharded over several devices (2 simulated CPU devices, in a subprocess: the device count is
fixed when JAX starts): same metrics as all seeds on one device, checkpoint and resume included."""
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

from ambs_jax.logging import read_csv

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    from ambs_jax import training
    from ambs_jax.config import RunConfig
    from tests.conftest import tiny_config

    assert jax.device_count() == 2, jax.devices()
    out = {}
    for name, shard in (("sharded", True), ("one_device", False)):
        cfg = RunConfig(task="synthetic", env_steps=80, seed_steps=20, catchup_updates=5, batch_size=8,
                        eval_every=40, eval_episodes=1, checkpoint_every=0, log_dir=sys.argv[1], run_name=name,
                        episode_agent_steps=10, video=False, learner=tiny_config())
        kw = dict(seeds=[0, 1], shard_seeds=shard, progress=False, quiet=True)
        if shard:  # checkpoint, then resume: restore into the sharded stack
            dirs = training.train(cfg, stop_after=40, **kw)
            kw.pop("seeds")
            training.train(cfg, resume=dirs[0].parent, **kw)
        else:
            dirs = training.train(cfg, **kw)
        out[name] = [str(d) for d in dirs]
    try:
        training.train(cfg, seeds=[0, 1, 2], shard_seeds=True, progress=False, quiet=True)
    except ValueError as e:
        out["uneven"] = str(e)
    print("RESULT " + json.dumps(out))
""")


COLLECTIVES = re.compile(r"\b(all-reduce|all-gather|reduce-scatter|all-to-all|collective-permute)(-start)?\(")


def test_seeds_sharded_over_two_devices_match_one_device(tmp_path):
    hlo = tmp_path / "hlo"
    # the suite's XLA_FLAGS (tests/conftest.py: optimisation level 1) plus two devices and the HLO dump
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2 --xla_dump_to={hlo} " \
            "--xla_dump_hlo_as_text"
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags.strip())
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], env=env, cwd=root, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-4000:]
    out = json.loads(next(line for line in p.stdout.splitlines() if line.startswith("RESULT "))[7:])
    assert "cannot be split evenly over 2 devices" in out["uneven"]
    # every seed lives on one device, so no program of a sharded run talks across devices (stop 27's CI: a CPU
    # all-reduce rendezvous of the seed-vmapped policy deadlocked on 2 cores)
    programs = sorted(hlo.glob("*after_optimizations.txt"))
    assert len(programs) > 20, programs
    talking = [f.name for f in programs if COLLECTIVES.search(f.read_text())]
    assert not talking, talking
    for a, b in zip(out["sharded"], out["one_device"]):
        ta, tb = read_csv(Path(a) / "train.csv"), read_csv(Path(b) / "train.csv")
        np.testing.assert_array_equal(ta["env_step"], [20, 40, 60, 80])
        np.testing.assert_array_equal(ta["n_updates"], tb["n_updates"])
        assert ta["n_updates"][-1] == 10
        # equal up to float reassociation (one seed per device vs two on one), as in test_multiseed
        np.testing.assert_allclose(ta["episode_return"], tb["episode_return"], rtol=1e-2, atol=1e-3)
        for col in ("critic_loss", "actor_loss", "representation_loss", "q1"):
            np.testing.assert_allclose(ta[col], tb[col], rtol=2e-3, atol=1e-4, err_msg=col)
        ea, eb = read_csv(Path(a) / "eval.csv"), read_csv(Path(b) / "eval.csv")
        np.testing.assert_allclose(ea["eval_return_mean"], eb["eval_return_mean"], rtol=2e-2, atol=1e-2)
