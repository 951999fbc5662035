"""Dataset round trip through TFDS and the collect command's bad-input and interruption handling."""

import json
import os

import numpy as np
import pytest
import tensorflow_datasets as tfds

from envs_mjx import collect
from envs_mjx import dataset
from envs_mjx import collection
from experiments.lib import cli
from experiments import collect as collect_cmd


def _fake_batch(n, t=6, nq=23, start=0, fail_every=0):
  """A small batch shaped like envs_mjx.collect output (for CLI logic tests that need no physics)."""
  rng = np.random.default_rng(start)
  strict = np.ones(n, bool)
  if fail_every:
    strict[::fail_every] = False
  return {
    "action": rng.normal(size=(n, t, 14)).astype(np.float32),
    "qpos": rng.normal(size=(n, t, 14)).astype(np.float32),
    "qvel": rng.normal(size=(n, t, 14)).astype(np.float32),
    "physics_qpos": rng.normal(size=(n, t, nq)).astype(np.float32),
    "reward": rng.integers(0, 5, size=(n, t)).astype(np.int32),
    "init_object_poses": rng.normal(size=(n, 1, 7)).astype(np.float32),
    "success": np.ones(n, bool),
    "strict_success": strict,
    "max_reward": np.full(n, 4, np.int32),
    "ee_success": np.ones(n, bool),
  }


def test_round_trip_through_tfds(tmp_path, capfd):
  batch = _fake_batch(3)
  eps = collect.split_episodes(batch, "transfer_cube", seed=7, start=10)
  folder = dataset.write_dataset(str(tmp_path), "transfer_cube", eps)
  out, err = capfd.readouterr()  # nothing is downloaded: no TFDS "Downloading and preparing" line
  assert "Downloading" not in out + err and "downloaded and prepared" not in out + err
  assert "Generating splits" not in out + err  # nor its progress bars for an in-memory write
  # Load with TFDS itself (no TensorFlow needed: array_record data source).
  src = tfds.builder_from_directory(folder).as_data_source()["train"]
  assert len(src) == 3
  by_index = {int(src[i]["episode_metadata"]["episode_index"]): src[i] for i in range(3)}
  ex = by_index[11]
  steps = list(ex["steps"])
  np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), batch["action"][1])
  np.testing.assert_array_equal(
    np.stack([s["observation"]["physics_qpos"] for s in steps]), batch["physics_qpos"][1]
  )
  assert steps[0]["is_first"] and steps[-1]["is_last"] and not steps[-1]["is_terminal"]
  assert int(ex["episode_metadata"]["seed"]) == 7
  # And with our reader.
  ds = dataset.read_dataset(str(tmp_path))
  assert ds.task == "transfer_cube" and ds.cameras == () and len(ds) == 3
  for i, ep in enumerate(ds.episodes):
    for k in ("action", "qpos", "qvel", "physics_qpos", "reward"):
      np.testing.assert_array_equal(ep[k], batch[k][i])
    np.testing.assert_array_equal(ep["metadata"]["init_object_poses"], batch["init_object_poses"][i])


def test_round_trip_with_images(tmp_path):
  eps = collect.split_episodes(_fake_batch(2, t=3), "transfer_cube", 0, 0)
  rng = np.random.default_rng(0)
  for e in eps:
    e["images"] = {"top": rng.integers(0, 255, (3, 8, 10, 3), dtype=np.uint8)}
  dataset.write_dataset(str(tmp_path), "transfer_cube", eps, cameras=("top",))
  ds = dataset.read_dataset(str(tmp_path))
  assert ds.cameras == ("top",) and ds.image_size == (8, 10)
  np.testing.assert_array_equal(ds.episodes[1]["images"]["top"], eps[1]["images"]["top"])


def test_existing_dataset_is_not_replaced_without_overwrite(tmp_path):
  eps = collect.split_episodes(_fake_batch(1), "transfer_cube", 0, 0)
  dataset.write_dataset(str(tmp_path), "transfer_cube", eps)
  with pytest.raises(FileExistsError, match="overwrite"):
    dataset.write_dataset(str(tmp_path), "transfer_cube", eps)
  dataset.write_dataset(str(tmp_path), "transfer_cube", eps, overwrite=True)


def test_missing_dataset_says_how_to_make_one(tmp_path):
  with pytest.raises(FileNotFoundError, match="experiments.collect"):
    dataset.read_dataset(str(tmp_path / "nope"))


@pytest.fixture
def fake_physics(monkeypatch):
  """Replaces the MJX collection by fake batches so the command's logic is tested quickly."""
  calls = []

  def fake_collect(task, seed, n, noise_scale=0.0, start=0, **_):
    calls.append(start)
    return _fake_batch(n, start=start, fail_every=4)

  monkeypatch.setattr(collect, "collect", fake_collect)
  return calls


def test_collect_keeps_only_verified_demos(tmp_path, fake_physics):
  out = str(tmp_path / "d")
  summary = collection.run("transfer_cube", num_envs=4, num_episodes=5, out=out, log=lambda *_: None)
  assert summary["episodes"] == 5 and summary["attempted"] == 8  # 3 of every 4 pass
  assert summary["strict_success_rate"] == pytest.approx(6 / 8)
  ds = dataset.read_dataset(out)
  assert [int(e["metadata"]["episode_index"]) for e in ds.episodes] == [1, 2, 3, 5, 6]
  assert all(e["metadata"]["strict_success"] for e in ds.episodes)
  assert not os.path.exists(os.path.join(out, "_progress"))


