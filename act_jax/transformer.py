"""DETR-style post-norm transformer pieces used by ACT, plus its fixed position encodings.

Behaviour follows DETR/ACT (``detr/models/transformer.py``, ``position_encoding.py``):
- position embeddings are added to queries and keys (never values) at every attention of every layer;
- post-norm: x = LN(x + Dropout(SubLayer(x))); ReLU feed-forward; dropout also on attention weights
  (``nn.MultiheadAttention(dropout=...)``); LayerNorm eps 1e-5 (torch default);
- the encoder has no final LayerNorm, the decoder has one.
Shapes are batch-first: (B, L, D).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

LN_EPS = 1e-5

xavier_uniform = nn.initializers.xavier_uniform()
# torch.nn.Linear's default kernel init, kaiming_uniform(a=sqrt(5)) == U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
torch_linear_kernel = nn.initializers.variance_scaling(1.0 / 3.0, 'fan_in', 'uniform')
normal_embedding = nn.initializers.normal(stddev=1.0)  # torch.nn.Embedding default N(0, 1)


def torch_linear_bias(fan_in: int) -> Callable[..., jnp.ndarray]:
  """torch.nn.Linear / Conv2d default bias init U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
  bound = 1.0 / math.sqrt(fan_in)

  def init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jnp.ndarray:
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


def torch_dense(features: int, fan_in: int, *, name: str, dtype: Any, xavier: bool = False) -> nn.Dense:
  """A Dense layer initialised like torch.nn.Linear (or xavier kernel as DETR's _reset_parameters)."""
  return nn.Dense(
    features,
    kernel_init=xavier_uniform if xavier else torch_linear_kernel,
    bias_init=torch_linear_bias(fan_in),
    dtype=dtype,
    param_dtype=jnp.float32,
    name=name,
  )


