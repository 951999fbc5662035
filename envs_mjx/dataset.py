"""RLDS-style TFDS datasets of demonstrations (array_record files; TensorFlow is not needed).

Layout under an output directory DIR (a TFDS `data_dir`): DIR/aloha_demos/<task>/1.0.0/. Each example is an
episode: `steps` (observation/qpos, observation/qvel, observation/physics_qpos, optional
observation/images/<camera>, action, reward, reward_stage, discount, is_first, is_last, is_terminal) and
`episode_metadata` (task, seed, episode_index, init_object_poses, success, strict_success, max_reward).
TFDS writes into an `incomplete.*` folder and renames it when done, so a dataset that looks complete is.

Load it with `tfds.builder_from_directory(path).as_data_source()['train']` or `read_dataset(DIR)`.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import shutil
from typing import Iterable, Sequence

import numpy as np
import tensorflow_datasets as tfds

from act_jax.datasets import episodes as episodes_lib
from envs_mjx import constants as c

BUILDER_NAME = "aloha_demos"
VERSION = "1.0.0"


def _features(nq: int, n_objects: int, cameras: Sequence[str], image_size) -> tfds.features.FeaturesDict:
  obs = {
    "qpos": tfds.features.Tensor(shape=(c.STATE_DIM,), dtype=np.float32),
    "qvel": tfds.features.Tensor(shape=(c.STATE_DIM,), dtype=np.float32),
    "physics_qpos": tfds.features.Tensor(shape=(nq,), dtype=np.float32),
  }
  if cameras:
    h, w = image_size
    obs["images"] = {
      cam: tfds.features.Tensor(shape=(h, w, 3), dtype=np.uint8, encoding=tfds.features.Encoding.ZLIB)
      for cam in cameras
    }
  return tfds.features.FeaturesDict(
    {
      "steps": tfds.features.Dataset(
        {
          "observation": obs,
          "action": tfds.features.Tensor(shape=(c.STATE_DIM,), dtype=np.float32),
          "reward": np.float32,
          "reward_stage": np.int32,
          "discount": np.float32,
          "is_first": np.bool_,
          "is_last": np.bool_,
          "is_terminal": np.bool_,
        }
      ),
      "episode_metadata": {
        "task": tfds.features.Text(),
        "seed": np.int64,
        "episode_index": np.int64,
        "init_object_poses": tfds.features.Tensor(shape=(n_objects, 7), dtype=np.float32),
        "success": np.bool_,
        "strict_success": np.bool_,
        "max_reward": np.int32,
      },
    }
  )


class _Builder(tfds.core.GeneratorBasedBuilder):
  """Builds one task's dataset from in-memory episodes (set through `_episodes` before preparing)."""

  VERSION = tfds.core.Version(VERSION)
  BUILDER_CONFIGS = [tfds.core.BuilderConfig(name=t) for t in c.TASKS]
  name = BUILDER_NAME

  def __init__(self, *, episodes=None, spec=None, **kw):
    self._episodes = episodes
    self._spec = spec
    super().__init__(**kw)

  def _info(self) -> tfds.core.DatasetInfo:
    return tfds.core.DatasetInfo(
      builder=self,
      description="Scripted ALOHA demonstrations (act-jax).",
      features=_features(**self._spec),
      homepage=None,
    )

  def _split_generators(self, dl_manager):
    return {"train": self._generate_examples()}

  # TFDS prints "Downloading and preparing dataset Unknown size ..." and "... downloaded and prepared"
  # around every write; nothing is downloaded here (the episodes are in memory), so say nothing.
  def _log_download_bytes(self) -> None:
    pass

  def _log_download_done(self) -> None:
    pass

  def _generate_examples(self):
    for ep in self._episodes:
      yield int(ep["metadata"]["episode_index"]), _to_example(ep)


