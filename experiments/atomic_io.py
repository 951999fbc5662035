"""Whole-or-nothing writes for the command lines: the helpers of `act_jax.atomic_io` (the library writes
its own outputs, checkpoints' manifests and training curves, with the same helpers)."""

from act_jax.atomic_io import (  # noqa: F401  (re-exported for the command lines)
  atomic_path,
  save_figure_atomic,
  save_npz_atomic,
  temporary_name,
  write_json_atomic,
  write_text_atomic,
)
