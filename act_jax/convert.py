"""Converts a torchvision ResNet-18 state dict into the Flax backbone variables (no torch needed, no download).

Typical use, with ImageNet weights the user already has (e.g. torchvision's resnet18-f37072fd.pth):

    variables = init_params(config, rng, (480, 640))
    variables = load_backbone_weights(variables, '/path/to/resnet18-f37072fd.pth')

Layouts: torch convolutions are OIHW, Flax's are HWIO (NHWC activations). Batch-norm weight, bias,
running_mean, running_var become the 'frozen_bn' collection's scale, bias, mean, var. ``num_batches_tracked``
and the classifier (``fc.*``) are ignored; any other unknown key is an error (usually a wrong ``prefix``).

``.pth``/``.pt`` files are read with a small torch-free reader of torch.save's zip format (pickle + raw
little-endian storages); if torch happens to be installed it is used for files the reader cannot parse
(e.g. the legacy pre-1.6 format). ``.npz`` files and in-memory mappings of numpy arrays work too.
"""

from __future__ import annotations

import collections
import os
import pickle
import zipfile
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from act_jax.backbone import BLOCKS_PER_STAGE, FROZEN_BN_COLLECTION, RESNET18_STAGES

_BN_FIELDS = {'weight': 'scale', 'bias': 'bias', 'running_mean': 'mean', 'running_var': 'var'}
_IGNORED_SUFFIXES = ('num_batches_tracked',)
_IGNORED_PREFIXES = ('fc.',)

# torch storage class name -> numpy dtype of its raw little-endian bytes.
_STORAGE_DTYPES = {
  'FloatStorage': np.float32,
  'DoubleStorage': np.float64,
  'HalfStorage': np.float16,
  'LongStorage': np.int64,
  'IntStorage': np.int32,
  'ShortStorage': np.int16,
  'CharStorage': np.int8,
  'ByteStorage': np.uint8,
  'BoolStorage': np.bool_,
  'UntypedStorage': np.uint8,
}


# --------------------------------------------------------------------------------------- reading files
class _Storage:
  def __init__(self, array: np.ndarray):
    self.array = array


def _rebuild_tensor(storage: _Storage, offset: int, size: tuple, stride: tuple, *unused: Any) -> np.ndarray:
  flat = storage.array
  if len(size) == 0:
    return np.array(flat[offset])
  itemsize = flat.dtype.itemsize
  view = np.lib.stride_tricks.as_strided(
    flat[offset:], shape=tuple(size), strides=tuple(s * itemsize for s in stride)
  )
  return np.array(view)  # own the memory, contiguous


def _rebuild_parameter(data: np.ndarray, *unused: Any) -> np.ndarray:
  return data


class _TorchFreeUnpickler(pickle.Unpickler):
  """Unpickles torch.save's data.pkl with numpy arrays in place of tensors."""

  def __init__(self, file: Any, archive: zipfile.ZipFile, root: str):
    super().__init__(file)
    self._archive, self._root, self._storages = archive, root, {}

  def find_class(self, module: str, name: str) -> Any:
    if module == 'collections' and name == 'OrderedDict':
      return collections.OrderedDict
    if module == 'torch._utils' and name == '_rebuild_tensor_v2':
      return _rebuild_tensor
    if module == 'torch._utils' and name == '_rebuild_parameter':
      return _rebuild_parameter
    if module == 'torch' and name in _STORAGE_DTYPES:
      return name
    raise pickle.UnpicklingError(
      f'{module}.{name} is not a plain tensor state dict entry; save the model with '
      f'torch.save(model.state_dict(), path) or convert it to .npz with torch installed.'
    )

  def persistent_load(self, pid: Any) -> _Storage:
    if not (isinstance(pid, tuple) and pid and pid[0] == 'storage'):
      raise pickle.UnpicklingError(f'unsupported persistent id {pid!r} in torch file.')
    _, storage_type, key, _location, numel = pid
    if key not in self._storages:
      dtype = _STORAGE_DTYPES[storage_type]
      raw = self._archive.read(f'{self._root}/data/{key}')
      self._storages[key] = _Storage(np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder('<'))[:numel])
    return self._storages[key]


