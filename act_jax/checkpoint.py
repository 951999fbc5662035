"""Orbax checkpoints of ACT training: `latest` (resume) and `best` (lowest validation loss).

Layout of a workdir:
  checkpoints/latest/<step>/{state,meta}   last two saves, for resuming
  checkpoints/best/<step>/{state,meta}     the best validation loss so far
  config.json, norm_stats.json             beside them, for readers without orbax
`meta` (JSON) carries the config, the normalisation stats, the split and the losses.

Orbax writes each save into `<step>.orbax-checkpoint-tmp-*` and renames it when complete,
so a process killed mid-save leaves only a tmp directory that restore ignores; the
previous checkpoint stays intact.

Each finished step also carries `<step>/act_jax_sha256.json`: the sha256 and size of every file of the
step, written (atomically) after orbax has finalised the save, the step's last file. Restores verify it,
so bytes changed on disk afterwards (a bad disk, a partial copy, a stray write) are found instead of
restored silently: training moves a corrupt step to `checkpoints/corrupt/` and resumes from the
previous intact one, with a warning; `load_checkpoint` (evaluation) refuses a corrupt step.

A save that fails (a full disk, a folder made read-only or removed) is one CheckpointSaveError (an
OSError: one `error:` line from the command lines) that names the folder, the reason and, for a full
disk, the space a checkpoint needs; it is raised at the first failed save (orbax writes in the
background: `check_saves()`, called by training after every step, finds a failed save as soon as it
ends). The failed step's files are removed and the saves in flight are waited for before it is raised,
so the newest intact step stays the resume point and no background writer is left running. orbax's own
ERROR log records (each with its traceback, many per failed save) are kept off the console while a
Checkpointer is open: the error says it once.
"""

from __future__ import annotations

import errno
import glob
import hashlib
import json
import logging
import os
import re
import shutil
import sys
import time
from typing import Any, Mapping

import jax
import ml_collections
import orbax.checkpoint as ocp

from act_jax import atomic_io
from act_jax import data as data_lib

MANIFEST_NAME = 'act_jax_sha256.json'
_MANIFEST_FORMAT = 'act_jax.checkpoint_sha256/1'

# config fields that must agree for a checkpoint to be resumed with a config
_COMPAT_KEYS = ('model', 'data.image_height', 'data.image_width')
# Fields under those keys that change how the same parameters are computed with, not what they are:
# a checkpoint resumes across them (and older checkpoints, written before the field, lack it).
# (The top-level dropout_rng_impl is not under _COMPAT_KEYS, so it never blocks a resume: it changes
# the dropout masks' stream from then on, not what the parameters mean.)
_COMPAT_IGNORED = (
  'model.fold_frozen_bn',
  'model.stem_space_to_depth',
  'model.maxpool_impl',
  'model.stem_relu_after_pool',
  'model.conv_impl',
)


