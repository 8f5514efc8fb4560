"""Typed configuration: every hyperparameter of the learner and of a training run.

`LearnerConfig` holds SPEC §0/§3 with the released AMBS code's values as defaults; `RunConfig` holds the
training-loop protocol of SPEC §4. Both are frozen (hashable) dataclasses, so a `LearnerConfig` can ride
along as static data of the jitted update. Nothing else in the library reads flags.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

LOSS_FORMS = ("official", "paper")


@dataclass(frozen=True)
class LearnerConfig:
    """SAC + AMBS hyperparameters (SPEC §0), defaults = the released code's run script."""

    # --- which maths -----------------------------------------------------------------
    loss_form: Literal["official", "paper"] = "official"
    """'official' reproduces the released code (compares with the paper's curves); 'paper' the printed equations."""

    # --- networks (SPEC §2) ---------------------------------------------------------------
    num_filters: int = 32
    num_conv_layers: int = 4
    reward_dim: int = 50  # |phi_r|
    dynamics_dim: int = 50  # |phi_d|
    hidden_dim: int = 1024  # critic and actor MLP width
    meta_hidden_dim: int = 50  # f_r, f_d width
    model_hidden_dim: int = 512  # dynamics model and reward decoder width
    layer_norm_eps: float = 1e-5  # PyTorch's default (Flax's is 1e-6)
    actor_log_std_min: float = -10.0
    actor_log_std_max: float = 2.0
    model_sigma_min: float = 1e-4
    model_sigma_max: float = 10.0
    actor_embedding_scale: float = 0.5  # the actor's own eta is frozen at zeros -> softmax = (0.5, 0.5)

    # --- optimisation (SPEC §0, §3) -----------------------------------------------------------
    discount: float = 0.99
    critic_lr: float = 5e-4
    encoder_lr: float = 5e-4  # the representation loss's own Adam on the encoder
    model_lr: float = 5e-4  # f_r, f_d, dynamics model, reward decoder
    actor_lr: float = 5e-4
    alpha_lr: float = 1e-4
    alpha_beta1: float = 0.5
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    init_temperature: float = 0.1
    target_entropy: float | None = None  # None -> -|A|
    grad_clip_norm: float = 40.0  # critic and actor
    critic_tau: float = 0.01  # Q heads
    encoder_tau: float = 0.05  # conv trunk, Dense+LN head and eta
    actor_update_every: int = 2
    target_update_every: int = 2
    representation_weight: float = 0.5  # official form: 0.5 * l(Theta) ...
    model_weight: float = 0.01  # ... + 0.01 * model loss, in one backward pass

    # --- augmentation --------------------------------------------------------------------------
    augment: bool = True
    crop_pad: int = 4

    @property
    def embedding_dim(self) -> int:
        return self.reward_dim + self.dynamics_dim

    def validate(self) -> "LearnerConfig":
        if self.loss_form not in LOSS_FORMS:
            raise ValueError(f"loss_form={self.loss_form!r} is not one of {LOSS_FORMS}")
        for name in ("discount",):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v} must lie in [0, 1]")
        for name in ("critic_tau", "encoder_tau"):
            v = getattr(self, name)
            if not 0.0 < v <= 1.0:
                raise ValueError(f"{name}={v} must lie in (0, 1]")
        for name in ("actor_update_every", "target_update_every", "reward_dim", "dynamics_dim", "hidden_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        return self

    def replace(self, **kw) -> "LearnerConfig":
        return dataclasses.replace(self, **kw)


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a (possibly nested) config dataclass."""
    return dataclasses.asdict(cfg)
