"""act-jax: experiments/configs."""
