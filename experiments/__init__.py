"""act-jax: experiments."""
