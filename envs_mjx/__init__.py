"""act-jax: envs_mjx."""
