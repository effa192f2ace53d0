"""emma_jax: EMMA, the Embodied MultiModal Agent, in JAX/Flax."""

__version__ = "0.1.0"