def _flatten(d: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
  out = {}
  for k, v in d.items():
    key = f'{prefix}{k}'
    if isinstance(v, Mapping):
      out.update(_flatten(v, key + '.'))
    else:
      out[key] = tuple(v) if isinstance(v, list) else v
  return out


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
  """'key: saved -> current' for every resume-relevant field that differs."""
  fs, fc = _flatten(saved), _flatten(current)
  keys = sorted(
    k
    for k in set(fs) | set(fc)
    if any(k == c or k.startswith(c + '.') for c in _COMPAT_KEYS) and k not in _COMPAT_IGNORED
  )
  return [
    f'{k}: {fs.get(k, "<missing>")!r} -> {fc.get(k, "<missing>")!r}'
    for k in keys
    if fs.get(k, '<missing>') != fc.get(k, '<missing>')
  ]


class CorruptCheckpointError(ValueError):
  """A checkpoint step's files do not match its checksum manifest."""


class CheckpointSaveError(OSError):
  """A checkpoint could not be written; the message says where, why and where a rerun resumes
  (`resume_step`; 0: none was saved)."""

  resume_step: int = 0


# An exception of a save that is the file system's doing, not a bug: an OSError, or the error text of
# tensorstore (orbax's writer), e.g. 'RESOURCE_EXHAUSTED: Error writing ...: No space left on device
# [os_error_code=28]'.
_IO_FAILURE = re.compile(
  r"RESOURCE_EXHAUSTED|PERMISSION_DENIED|NOT_FOUND|DATA_LOSS|UNAVAILABLE|os_error_code|\[Errno \d+\]"
)
_NO_SPACE = re.compile(r"No space left on device|Disk quota exceeded|os_error_code='?(28|122)\b")


def _chain(e: BaseException) -> list[BaseException]:
  out: list[BaseException] = []
  while e is not None and e not in out:
    out.append(e)
    e = e.__cause__ or e.__context__
  return out


def _is_io_failure(e: BaseException) -> bool:
  return any(isinstance(x, OSError) or _IO_FAILURE.search(str(x)) for x in _chain(e))


def _is_no_space(e: BaseException) -> bool:
  return any(
    (isinstance(x, OSError) and x.errno in (errno.ENOSPC, errno.EDQUOT)) or _NO_SPACE.search(str(x))
    for x in _chain(e)
  )


def _reason(e: BaseException) -> str:
  """The first line of the innermost message (tensorstore's carries the file), at most 300 characters."""
  for x in _chain(e):
    if isinstance(x, OSError) and x.strerror:
      return f'{x.strerror}{f" ({x.filename})" if x.filename else ""}'
  text = (str(e).strip().splitlines() or [type(e).__name__])[0]
  return text[:300]


def _mb(n: float) -> str:
  if n < 2**20:
    return f'{n / 2**10:.0f} kB'
  return f'{n / 2**20:.1f} MB' if n < 2**30 else f'{n / 2**30:.2f} GB'


def _dir_bytes(path: str) -> int:
  total = 0
  for root, _, files in os.walk(path):
    for f in files:
      try:
        total += os.path.getsize(os.path.join(root, f))
      except OSError:
        pass
  return total


def _tree_bytes(tree: Any) -> int:
  return int(sum(getattr(x, 'nbytes', 0) for x in jax.tree.leaves(tree)))


class _OrbaxErrorLogs(logging.Filter):
  """Keeps orbax's ERROR log records off the console while a Checkpointer is open (`open` counts them):
  a failed save logs one per background writer, each with its traceback, and CheckpointSaveError says
  it once. Records held back are in `held` (close() warns with the first when no error was raised)."""

  def __init__(self):
    super().__init__()
    self.open = 0
    self.held: list[str] = []

  def filter(self, record: logging.LogRecord) -> bool:
    if self.open > 0 and record.levelno >= logging.ERROR and f'{os.sep}orbax{os.sep}' in record.pathname:
      if len(self.held) < 100:
        self.held.append(record.getMessage().splitlines()[0][:300] if record.getMessage() else '')
      return False
    return True


_ORBAX_ERRORS = _OrbaxErrorLogs()
logging.getLogger('absl').addFilter(_ORBAX_ERRORS)  # orbax logs through absl.logging


def _step_files(step_dir: str) -> list[str]:
  """Paths (relative to STEP_DIR, '/'-separated, sorted) of the step's files, the manifest (and a
  temporary manifest left by a kill) excepted."""
  out = []
  for root, dirs, files in os.walk(step_dir):
    dirs.sort()
    for f in files:
      rel = os.path.relpath(os.path.join(root, f), step_dir).replace(os.sep, '/')
      if not rel.startswith('act_jax_sha256'):
        out.append(rel)
  return sorted(out)


def _sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, 'rb') as f:
    for block in iter(lambda: f.read(1 << 20), b''):
      h.update(block)
  return h.hexdigest()


