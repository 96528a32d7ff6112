"""foda_jax: Foresight Distribution Adjustment for off-policy RL, in JAX."""
