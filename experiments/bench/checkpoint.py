"""What the checkpoints' checksum manifests cost: a training loop's save with and without them.

  python -m experiments.bench checkpoint [--config=tiny|paper] [--saves=5] [--work=DIR]

Builds the config's real train state (ACT with its ResNet-18, AdamW moments), then saves it `--saves`
times through act_jax.checkpoint.Checkpointer as the training loop does (async orbax saves, two
`latest` kept), first without manifests (the baseline), then with them, in the same process and
folder. Prints the checkpoint's size, the seconds the loop is blocked per save and the seconds until
the save is on disk, both medians, and for the manifests the sha256 seconds per save and per restore
(verification), with their ratio to the baseline's save.
"""

from __future__ import annotations

import importlib
import os
import shutil
import statistics
import tempfile
import time

import jax
import numpy as np
from absl import flags

from act_jax import checkpoint as ckpt_lib
from act_jax import train as train_lib
from experiments.lib import cli


def _dir_bytes(path: str) -> int:
  return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs)


def _saves(work: str, state, meta, n: int, checksums: bool) -> dict:
  """Median seconds of n saves: blocked in save_latest (the loop's cost), until finished (wait), and
  of writing the manifest of a finished step (measured apart; it is part of the next save's call)."""
  shutil.rmtree(work, ignore_errors=True)
  ck = ckpt_lib.Checkpointer(work, checksums=checksums)
  blocked, total, manifest = [], [], []
  for i in range(n):
    step = i + 1
    ck.latest.wait_until_finished()  # the previous save is long done in a real loop: not counted
    ck._unhashed['latest'] = []  # pylint: disable=protected-access  (its manifest: timed below)
    t1 = time.perf_counter()
    ck.save_latest(step, state.replace(step=np.int32(step)), meta)
    t2 = time.perf_counter()
    ck.latest.wait_until_finished()
    t3 = time.perf_counter()
    blocked.append(t2 - t1)
    total.append(t3 - t1)
    if checksums:
      t4 = time.perf_counter()
      ckpt_lib.write_manifest(ck.step_dir('latest', step))
      manifest.append(time.perf_counter() - t4)
  size = _dir_bytes(ck.step_dir('latest', n))
  verify = None
  if checksums:
    t5 = time.perf_counter()
    assert ckpt_lib.verify_step(ck.step_dir('latest', n)) is None
    verify = time.perf_counter() - t5
  ck.close()
  med = statistics.median
  return {
    'blocked_s': med(blocked),
    'save_s': med(total),
    'manifest_s': med(manifest) if manifest else None,
    'verify_s': verify,
    'bytes': size,
  }


def define_flags() -> None:
  flags.DEFINE_enum('config', 'tiny', ['tiny', 'paper'], 'experiments/configs/<name>.py')
  flags.DEFINE_integer('saves', 5, 'saves per variant (medians are printed)')
  flags.DEFINE_string('work', None, 'folder for the checkpoints (default: a temp dir)')


def main(argv: list[str]) -> dict:
  cli.no_positional(argv)
  args = flags.FLAGS
  if args.saves < 1:
    raise ValueError(f'--saves must be >= 1, got {args.saves}.')
  config = importlib.import_module(f'experiments.configs.{args.config}').get_config()
  t = time.perf_counter()
  state = train_lib.create_train_state(config, jax.random.PRNGKey(0))
  print(
    f'{args.config}: {train_lib.count_params(state.params):,} params, state built in {time.perf_counter() - t:.0f} s'
  )
  meta = {'config': train_lib.config_to_json(config)}
  work = args.work or tempfile.mkdtemp(prefix='bench_checkpoint_')
  base = _saves(os.path.join(work, 'plain'), state, meta, args.saves, checksums=False)
  with_ = _saves(os.path.join(work, 'sha256'), state, meta, args.saves, checksums=True)
  print(f'checkpoint size: {with_["bytes"] / 2**20:.1f} MiB per step ({jax.devices()[0].device_kind})')
  print(
    f'baseline save (no manifest): blocked {base["blocked_s"]:.3f} s, on disk after {base["save_s"]:.3f} s'
  )
  print(
    f'with manifests:              blocked {with_["blocked_s"]:.3f} s, on disk after {with_["save_s"]:.3f} s'
  )
  print(
    f'sha256 manifest per save: {with_["manifest_s"]:.3f} s = {with_["manifest_s"] / base["save_s"]:.2f}x '
    f'the baseline save ({with_["bytes"] / 2**20 / with_["manifest_s"]:.0f} MiB/s); verification per '
    f'restore: {with_["verify_s"]:.3f} s'
  )
  if not args.work:
    shutil.rmtree(work, ignore_errors=True)
  return {'baseline': base, 'sha256': with_}


if __name__ == '__main__':
  cli.run(main, define_flags)