def write_manifest(step_dir: str) -> dict:
  """Writes STEP_DIR/act_jax_sha256.json (sha256 and bytes of every file of the step) atomically;
  returns it. Call it once the step is final (orbax has renamed it from its tmp directory)."""
  files = {
    rel: {
      'sha256': _sha256(os.path.join(step_dir, rel)),
      'bytes': os.path.getsize(os.path.join(step_dir, rel)),
    }
    for rel in _step_files(step_dir)
  }
  manifest = {'format': _MANIFEST_FORMAT, 'files': files}
  atomic_io.write_json_atomic(os.path.join(step_dir, MANIFEST_NAME), manifest, indent=0)
  return manifest


def verify_step(step_dir: str) -> str | None:
  """None when STEP_DIR matches its manifest, 'unverified' when it has none (saved before manifests
  were kept, or the process ended between the save and its manifest), else what differs."""
  path = os.path.join(step_dir, MANIFEST_NAME)
  if not os.path.exists(path):
    return 'unverified'
  try:
    with open(path) as f:
      files = json.load(f)['files']
  except (OSError, ValueError, KeyError, TypeError) as e:
    return f'its checksum manifest {MANIFEST_NAME} is unreadable ({type(e).__name__})'
  present = set(_step_files(step_dir))
  missing = sorted(set(files) - present)
  if missing:
    return f'file(s) {", ".join(missing[:3])} missing'
  extra = sorted(present - set(files))
  if extra:
    return f'file(s) {", ".join(extra[:3])} not in its checksum manifest'
  for rel, want in files.items():
    full = os.path.join(step_dir, rel)
    if os.path.getsize(full) != want['bytes']:
      return f'{rel} has {os.path.getsize(full)} bytes, its manifest says {want["bytes"]}'
    if _sha256(full) != want['sha256']:
      return f'{rel} fails its sha256 check'
  return None


def _warn(msg: str) -> None:
  if jax.process_index() == 0:
    print(f'warning: {msg}', file=sys.stderr, flush=True)


