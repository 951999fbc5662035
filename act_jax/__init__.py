"""act-jax: act_jax."""