def read_torch_file(path: str) -> dict[str, np.ndarray]:
  """Reads a torch.save'd state dict (zip format, torch >= 1.6) into numpy arrays without torch."""
  if not zipfile.is_zipfile(path):
    try:
      import torch  # noqa: PLC0415  (optional dependency, not in pyproject)
    except ImportError:
      raise ValueError(
        f'{path} is not a zip-format torch file (legacy torch < 1.6 format?) and torch is '
        f'not installed: re-save it with a recent torch or export it to .npz.'
      ) from None
    sd = torch.load(path, map_location='cpu', weights_only=True)
    return {k: v.detach().cpu().numpy() for k, v in sd.items()}
  with zipfile.ZipFile(path) as archive:
    pkl = [n for n in archive.namelist() if n.endswith('/data.pkl') or n == 'data.pkl']
    if len(pkl) != 1:
      raise ValueError(f'{path}: expected one data.pkl in the torch zip archive, found {pkl}.')
    root = pkl[0][: -len('/data.pkl')] if '/' in pkl[0] else ''
    byteorder = f'{root}/byteorder' if root else 'byteorder'
    if byteorder in archive.namelist() and archive.read(byteorder).strip() != b'little':
      raise ValueError(f'{path}: big-endian torch files are not supported.')
    with archive.open(pkl[0]) as f:
      obj = _TorchFreeUnpickler(f, archive, root).load()
  if not isinstance(obj, Mapping):
    raise ValueError(f'{path} holds a {type(obj).__name__}, not a state dict (mapping of name -> tensor).')
  return dict(obj)


def load_state_dict(source: str | os.PathLike | Mapping[str, Any]) -> dict[str, np.ndarray]:
  """A state dict as numpy arrays from a .pth/.pt/.bin file, an .npz file or a mapping of arrays.

  A checkpoint that wraps its weights under a single 'state_dict' or 'model' entry is unwrapped."""
  if isinstance(source, Mapping):
    sd = dict(source)
  else:
    path = os.fspath(source)
    if not os.path.exists(path):
      raise ValueError(
        f'state dict file {path} does not exist (nothing is ever downloaded: pass the path '
        f'of a torchvision resnet18 .pth you have).'
      )
    if path.endswith('.npz'):
      with np.load(path) as z:
        sd = {k: z[k] for k in z.files}
    else:
      sd = read_torch_file(path)
  for wrapper in ('state_dict', 'model'):
    if set(sd) == {wrapper} and isinstance(sd[wrapper], Mapping):
      sd = dict(sd[wrapper])
  out = {}
  for k, v in sd.items():
    if hasattr(v, 'detach'):  # a torch tensor, when the caller has torch
      v = v.detach().cpu().numpy()
    out[str(k)] = np.asarray(v)
  return out


# --------------------------------------------------------------------------------------- key mapping
def resnet18_key_map(stages: int = 4) -> dict[str, tuple[str, tuple[str, ...], tuple[int, ...]]]:
  """torchvision key -> (collection, Flax path, expected torch shape) for the first ``stages`` stages."""
  table: dict[str, tuple[str, tuple[str, ...], tuple[int, ...]]] = {}

  def conv(torch_name: str, flax_path: tuple[str, ...], shape: tuple[int, ...]) -> None:
    table[f'{torch_name}.weight'] = ('params', flax_path + ('kernel',), shape)

  def bn(torch_name: str, flax_path: tuple[str, ...], c: int) -> None:
    for field, flax_field in _BN_FIELDS.items():
      table[f'{torch_name}.{field}'] = (FROZEN_BN_COLLECTION, flax_path + (flax_field,), (c,))

  conv('conv1', ('conv1',), (64, 3, 7, 7))
  bn('bn1', ('bn1',), 64)
  cin = 64
  for s, (width, stride) in enumerate(RESNET18_STAGES[:stages], start=1):
    for b in range(BLOCKS_PER_STAGE):
      t, f = f'layer{s}.{b}', f'layer{s}_{b}'
      block_in = cin if b == 0 else width
      conv(f'{t}.conv1', (f, 'conv1'), (width, block_in, 3, 3))
      bn(f'{t}.bn1', (f, 'bn1'), width)
      conv(f'{t}.conv2', (f, 'conv2'), (width, width, 3, 3))
      bn(f'{t}.bn2', (f, 'bn2'), width)
      if b == 0 and (stride != 1 or cin != width):
        conv(f'{t}.downsample.0', (f, 'downsample_conv'), (width, cin, 1, 1))
        bn(f'{t}.downsample.1', (f, 'downsample_bn'), width)
    cin = width
  return table


def _ignored(key: str, stages: int) -> bool:
  if key.endswith(_IGNORED_SUFFIXES) or key.startswith(_IGNORED_PREFIXES):
    return True
  return any(key.startswith(f'layer{s}.') for s in range(stages + 1, 5))