def sine_position_embedding_2d(
  height: int, width: int, num_pos_feats: int, *, temperature: float = 10000.0, scale: float = 2 * math.pi
) -> np.ndarray:
  """DETR PositionEmbeddingSine(normalize=True) for one unmasked (height, width) feature map.

  Returns (height, width, 2 * num_pos_feats) float32: the first half encodes the row (y), the second the
  column (x); within each half channel 2i is sin and 2i+1 is cos of coord / temperature^(2*(i//2)/F), with
  coords 1..n normalised to (0, scale].
  """
  eps = 1e-6
  y = np.arange(1, height + 1, dtype=np.float32)
  x = np.arange(1, width + 1, dtype=np.float32)
  y = y / (y[-1] + eps) * scale
  x = x / (x[-1] + eps) * scale
  i = np.arange(num_pos_feats, dtype=np.float32)
  dim_t = np.float32(temperature) ** (2 * (i // 2) / num_pos_feats)

  def encode(c: np.ndarray) -> np.ndarray:
    a = c[:, None] / dim_t  # (n, F)
    out = np.empty_like(a)
    out[:, 0::2] = np.sin(a[:, 0::2])
    out[:, 1::2] = np.cos(a[:, 1::2])
    return out

  pos_y = np.broadcast_to(encode(y)[:, None, :], (height, width, num_pos_feats))
  pos_x = np.broadcast_to(encode(x)[None, :, :], (height, width, num_pos_feats))
  return np.concatenate([pos_y, pos_x], axis=-1).astype(np.float32)


def sinusoid_table(n_position: int, d_hid: int) -> np.ndarray:
  """1D sinusoid table (n_position, d_hid) of the CVAE encoder: even dims sin, odd dims cos of
  pos / 10000^(2*(j//2)/d_hid) (ACT's get_sinusoid_encoding_table, computed in float64)."""
  pos = np.arange(n_position, dtype=np.float64)[:, None]
  j = np.arange(d_hid)
  table = pos / np.power(10000.0, 2 * (j // 2) / d_hid)
  table[:, 0::2] = np.sin(table[:, 0::2])
  table[:, 1::2] = np.cos(table[:, 1::2])
  return table.astype(np.float32)


class MultiHeadAttention(nn.Module):
  """torch.nn.MultiheadAttention semantics: packed in-projection (xavier, zero bias), scaled dot product,
  dropout on the attention weights, output projection (zero bias).

  ``xavier_out`` picks the output-projection kernel init: xavier for DETR's transformer (its
  _reset_parameters re-inits every matrix), torch Linear default for the CVAE encoder.
  """

  dim: int
  num_heads: int
  dropout: float
  xavier_out: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(
    self,
    query: jnp.ndarray,
    key: jnp.ndarray,
    value: jnp.ndarray,
    key_padding_mask: jnp.ndarray | None,
    *,
    train: bool,
  ) -> jnp.ndarray:
    d, h = self.dim, self.num_heads
    if d % h:
      raise ValueError(f'hidden dim {d} is not divisible by the number of heads {h}.')
    w = self.param('in_proj_kernel', xavier_uniform, (d, 3 * d), jnp.float32).astype(self.dtype)
    b = self.param('in_proj_bias', nn.initializers.zeros, (3 * d,), jnp.float32).astype(self.dtype)
    q = query.astype(self.dtype) @ w[:, :d] + b[:d]  # (B, Lq, D)
    k = key.astype(self.dtype) @ w[:, d : 2 * d] + b[d : 2 * d]  # (B, Lk, D)
    v = value.astype(self.dtype) @ w[:, 2 * d :] + b[2 * d :]  # (B, Lk, D)
    split = lambda t: t.reshape(t.shape[:-1] + (h, d // h))
    q, k, v = split(q), split(k), split(v)  # (B, L, H, D/H)
    logits = jnp.einsum('bqhd,bkhd->bhqk', q * (1.0 / math.sqrt(d // h)), k).astype(jnp.float32)
    if key_padding_mask is not None:  # (B, Lk) True = padding, never attended to
      logits = jnp.where(key_padding_mask[:, None, None, :], jnp.finfo(jnp.float32).min, logits)
    weights = jax.nn.softmax(logits, axis=-1)  # (B, H, Lq, Lk)
    weights = nn.Dropout(self.dropout)(weights, deterministic=not train).astype(self.dtype)
    out = jnp.einsum('bhqk,bkhd->bqhd', weights, v).reshape(query.shape[:-1] + (d,))
    return nn.Dense(
      d,
      kernel_init=xavier_uniform if self.xavier_out else torch_linear_kernel,
      bias_init=nn.initializers.zeros,
      dtype=self.dtype,
      param_dtype=jnp.float32,
      name='out_proj',
    )(out)


def _layer_norm(name: str, dtype: Any) -> nn.LayerNorm:
  return nn.LayerNorm(epsilon=LN_EPS, dtype=dtype, param_dtype=jnp.float32, name=name)


class FeedForward(nn.Module):
  """linear1 (D -> F) - ReLU - dropout - linear2 (F -> D)."""

  dim: int
  dim_feedforward: int
  dropout: float
  xavier: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jnp.ndarray, *, train: bool) -> jnp.ndarray:
    y = torch_dense(self.dim_feedforward, self.dim, name='linear1', dtype=self.dtype, xavier=self.xavier)(x)
    y = nn.Dropout(self.dropout)(nn.relu(y), deterministic=not train)
    return torch_dense(self.dim, self.dim_feedforward, name='linear2', dtype=self.dtype, xavier=self.xavier)(
      y
    )


class EncoderLayer(nn.Module):
  """Post-norm self-attention layer; ``pos`` is added to queries and keys."""

  dim: int
  num_heads: int
  dim_feedforward: int
  dropout: float
  xavier: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(
    self, x: jnp.ndarray, pos: jnp.ndarray | None, key_padding_mask: jnp.ndarray | None, *, train: bool
  ) -> jnp.ndarray:
    drop = lambda t: nn.Dropout(self.dropout)(t, deterministic=not train)
    qk = x if pos is None else x + pos
    a = MultiHeadAttention(self.dim, self.num_heads, self.dropout, self.xavier, self.dtype, name='self_attn')(
      qk, qk, x, key_padding_mask, train=train
    )
    x = _layer_norm('norm1', self.dtype)(x + drop(a))
    f = FeedForward(self.dim, self.dim_feedforward, self.dropout, self.xavier, self.dtype, name='ffn')(
      x, train=train
    )
    return _layer_norm('norm2', self.dtype)(x + drop(f))


class DecoderLayer(nn.Module):
  """Post-norm decoder layer: self-attention over the chunk queries, cross-attention to the encoder memory,
  feed-forward. ``query_pos`` is added to the queries (and self-attention keys), ``pos`` to memory keys."""

  dim: int
  num_heads: int
  dim_feedforward: int
  dropout: float
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(
    self, tgt: jnp.ndarray, memory: jnp.ndarray, pos: jnp.ndarray, query_pos: jnp.ndarray, *, train: bool
  ) -> jnp.ndarray:
    drop = lambda t: nn.Dropout(self.dropout)(t, deterministic=not train)
    qk = tgt + query_pos
    a = MultiHeadAttention(self.dim, self.num_heads, self.dropout, True, self.dtype, name='self_attn')(
      qk, qk, tgt, None, train=train
    )
    tgt = _layer_norm('norm1', self.dtype)(tgt + drop(a))
    a = MultiHeadAttention(self.dim, self.num_heads, self.dropout, True, self.dtype, name='cross_attn')(
      tgt + query_pos, memory + pos, memory, None, train=train
    )
    tgt = _layer_norm('norm2', self.dtype)(tgt + drop(a))
    f = FeedForward(self.dim, self.dim_feedforward, self.dropout, True, self.dtype, name='ffn')(
      tgt, train=train
    )
    return _layer_norm('norm3', self.dtype)(tgt + drop(f))


class TransformerEncoder(nn.Module):
  """A stack of post-norm encoder layers without a final LayerNorm (DETR with pre_norm=False)."""

  num_layers: int
  dim: int
  num_heads: int
  dim_feedforward: int
  dropout: float
  xavier: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(
    self, x: jnp.ndarray, pos: jnp.ndarray | None, key_padding_mask: jnp.ndarray | None = None, *, train: bool
  ) -> jnp.ndarray:
    for i in range(self.num_layers):
      x = EncoderLayer(
        self.dim,
        self.num_heads,
        self.dim_feedforward,
        self.dropout,
        self.xavier,
        self.dtype,
        name=f'layer{i}',
      )(x, pos, key_padding_mask, train=train)
    return x


class TransformerDecoder(nn.Module):
  """A stack of post-norm decoder layers followed by a final LayerNorm; returns the LAST layer's output.

  The original (return_intermediate_dec=True, then ``[0]``) returns LayerNorm(first layer's output), so
  with its 7-layer config layers 2..7 never influenced the actions (tonyzhaozh/act issue 25). Here all
  ``num_layers`` layers are applied as intended; with 1 layer (the default) both are the same computation.
  """

  num_layers: int
  dim: int
  num_heads: int
  dim_feedforward: int
  dropout: float
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(
    self, tgt: jnp.ndarray, memory: jnp.ndarray, pos: jnp.ndarray, query_pos: jnp.ndarray, *, train: bool
  ) -> jnp.ndarray:
    for i in range(self.num_layers):
      tgt = DecoderLayer(
        self.dim, self.num_heads, self.dim_feedforward, self.dropout, self.dtype, name=f'layer{i}'
      )(tgt, memory, pos, query_pos, train=train)
    return _layer_norm('norm', self.dtype)(tgt)
