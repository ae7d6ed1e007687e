"""skylight_jax: lander flyover + rover reconnaissance of planetary point features in JAX."""

__version__ = "0.1.0"