class Checkpointer:
  """Two orbax CheckpointManagers under `workdir/checkpoints`, with a checksum manifest per step."""

  def __init__(self, workdir: str, *, keep_latest: int = 2, async_save: bool = True, checksums: bool = True):
    self.workdir = os.path.abspath(workdir)
    root = os.path.join(self.workdir, 'checkpoints')

    def mgr(name, keep):
      opts = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=True, enable_async_checkpointing=async_save
      )
      return ocp.CheckpointManager(os.path.join(root, name), options=opts, item_names=('state', 'meta'))

    self.root = root
    self.async_save = async_save
    self.checksums = checksums  # False only to measure what the manifests cost (experiments.bench checkpoint)
    self.latest = mgr('latest', keep_latest)
    self.best = mgr('best', 1)
    self._unhashed: dict[str, list[int]] = {'latest': [], 'best': []}  # saved steps without a manifest
    self._checked: set[str] = set()  # step directories verified (or warned about) by this object
    self._state_bytes = 0  # bytes of the last state saved (the space estimate when no step is on disk)
    self._closed = False
    _ORBAX_ERRORS.open += 1

  # ------------------------------------------------------------------ save
  def step_dir(self, which: str, step: int) -> str:
    return os.path.join(self.root, which, str(int(step)))

  def _write_manifests(self, which: str) -> None:
    """Manifests of `which`'s finished saves (orbax's next save waits for the previous one anyway, so
    finishing it here costs no extra wait); steps already deleted by max_to_keep are skipped. A failed
    save raises CheckpointSaveError (see _save_failed)."""
    mgr = self._mgr(which)
    try:
      mgr.wait_until_finished()
    except Exception as e:  # pylint: disable=broad-except
      self._save_failed(which, self._unhashed[which], e)
    self._hash_finished(which)

  def _hash_finished(self, which: str) -> None:
    for step in self._unhashed[which]:
      step_dir = self.step_dir(which, step)
      if self.checksums and jax.process_index() == 0 and os.path.isdir(step_dir):
        write_manifest(step_dir)
    self._unhashed[which] = []

  def _discard(self, which: str, steps) -> None:
    """Removes what failed saves of `steps` left (the step folder, orbax's tmp folders): their files are
    not to be trusted, and a rerun saves those steps again."""
    for step in steps:
      for path in [
        self.step_dir(which, step),
        *glob.glob(self.step_dir(which, step) + '.orbax-checkpoint-tmp*'),
      ]:
        if jax.process_index() == 0 and os.path.isdir(path):
          shutil.rmtree(path, ignore_errors=True)
    try:
      self._mgr(which).reload()
    except Exception:  # pylint: disable=broad-except  (a folder gone altogether: nothing to reload)
      pass

  def _settle(self) -> None:
    """Waits for every save in flight; a failed one is discarded without raising (the caller is raising
    an error already), a finished one gets its manifest."""
    for which in ('latest', 'best'):
      try:
        self._mgr(which).wait_until_finished()
      except Exception:  # pylint: disable=broad-except
        self._discard(which, self._unhashed[which])
        self._unhashed[which] = []
      try:
        self._hash_finished(which)
      except OSError:  # a full disk: the step stays unverified (restore warns)
        self._unhashed[which] = []

  def _save_failed(self, which: str, steps, e: BaseException) -> None:
    """Raises the error of failed saves of `steps` into `which`: CheckpointSaveError (the folder, the
    reason, for a full disk the space a checkpoint needs, and the step a rerun resumes from) when the file
    system failed, else `e` itself. The failed steps are removed and every other save in flight is waited
    for first."""
    steps = [int(s) for s in steps]
    self._unhashed[which] = []
    self._discard(which, steps)
    self._settle()
    _ORBAX_ERRORS.held.clear()
    if not _is_io_failure(e):
      raise e
    folder = os.path.join(self.root, which)
    what = f'the step-{max(steps)} checkpoint' if steps else 'a checkpoint'
    try:
      good = self.latest_step()
    except Exception:  # pylint: disable=broad-except
      good = None
    resume = (
      f'it resumes from step {good}, the last good checkpoint'
      if good is not None
      else 'it starts from step 0 (no checkpoint was saved)'
    )
    if _is_no_space(e):
      on_disk = [self.step_dir(w, s) for w in ('latest', 'best') for s in self._mgr(w).all_steps()]
      needed = max([self._state_bytes, *(_dir_bytes(d) for d in on_disk)])
      try:
        free = f'{_mb(shutil.disk_usage(self.root).free)} free there'
      except OSError:
        free = 'free space unknown'
      error = CheckpointSaveError(
        errno.ENOSPC,
        f'cannot save {what} in {folder}: no space left on device ({free}; a checkpoint needs about '
        f'{_mb(needed)}, twice that when a best checkpoint is saved at the same step). Free at least '
        f'{_mb(2 * needed)} there or train into another folder, then rerun the same command: {resume}.',
      )
    else:
      error = CheckpointSaveError(
        f'cannot save {what} in {folder}: {_reason(e)}. Fix that (or train into another folder), then '
        f'rerun the same command: {resume}.'
      )
    error.resume_step = int(good or 0)
    raise error from None

  def _save(self, which: str, step: int, state, meta: Mapping[str, Any]) -> None:
    self._write_manifests(which)
    tree = state.checkpoint_tree()
    self._state_bytes = _tree_bytes(tree)
    try:
      self._mgr(which).save(
        int(step),
        args=ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(dict(meta))),
      )
    except Exception as e:  # pylint: disable=broad-except
      self._save_failed(which, [int(step)], e)
    self._unhashed[which].append(int(step))
    if not self.async_save:
      self._write_manifests(which)

  def save_latest(self, step: int, state, meta: Mapping[str, Any]) -> None:
    self._save('latest', step, state, meta)

  def save_best(self, step: int, state, meta: Mapping[str, Any]) -> None:
    self._save('best', step, state, meta)

  def check_saves(self) -> None:
    """Raises CheckpointSaveError as soon as a save written in the background has failed; never waits
    for one still being written. A save found finished gets its manifest. Training calls it after every
    step, so that it stops at the first failed save instead of training on without a resume point."""
    for which in ('latest', 'best'):
      if self._unhashed[which] and not self._mgr(which).is_saving_in_progress():
        self._write_manifests(which)

  def wait(self) -> None:
    """Blocks until every save is on disk with its manifest."""
    self._write_manifests('latest')
    self._write_manifests('best')

  def close(self) -> None:
    """Waits for the saves (raising a failed one's error), then closes the managers."""
    if self._closed:
      return
    try:
      self.wait()
    finally:
      self._close_managers()
    if _ORBAX_ERRORS.held and _ORBAX_ERRORS.open == 0:
      _warn(f'orbax logged an error that did not fail a save or restore: {_ORBAX_ERRORS.held[0]}')
    if _ORBAX_ERRORS.open == 0:
      _ORBAX_ERRORS.held.clear()

  def abort(self) -> None:
    """close() after an error elsewhere: waits for the saves in flight without raising (a failed one is
    removed), then closes. No background writer is left to fail at interpreter exit."""
    if self._closed:
      return
    try:
      self._settle()
    finally:
      self._close_managers()

  def _close_managers(self) -> None:
    self._closed = True
    _ORBAX_ERRORS.open -= 1
    for mgr in (self.latest, self.best):
      try:
        mgr.close()
      except Exception:  # pylint: disable=broad-except  (their errors were raised or reported already)
        pass

  # ------------------------------------------------------------------ verification
  def _quarantine(self, which: str, step: int) -> str:
    """Moves a corrupt step out of the manager's folder (so it is neither restored nor in the way of a
    new save of that step) into checkpoints/corrupt/; returns where."""
    dst = os.path.join(self.root, 'corrupt', f'{which}-{step}-{time.strftime("%Y%m%d-%H%M%S")}')
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    shutil.move(self.step_dir(which, step), dst)
    self._mgr(which).reload()
    return dst

  def verify(self, which: str, step: int) -> None:
    """Raises CorruptCheckpointError when the step's files differ from its manifest (warns once when it
    has none)."""
    step_dir = self.step_dir(which, step)
    if step_dir in self._checked:
      return
    problem = verify_step(step_dir)
    if problem == 'unverified':
      _warn(
        f'checkpoint {step_dir} has no checksum manifest (saved before manifests were kept, or the '
        'process ended right after the save): using it unverified.'
      )
    elif problem is not None:
      raise CorruptCheckpointError(f'checkpoint {step_dir} (step {step}) is corrupt: {problem}.')
    self._checked.add(step_dir)

  def drop_corrupt_latest(self) -> int | None:
    """The newest intact `latest` step (None when there is no step); newer corrupt steps are moved to
    checkpoints/corrupt/ with a warning, so training resumes from the previous good step. Raises
    CorruptCheckpointError when every step was corrupt (a rerun then starts from step 0)."""
    mgr = self.latest
    mgr.reload()
    quarantined = []
    for step in sorted(mgr.all_steps(), reverse=True):
      try:
        self.verify('latest', step)
        return step
      except CorruptCheckpointError as e:
        dst = self._quarantine('latest', step)
        quarantined.append(dst)
        left = [s for s in mgr.all_steps() if s < step]
        if left:
          _warn(f'{e} Moved it to {dst}; resuming from step {max(left)}.')
        else:
          raise CorruptCheckpointError(
            f'{e} No intact checkpoint is left (moved the corrupt one(s) to {", ".join(quarantined)}): '
            'rerun to train from step 0, or put back an intact copy.'
          ) from None
    return None

  # ------------------------------------------------------------------ restore
  def latest_step(self) -> int | None:
    self.latest.reload()
    return self.latest.latest_step()

  def read_meta(self, which: str = 'latest', step: int | None = None) -> dict | None:
    mgr = self._mgr(which)
    mgr.reload()
    step = mgr.latest_step() if step is None else step
    if step is None:
      return None
    try:
      out = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    except Exception as e:  # pylint: disable=broad-except
      raise ValueError(self._corrupt_msg(which, step, e)) from e
    return dict(out['meta'])

  def check_compatible(self, config_json: Mapping[str, Any]) -> None:
    """Raises ValueError when the workdir's checkpoints were trained with another model config."""
    self.drop_corrupt_latest()
    meta = self.read_meta('latest')
    if meta is None:
      return
    diffs = config_differences(meta.get('config', {}), config_json)
    if diffs:
      raise ValueError(
        f'workdir {self.workdir!r} holds checkpoints of a different config, so it cannot be '
        f'resumed with this one ({"; ".join(diffs[:8])}{" ..." if len(diffs) > 8 else ""}). '
        'Use a new --workdir, or pass the config it was trained with (see its config.json).'
      )

  def restore_latest(self, target_state) -> tuple[Any, dict] | None:
    """(state, meta) of the newest intact latest checkpoint (a corrupt newer one is set aside with a
    warning), or None when there is none."""
    step = self.drop_corrupt_latest()
    if step is None:
      return None
    return self.restore(target_state, 'latest', step)

  def restore(self, target_state, which: str = 'latest', step: int | None = None):
    mgr = self._mgr(which)
    mgr.reload()
    step = mgr.latest_step() if step is None else step
    if step is None:
      raise ValueError(f'no {which!r} checkpoint in {self.workdir!r}; train first.')
    self.verify(which, step)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target_state.checkpoint_tree())
    try:
      out = mgr.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
      )
    except Exception as e:  # pylint: disable=broad-except
      raise ValueError(self._corrupt_msg(which, step, e)) from e
    return target_state.replace_from_tree(out['state']), dict(out['meta'])

  def _mgr(self, which: str):
    if which not in ('latest', 'best'):
      raise ValueError(f"which must be 'latest' or 'best', got {which!r}.")
    return self.latest if which == 'latest' else self.best

  def _corrupt_msg(self, which, step, e) -> str:
    path = os.path.join(self.workdir, 'checkpoints', which, str(step))
    return (
      f'checkpoint {path!r} is corrupt or incompatible with this config '
      f'({type(e).__name__}: {str(e)[:300]}). Delete that step directory to fall back to an '
      'earlier checkpoint, or start a new --workdir.'
    )


