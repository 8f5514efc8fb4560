"""ambs_jax: a fast, faithful JAX/Flax reimplementation of AMBS (Chen & Pan, ICLR 2022)."""

__version__ = "0.1.0"