def test_interrupted_collection_resumes(tmp_path, fake_physics):
  out = str(tmp_path / "d")
  seen = []

  def interrupt_after_first_batch(msg):
    seen.append(msg)
    if msg.startswith("batch 0"):
      raise KeyboardInterrupt

  with pytest.raises(KeyboardInterrupt):
    collection.run("transfer_cube", 4, 6, out, log=interrupt_after_first_batch)
  with pytest.raises(FileNotFoundError, match="interrupted"):
    dataset.read_dataset(out)  # nothing that looks complete
  assert fake_physics == [0]
  log = []
  collection.run("transfer_cube", 4, 6, out, log=log.append)
  assert any("resuming" in m for m in log)
  assert fake_physics == [0, 4]  # batch 0 was not simulated again
  assert len(dataset.read_dataset(out)) == 6
  # Different settings on top of an interrupted run are refused.
  with pytest.raises(FileExistsError, match="overwrite"):
    collection.run("transfer_cube", 4, 6, out, log=log.append)


def test_interrupted_run_with_other_settings_is_refused(tmp_path, fake_physics):
  out = str(tmp_path / "d")
  with pytest.raises(KeyboardInterrupt):
    collection.run("transfer_cube", 4, 6, out, log=lambda m: (_ for _ in ()).throw(KeyboardInterrupt))
  with pytest.raises(ValueError, match="other settings"):
    collection.run("transfer_cube", 4, 6, out, seed=1, log=print)
  collection.run("transfer_cube", 4, 6, out, seed=1, overwrite=True, log=print)


def test_batch_size_follows_what_is_missing_and_the_cpu_cap():
  assert collection.batch_size_for(50, 512, "cpu") == 8  # CPU cap (envs_mjx/constants.py)
  assert collection.batch_size_for(50, 512, "gpu") == 64  # 50 / 0.8 = 63, whole 8-env chunks
  assert collection.batch_size_for(50, 32, "gpu") == 32
  assert collection.batch_size_for(3, 512, "gpu") == 8
  assert collection.batch_size_for(1, 2, "cpu") == 2


def test_many_envs_stop_once_enough_demos_passed(tmp_path, fake_physics):
  """--num_envs=512 for 10 demos on the CPU backend: 8-env batches until 10 passed, not 512 envs."""
  summary = collection.run("transfer_cube", 512, 10, str(tmp_path / "d"), log=lambda *_: None)
  assert fake_physics == [0, 8] and summary["attempted"] == 16 and summary["episodes"] == 10


def test_progress_lines_and_wall_time_across_an_interruption(tmp_path, fake_physics):
  out = str(tmp_path / "d")
  lines = []

  def interrupt_after_first_batch(msg):
    lines.append(msg)
    if msg.startswith("batch 0"):
      raise KeyboardInterrupt

  with pytest.raises(KeyboardInterrupt):
    collection.run("transfer_cube", 4, 6, out, log=interrupt_after_first_batch)
  assert lines[0].startswith("collecting 6 more verified transfer_cube demos in batches of 4 envs")
  assert lines[1].startswith("compiling the MJX collection program")
  assert "first batch" in lines[2] and "incl. compiling" in lines[2] and "ETA" in lines[2]
  # The earlier run's batch took 100 s (say): the summary's wall time covers it.
  (path,) = [
    os.path.join(out, "_progress", n)
    for n in os.listdir(os.path.join(out, "_progress"))
    if n.endswith(".npz")
  ]
  with np.load(path) as f:
    saved = {k: f[k] for k in f.files}
  assert saved["wall_s"] >= 0
  np.savez(path, **dict(saved, wall_s=np.float64(100.0)))
  lines.clear()
  summary = collection.run("transfer_cube", 4, 6, out, log=lines.append)
  assert "100 s so far" in lines[0] and summary["wall_s"] >= 100.0 > summary["wall_s_this_run"]
  batch_lines = [m for m in lines if m.startswith("batch ")]
  assert batch_lines[0].startswith("batch 1:")  # numbered across runs
  assert not any("nan" in m or " 0.0 demos/s" in m for m in lines)
  with open(os.path.join(out, "collect_summary.json")) as f:
    assert json.load(f)["wall_s"] == summary["wall_s"]


def test_non_empty_output_folder_is_refused(tmp_path, fake_physics):
  (tmp_path / "notes.txt").write_text("mine")
  with pytest.raises(FileExistsError, match="notes.txt.*choose another --out"):
    collection.run("transfer_cube", 4, 4, str(tmp_path), log=print)
  assert (tmp_path / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize(
  "args, message",
  [
    (["--task=pick_banana"], "unknown task"),
    (["--num_envs=0"], "must be positive"),
    (["--num_episodes=-3"], "must be positive"),
    (["--cameras=top,fisheye"], "unknown camera"),
    (["--image_size=big"], "bad image size"),
  ],
)
def test_command_line_rejects_bad_input(tmp_path, args, message):
  r = cli.run_captured(collect_cmd, [f"--out={tmp_path}/o", *args])
  assert r.returncode == 2, r.stderr
  assert message in r.stderr.strip().splitlines()[-1]
  assert not os.path.exists(tmp_path / "o")