def load_checkpoint(workdir: str, which: str = 'best', step: int | None = None) -> dict:
  """Reads a trained policy without a target state (for evaluation).

  Returns {'params', 'model_state', 'step', 'config' (ConfigDict), 'norm_stats' (NormStats),
  'meta'}. Arrays come back as orbax restores them without a target.
  """
  if not os.path.isdir(os.path.join(workdir, 'checkpoints')):
    raise ValueError(
      f'{workdir!r} holds no checkpoints/ directory; train with '
      '`python -m experiments.train --workdir=...` first.'
    )
  ckpt = Checkpointer(workdir, async_save=False)
  try:
    mgr = ckpt._mgr(which)  # pylint: disable=protected-access
    step = mgr.latest_step() if step is None else step
    if step is None:
      raise ValueError(
        f'no {which!r} checkpoint in {workdir!r}; train with `python -m experiments.train` first.'
      )
    if os.path.isdir(ckpt.step_dir(which, step)):
      try:
        ckpt.verify(which, step)
      except CorruptCheckpointError as e:
        saved = {w: sorted(ckpt._mgr(w).all_steps()) for w in ('latest', 'best')}  # pylint: disable=protected-access
        raise CorruptCheckpointError(
          f'{e} Refusing to use it; pick another checkpoint with --which/--step (latest steps '
          f'{saved["latest"]}, best steps {saved["best"]}) or train again.'
        ) from None
    try:
      out = mgr.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore())
      )
    except Exception as e:  # pylint: disable=broad-except
      raise ValueError(ckpt._corrupt_msg(which, step, e)) from e  # pylint: disable=protected-access
  finally:
    ckpt.close()
  meta = dict(out['meta'])
  tree = out['state']
  return {
    'params': tree['params'],
    'model_state': tree.get('model_state') or {},
    'step': int(tree['step']),
    'config': ml_collections.ConfigDict(meta['config']),
    'norm_stats': data_lib.NormStats.from_dict(meta['norm_stats']),
    'meta': meta,
  }