def _to_example(ep: dict) -> dict:
  t_len = ep["action"].shape[0]
  steps = []
  for t in range(t_len):
    obs = {"qpos": ep["qpos"][t], "qvel": ep["qvel"][t], "physics_qpos": ep["physics_qpos"][t]}
    if ep.get("images"):
      obs["images"] = {cam: img[t] for cam, img in ep["images"].items()}
    steps.append(
      {
        "observation": obs,
        "action": ep["action"][t],
        "reward": np.float32(ep["reward"][t]),
        "reward_stage": np.int32(ep["reward"][t]),
        "discount": np.float32(1.0),
        "is_first": t == 0,
        "is_last": t == t_len - 1,
        "is_terminal": False,
      }
    )
  m = ep["metadata"]
  return {
    "steps": steps,
    "episode_metadata": {
      "task": m["task"],
      "seed": int(m["seed"]),
      "episode_index": int(m["episode_index"]),
      "init_object_poses": np.asarray(m["init_object_poses"], np.float32),
      "success": bool(m["success"]),
      "strict_success": bool(m["strict_success"]),
      "max_reward": int(m["max_reward"]),
    },
  }


def dataset_dir(out_dir: str, task: str) -> str:
  return os.path.join(out_dir, BUILDER_NAME, task, VERSION)


# What experiments.collect writes in an output folder (besides BUILDER_NAME/<task>/...): the collection's
# manifest (written last, so its presence means complete), its summary, the per-batch progress of an
# unfinished run, and the folder's writer lock (act_jax.folder_lock.LOCK_NAME).
MANIFEST_NAME = ".act_jax_dataset.json"
PROGRESS_NAME = "_progress"
SUMMARY_NAME = "collect_summary.json"
LOCK_NAME = ".act_jax.lock"
_OWN_FILES = (MANIFEST_NAME, SUMMARY_NAME, LOCK_NAME)
# TFDS's download folder: `download_and_prepare` creates DATA_DIR/downloads/extracted (empty: this builder
# downloads nothing). write_dataset removes it when done; a write cut short (kill, Ctrl-C, a full disk)
# leaves it behind, and then it counts as the collection's own (only while it holds nothing else).
TFDS_DOWNLOADS = "downloads"
_TFDS_DOWNLOAD_CHILDREN = ("extracted", "manual")


def is_tfds_leftover(path: str) -> bool:
  """PATH is the `downloads` folder TFDS leaves in a data_dir: empty, or holding only its empty
  `extracted` / `manual` folders (no file: a folder of the user's, or with anything in it, is not)."""
  if (
    os.path.basename(os.path.normpath(path)) != TFDS_DOWNLOADS
    or os.path.islink(path)
    or not os.path.isdir(path)
  ):
    return False
  for child in os.listdir(path):
    sub = os.path.join(path, child)
    if (
      child not in _TFDS_DOWNLOAD_CHILDREN or os.path.islink(sub) or not os.path.isdir(sub) or os.listdir(sub)
    ):
      return False
  return True


def remove_tfds_leftovers(out_dir: str) -> None:
  """Removes the empty `downloads` folder TFDS leaves in OUT_DIR (os.rmdir: never a file)."""
  path = os.path.join(out_dir, TFDS_DOWNLOADS)
  if not is_tfds_leftover(path):
    return
  for child in os.listdir(path):
    os.rmdir(os.path.join(path, child))
  os.rmdir(path)


def _is_own_temporary(name: str, finals: Sequence[str]) -> bool:
  """A temporary name of one of FINALS (act_jax.atomic_io writes `<root>.tmp-<pid><ext>`)."""
  for final in finals:
    root, ext = os.path.splitext(final)
    if name.startswith(root + ".tmp-") and name.endswith(ext):
      return True
  return False


def foreign_entries(out_dir: str) -> list[str]:
  """Paths (relative to OUT_DIR) of what is in OUT_DIR that this project did not write there as a
  dataset folder: the files a replacement (`collect --overwrite`) must never delete. [] for a folder
  that is missing, empty or holds only a collection's files (TFDS's empty `downloads` folder of an
  interrupted write included, see is_tfds_leftover)."""
  if not os.path.isdir(out_dir):
    return []
  foreign = []
  for name in sorted(os.listdir(out_dir)):
    path = os.path.join(out_dir, name)
    if name in _OWN_FILES or _is_own_temporary(name, _OWN_FILES):
      continue
    if name == PROGRESS_NAME and os.path.isdir(path):
      continue
    if is_tfds_leftover(path):
      continue
    if name == BUILDER_NAME and os.path.isdir(path):
      for task in sorted(os.listdir(path)):
        tpath = os.path.join(path, task)
        if task == ".config":  # TFDS's builder metadata
          continue
        if task not in c.TASKS or not os.path.isdir(tpath):
          foreign.append(f"{name}/{task}")
          continue
        for child in sorted(os.listdir(tpath)):
          if not (child == VERSION or child.startswith("incomplete.")):
            foreign.append(f"{name}/{task}/{child}")
      continue
    foreign.append(name + ("/" if os.path.isdir(path) else ""))
  return foreign


