"""act_loss against hand-computed numpy values."""

import jax.numpy as jnp
import numpy as np
import pytest

from act_jax.losses import act_loss, kl_divergence


def _case(seed=0, b=3, k=6, a=4, latent=5):
  rng = np.random.default_rng(seed)
  a_hat = rng.normal(size=(b, k, a)).astype(np.float32)
  actions = rng.normal(size=(b, k, a)).astype(np.float32)
  is_pad = np.zeros((b, k), bool)
  is_pad[0, 4:] = True
  is_pad[2, 1:] = True
  mu = rng.normal(size=(b, latent)).astype(np.float32)
  logvar = rng.normal(size=(b, latent)).astype(np.float32) * 0.5
  return a_hat, actions, is_pad, mu, logvar


def test_masked_l1_and_kl_match_numpy():
  a_hat, actions, is_pad, mu, logvar = _case()
  loss, m = act_loss(a_hat, actions, is_pad, mu, logvar, kl_weight=10.0)
  # Hand computation, explicit loops: sum |diff| over valid entries / (B*K*A) (the original's mean
  # includes the masked zeros).
  b, k, a = a_hat.shape
  total = 0.0
  for i in range(b):
    for t in range(k):
      if not is_pad[i, t]:
        total += sum(abs(float(actions[i, t, j]) - float(a_hat[i, t, j])) for j in range(a))
  l1_ref = total / (b * k * a)
  kl_ref = 0.0
  for i in range(b):
    for j in range(mu.shape[1]):
      var = np.exp(float(logvar[i, j]))
      # KL(N(mu, var) || N(0, 1)) = 0.5 * (var + mu^2 - 1 - log var)
      kl_ref += 0.5 * (var + float(mu[i, j]) ** 2 - 1.0 - float(logvar[i, j]))
  kl_ref /= b
  np.testing.assert_allclose(float(m['l1']), l1_ref, rtol=1e-5)
  np.testing.assert_allclose(float(m['kl']), kl_ref, rtol=1e-5)
  np.testing.assert_allclose(float(loss), l1_ref + 10.0 * kl_ref, rtol=1e-5)
  assert float(m['loss']) == float(loss)
  # Not the mean over valid entries only.
  valid_mean = total / ((~is_pad).sum() * a)
  assert abs(float(m['l1']) - valid_mean) > 1e-3


def test_padded_steps_do_not_change_the_loss():
  a_hat, actions, is_pad, mu, logvar = _case(1)
  loss0, _ = act_loss(a_hat, actions, is_pad, mu, logvar, 10.0)
  perturbed = a_hat.copy()
  perturbed[is_pad] += 100.0
  loss1, _ = act_loss(perturbed, actions, is_pad, mu, logvar, 10.0)
  assert float(loss0) == float(loss1)
  perturbed[is_pad] = np.nan  # a select, not a multiply by zero
  loss2, _ = act_loss(perturbed, actions, is_pad, mu, logvar, 10.0)
  assert float(loss2) == float(loss0)
  # A valid step does matter.
  valid = perturbed.copy()
  valid[is_pad] = a_hat[is_pad]
  valid[1, 0, 0] = actions[1, 0, 0] + 10.0
  loss3, _ = act_loss(valid, actions, is_pad, mu, logvar, 10.0)
  assert float(loss3) > float(loss0)


def test_no_latent_gives_zero_kl_and_no_pad_mask_is_plain_mean():
  a_hat, actions, _, _, _ = _case(2)
  loss, m = act_loss(a_hat, actions, None, None, None, kl_weight=10.0)
  np.testing.assert_allclose(float(m['l1']), np.abs(a_hat - actions).mean(), rtol=1e-6)
  assert float(m['kl']) == 0.0
  assert float(loss) == float(m['l1'])


def test_kl_is_zero_at_the_prior():
  assert float(kl_divergence(jnp.zeros((4, 32)), jnp.zeros((4, 32)))) == 0.0


def test_bad_shapes_raise():
  a_hat, actions, is_pad, mu, logvar = _case(3)
  with pytest.raises(ValueError, match='a_hat'):
    act_loss(a_hat[:, :-1], actions, is_pad, mu, logvar, 10.0)
  with pytest.raises(ValueError, match='is_pad'):
    act_loss(a_hat, actions, is_pad[:, :-1], mu, logvar, 10.0)
  with pytest.raises(ValueError, match='both'):
    act_loss(a_hat, actions, is_pad, mu, None, 10.0)
