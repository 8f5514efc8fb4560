"""experiments.run's flags route by the configs' own fields: every flag is a RunConfig or LearnerConfig field (no
hand-written list of them), or one of the named flags that are not one field (session, presets, --lr)."""
from __future__ import annotations

from ambs_jax.config import LearnerConfig, RunConfig
from experiments import run


def _dests() -> set:
    return {a.dest for a in run.build_parser()._actions if a.dest != "help"}


def test_every_flag_is_a_config_field_or_a_named_non_field_flag():
    run_fields, learner_fields = run.config_targets()
    assert not run_fields & learner_fields  # a flag's home is never ambiguous
    named = run.SESSION_FLAGS | run.PRESET_FLAGS | run.OPTIM_FLAGS
    assert named & (run_fields | learner_fields) == {"agent"}  # the agent preset names LearnerConfig.agent
    assert _dests() - run_fields - learner_fields - named == set()


def test_each_field_flag_lands_in_its_config():
    ns = {"env_steps": 4000, "batch_size": 16, "critic_tau": 0.02, "flat_optimizers": True,
          "representation_trunk_grad": False, "update_schedule": "host", "lr": 1e-3}
    cfg = run.config_from_args(ns)
    assert isinstance(cfg, RunConfig) and isinstance(cfg.learner, LearnerConfig)
    assert (cfg.env_steps, cfg.batch_size) == (4000, 16)
    lc = cfg.learner
    assert (lc.critic_tau, lc.flat_optimizers, lc.representation_trunk_grad) == (0.02, True, False)
    assert lc.critic_lr == lc.encoder_lr == lc.model_lr == lc.actor_lr == 1e-3
    assert cfg == run.config_from_args({k: v for k, v in ns.items() if k != "update_schedule"})  # a session flag
    drq = run.config_from_args({"agent": "drq", "critic_tau": 0.02})
    assert drq.learner.agent == "drq" and drq.learner.representation == "none" and drq.learner.critic_tau == 0.02


def test_a_flag_overrides_the_agent_presets_own_value():
    """SLAC's preset starts alpha at 1 and learns it at 3e-4 (its help says so); a flag still wins over both."""
    slac = run.config_from_args({"agent": "slac"}).learner
    assert (slac.init_temperature, slac.alpha_lr) == (1.0, 3e-4)
    lc = run.config_from_args({"agent": "slac", "init_temperature": 0.1, "alpha_lr": 1e-4}).learner
    assert (lc.agent, lc.init_temperature, lc.alpha_lr, lc.critic_tau) == ("slac", 0.1, 1e-4, slac.critic_tau)


def test_slac_decoder_std_is_a_flag_and_a_bad_one_is_refused_naming_it(capsys):
    """--slac-decoder-std sets the decoder's likelihood std (the SLAC authors swept its variance: 0.04 is std 0.2);
    0 is refused in one line naming the flag, before anything is written."""
    lc = run.config_from_args({"agent": "slac", "slac_decoder_std": 0.2}).learner
    assert (lc.agent, lc.slac_decoder_std) == ("slac", 0.2)
    assert run.config_from_args({"agent": "slac"}).learner.slac_decoder_std == 0.1 ** 0.5
    assert run.main(["--agent", "slac", "--slac-decoder-std", "0", "--log-dir", "/nonexistent/never"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--slac-decoder-std" in err[0] and "must be > 0" in err[0]
    assert run.config_from_args({"agent": "slac", "slac_update_order": "released"}).learner.slac_update_order == \
        "released"
    assert run.config_from_args({"agent": "slac"}).learner.slac_update_order == "paper"