def read_manifest(out_dir: str) -> dict | None:
  """The manifest experiments.collect wrote last into OUT_DIR, or None (no complete collection, or one
  written before manifests were kept)."""
  path = os.path.join(out_dir, MANIFEST_NAME)
  if not os.path.exists(path):
    return None
  return load_json(
    path,
    "it is experiments.collect's record of a complete collection: delete it and rerun the command "
    "(a dataset beside it stays readable; pass --overwrite to collect a new one)",
  )


def load_json(path: str, what_to_do: str):
  """The JSON value in PATH; a file that is not UTF-8 JSON (damaged, overwritten) is a ValueError naming
  PATH and ending in `what_to_do`."""
  with open(path, "rb") as f:
    raw = f.read()
  try:
    return json.loads(raw.decode("utf-8"))
  except UnicodeDecodeError as e:
    problem = f"byte {raw[e.start]:#04x} at offset {e.start} is not UTF-8 text"
  except json.JSONDecodeError as e:
    problem = f"not valid JSON: {e}"
  raise ValueError(f"{path} is damaged ({problem}); {what_to_do}.")


def holds_complete_dataset(out_dir: str) -> bool:
  """OUT_DIR holds a finished collection: its manifest, or (written before manifests were kept) a
  complete TFDS dataset with no unfinished run beside it."""
  if read_manifest(out_dir) is not None:
    return True
  has_dataset = bool(glob.glob(os.path.join(out_dir, BUILDER_NAME, "*", VERSION, "dataset_info.json")))
  return has_dataset and not os.path.isdir(os.path.join(out_dir, PROGRESS_NAME))


def write_dataset(
  out_dir: str, task: str, episodes: list[dict], *, cameras: Sequence[str] = (), overwrite: bool = False
) -> str:
  """Writes `episodes` (dicts of per-step arrays + 'metadata') as a TFDS dataset; returns its folder.

  Refuses to replace an existing dataset unless `overwrite`; the folder appears only once complete.
  """
  c.check_task(task)
  cameras = c.check_cameras(cameras)
  if not episodes:
    raise ValueError("no episodes to write: collect at least one demonstration")
  final = dataset_dir(out_dir, task)
  if os.path.exists(final):
    if not overwrite:
      raise FileExistsError(
        f"a dataset already exists at {final}: pass overwrite=True (--overwrite) to replace it"
      )
    shutil.rmtree(final)
  for stale in glob.glob(os.path.join(out_dir, BUILDER_NAME, task, "incomplete.*")):
    shutil.rmtree(stale, ignore_errors=True)  # left by an interrupted earlier write
  image_size = None
  if cameras:
    missing = [cam for cam in cameras if cam not in episodes[0].get("images", {})]
    if missing:
      raise ValueError(f"episodes carry no images for camera(s) {missing}")
    image_size = tuple(episodes[0]["images"][cameras[0]].shape[1:3])
  spec = dict(
    nq=int(episodes[0]["physics_qpos"].shape[-1]),
    n_objects=int(np.asarray(episodes[0]["metadata"]["init_object_poses"]).shape[0]),
    cameras=tuple(cameras),
    image_size=image_size,
  )
  builder = _Builder(episodes=episodes, spec=spec, config=task, data_dir=out_dir, file_format="array_record")
  was_shown = tfds.core.utils.tqdm_utils._active  # pylint: disable=protected-access
  tfds.display_progress_bar(False)  # TFDS's split/shuffle bars for an in-memory write of seconds
  try:
    builder.download_and_prepare(
      download_config=tfds.download.DownloadConfig(
        download_mode=tfds.download.GenerateMode.REUSE_DATASET_IF_EXISTS
      )
    )
  finally:
    tfds.display_progress_bar(was_shown)
  remove_tfds_leftovers(out_dir)
  return final


@dataclasses.dataclass
class Dataset:
  """An episodic dataset held as numpy arrays."""

  path: str
  task: str
  cameras: tuple[str, ...]
  image_size: tuple[int, int] | None
  episodes: list[dict]

  def __len__(self) -> int:
    return len(self.episodes)