def convert_resnet18(
  source: str | os.PathLike | Mapping[str, Any], *, prefix: str = '', stages: int = 4
) -> dict[str, dict[str, Any]]:
  """torchvision ResNet-18 state dict -> {'params': ..., 'frozen_bn': ...} for ``ResNet18(stages)``.

  Args:
    source: path (.pth/.pt/.npz) or mapping of name -> array.
    prefix: only keys starting with it are used, with it removed (e.g. 'backbone.0.body.'); the others
      are ignored. With the default '' every key must be a torchvision resnet18 key.
    stages: convert only conv1/bn1 and layer1..layer{stages}; later stages' keys are then ignored.
  Raises:
    ValueError listing missing keys, keys with the wrong shape, or unknown keys.
  """
  if not 1 <= stages <= 4:
    raise ValueError(f'stages must be in 1..4, got {stages}.')
  sd = load_state_dict(source)
  if prefix:
    sd = {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}
    if not sd:
      raise ValueError(f'no key of the state dict starts with prefix {prefix!r}.')
  table = resnet18_key_map(stages)
  missing = sorted(k for k in table if k not in sd)
  unknown = sorted(k for k in sd if k not in table and not _ignored(k, stages))
  wrong = sorted(
    f'{k}: got {tuple(sd[k].shape)}, expected {table[k][2]}'
    for k in table
    if k in sd and tuple(sd[k].shape) != table[k][2]
  )
  problems = []
  if missing:
    problems.append(f'missing keys ({len(missing)}): {missing[:8]}{" ..." if len(missing) > 8 else ""}')
  if wrong:
    problems.append(f'wrong shapes ({len(wrong)}): {wrong[:8]}{" ..." if len(wrong) > 8 else ""}')
  if unknown:
    problems.append(
      f'unknown keys ({len(unknown)}): {unknown[:8]}{" ..." if len(unknown) > 8 else ""} '
      f'(not a torchvision resnet18 state dict, or pass prefix=...)'
    )
  if problems:
    raise ValueError('cannot convert ResNet-18 state dict: ' + '; '.join(problems))
  out: dict[str, dict[str, Any]] = {'params': {}, FROZEN_BN_COLLECTION: {}}
  for key, (collection, path, _shape) in table.items():
    value = np.asarray(sd[key], dtype=np.float32)
    if value.ndim == 4:
      value = value.transpose(2, 3, 1, 0)  # OIHW -> HWIO
    node = out[collection]
    for name in path[:-1]:
      node = node.setdefault(name, {})
    node[path[-1]] = value
  return out


def export_resnet18(backbone: Mapping[str, Any], *, stages: int = 4) -> dict[str, np.ndarray]:
  """The inverse of :func:`convert_resnet18`: a Flax backbone -> a torchvision-layout state dict.

  ``backbone`` is {'params': ..., 'frozen_bn': ...} of the ResNet18 module alone (e.g.
  ``variables[c]['backbone']`` for each collection c of an ACT model). Kernels go HWIO -> OIHW; every
  key of torchvision's resnet18 trunk is written (no ``fc``), so the result loads with
  ``convert_resnet18`` / ``config.backbone_weights`` and, through ``torch.from_numpy``, into torchvision.
  """
  out: dict[str, np.ndarray] = {}
  for key, (collection, path, shape) in resnet18_key_map(stages).items():
    node: Any = backbone.get(collection)
    for name in path:
      if not isinstance(node, Mapping) or name not in node:
        raise ValueError(
          f'backbone has no {collection}/{"/".join(path)} (for {key}); pass the '
          "ResNet18 module's own variables, e.g. variables['params']['backbone']."
        )
      node = node[name]
    value = np.asarray(node, dtype=np.float32)
    if value.ndim == 4:
      value = value.transpose(3, 2, 0, 1)  # HWIO -> OIHW
    if value.shape != shape:
      raise ValueError(f'{key}: got shape {value.shape}, expected {shape} for a ResNet-18.')
    out[key] = value
  return out


def load_backbone_weights(
  variables: Mapping[str, Any],
  source: str | os.PathLike | Mapping[str, Any],
  *,
  prefix: str = '',
  module: str = 'backbone',
) -> dict[str, Any]:
  """Returns a copy of ACT ``variables`` whose backbone conv kernels and frozen BN come from ``source``."""
  converted = convert_resnet18(source, prefix=prefix)
  new = {k: v for k, v in variables.items()}
  for collection in ('params', FROZEN_BN_COLLECTION):
    if collection not in variables or module not in variables[collection]:
      raise ValueError(f'variables have no {collection}/{module} subtree: pass init_params(...) output.')
    old = variables[collection][module]
    ref = jax.tree_util.tree_structure(old)
    got = jax.tree_util.tree_structure(converted[collection])
    if ref != got:
      raise ValueError(f'converted {collection} tree does not match the model backbone: {got} vs {ref}.')
    for a, b in zip(jax.tree_util.tree_leaves(old), jax.tree_util.tree_leaves(converted[collection])):
      if a.shape != b.shape:
        raise ValueError(f'converted backbone leaf shape {b.shape} does not match the model {a.shape}.')
    tree = dict(variables[collection])
    tree[module] = jax.tree_util.tree_map(jnp.asarray, converted[collection])
    new[collection] = tree
  return new
