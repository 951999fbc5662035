"""ACT training objective: masked L1 over the action chunk + kl_weight * KL(q(z | a, s) || N(0, I))."""

from __future__ import annotations

import jax.numpy as jnp


def kl_divergence(mu: jnp.ndarray, logvar: jnp.ndarray) -> jnp.ndarray:
  """KL(N(mu, exp(logvar)) || N(0, I)) summed over latent dims, averaged over the batch. mu, logvar (B, L)."""
  mu = mu.astype(jnp.float32)
  logvar = logvar.astype(jnp.float32)
  klds = -0.5 * (1.0 + logvar - jnp.square(mu) - jnp.exp(logvar))  # (B, L)
  return jnp.mean(jnp.sum(klds, axis=-1))


def act_loss(
  a_hat: jnp.ndarray,
  actions: jnp.ndarray,
  is_pad: jnp.ndarray | None,
  mu: jnp.ndarray | None,
  logvar: jnp.ndarray | None,
  kl_weight: float,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
  """The original ACT loss.

  Args:
    a_hat: (B, K, A) predicted chunk; actions: (B, K, A) target chunk (both normalised).
    is_pad: (B, K) bool, True at steps past the episode end; None = nothing padded.
    mu, logvar: (B, L) posterior of the style latent, or both None (no CVAE / inference): KL is 0.
    kl_weight: beta of the KL term (10 in the paper).
  Returns:
    (loss, {'l1', 'kl', 'loss'}) scalars, float32.

  L1 follows the original exactly: padded entries are zeroed and the MEAN IS TAKEN OVER ALL B*K*A entries,
  padded zeros included (``(all_l1 * ~is_pad.unsqueeze(-1)).mean()``), so chunks near the episode end
  weigh less; it is not a mean over the valid entries only. Padded steps are masked with a select, so even
  non-finite predictions there cannot leak into the loss.
  """
  if a_hat.shape != actions.shape or a_hat.ndim != 3:
    raise ValueError(f'act_loss: a_hat {a_hat.shape} and actions {actions.shape} must both be (B, K, A).')
  if is_pad is not None and is_pad.shape != a_hat.shape[:2]:
    raise ValueError(f'act_loss: is_pad must be (B, K) = {a_hat.shape[:2]}, got {is_pad.shape}.')
  if (mu is None) != (logvar is None):
    raise ValueError('act_loss: pass both mu and logvar, or neither.')
  all_l1 = jnp.abs(actions.astype(jnp.float32) - a_hat.astype(jnp.float32))  # (B, K, A)
  if is_pad is not None:
    all_l1 = jnp.where(is_pad.astype(bool)[..., None], 0.0, all_l1)
  l1 = jnp.mean(all_l1)
  kl = jnp.zeros((), jnp.float32) if mu is None else kl_divergence(mu, logvar)
  loss = l1 + jnp.asarray(kl_weight, jnp.float32) * kl
  return loss, {'l1': l1, 'kl': kl, 'loss': loss}