def find_dataset(path: str) -> str:
  """The versioned dataset folder inside `path` (a collect --out folder, or the folder itself)."""
  if not os.path.exists(path):
    raise FileNotFoundError(f"no dataset at {path}: run `python -m experiments.collect --out={path}` first")
  if os.path.exists(os.path.join(path, "dataset_info.json")):
    return path
  found = sorted(glob.glob(os.path.join(path, BUILDER_NAME, "*", VERSION, "dataset_info.json")))
  if not found:
    partial = glob.glob(os.path.join(path, "_progress")) + glob.glob(
      os.path.join(path, BUILDER_NAME, "*", "incomplete.*")
    )
    hint = (
      " (an interrupted collection is there: rerun the same collect command to resume it)"
      if partial
      else ": run `python -m experiments.collect` to make one"
    )
    raise FileNotFoundError(f"no complete dataset in {path}{hint}")
  if len(found) > 1:
    raise ValueError(f"several datasets in {path}: pass one of {[os.path.dirname(f) for f in found]}")
  return os.path.dirname(found[0])


def _stack_steps(steps: Iterable[dict]) -> dict:
  steps = list(steps)
  obs = steps[0]["observation"]
  ep = {k: np.stack([s["observation"][k] for s in steps]) for k in ("qpos", "qvel", "physics_qpos")}
  ep["images"] = (
    {cam: np.stack([s["observation"]["images"][cam] for s in steps]) for cam in obs["images"]}
    if "images" in obs
    else {}
  )
  ep["action"] = np.stack([s["action"] for s in steps])
  ep["reward"] = np.array([s["reward_stage"] for s in steps], np.int32)
  for k in ("is_first", "is_last", "is_terminal"):
    ep[k] = np.array([s[k] for s in steps], bool)
  return ep


def read_dataset(path: str) -> Dataset:
  """Loads every episode of a dataset written by `write_dataset` into numpy arrays."""
  folder = find_dataset(path)
  redo = "collect the dataset again (python -m experiments.collect --overwrite)"
  for name in ("dataset_info.json", "features.json"):  # TFDS's own error names neither file
    if os.path.exists(os.path.join(folder, name)):
      load_json(os.path.join(folder, name), redo)
  try:
    builder = tfds.builder_from_directory(folder)
  except Exception as e:  # valid JSON that TFDS cannot parse (protobuf's ParseError, KeyError, ...)
    raise ValueError(
      f"the metadata of the dataset at {folder} (dataset_info.json, features.json) cannot be read "
      f"({type(e).__name__}: {str(e)[:200]}); {redo}"
    ) from e
  try:
    source = builder.as_data_source()["train"]
    n = len(source)
    episodes = []
    for i in range(n):
      ex = source[i]
      ep = _stack_steps(ex["steps"])
      meta = dict(ex["episode_metadata"])
      meta["task"] = meta["task"].decode() if isinstance(meta["task"], bytes) else meta["task"]
      ep["metadata"] = meta
      episodes.append(ep)
  except (RuntimeError, OSError, KeyError, IndexError, TypeError) as e:  # array_record's reader: RuntimeError
    raise ValueError(
      f"the dataset at {folder} cannot be read ({type(e).__name__}{': ' + str(e)[:200] if str(e) else ''}): "
      "a file of it is truncated or corrupt; collect it again (python -m experiments.collect --overwrite)"
    ) from e
  if n == 0:
    raise ValueError(f"the dataset at {folder} holds no episodes")
  episodes.sort(key=lambda e: int(e["metadata"]["episode_index"]))
  episodes_lib.check_finite(
    episodes,
    [
      f"episode {i} (episode_index {int(e['metadata']['episode_index'])}) of {folder}"
      for i, e in enumerate(episodes)
    ],
    redo,
  )
  obs_feat = builder.info.features["steps"]["observation"]
  cameras = tuple(obs_feat["images"].keys()) if "images" in obs_feat else ()
  image_size = tuple(obs_feat["images"][cameras[0]].shape[:2]) if cameras else None
  task = episodes[0]["metadata"]["task"]
  return Dataset(path=folder, task=task, cameras=cameras, image_size=image_size, episodes=episodes)
