"""Diffusion Policy's zarr replay buffers (`dpadapt_jax.data.save_zarr` / `load_zarr`):
a shipped dataset round-trips exactly, a store written the way Diffusion Policy writes one
(no meta of ours) trains through ``benchmarks.train``, and a store missing a key or with
altered arrays is refused by name."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dpadapt_jax import data as dd

zarr = pytest.importorskip("zarr")  # the zarr extra (in dev)
REPO = Path(__file__).resolve().parents[1]


def foreign_store(path, obs, action, ends, with_ends=True):
    """A replay buffer as Diffusion Policy's ReplayBuffer lays it out, and no attributes."""
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    data.create_array("obs", data=obs)
    data.create_array("action", data=action)
    if with_ends:
        meta.create_array("episode_ends", data=ends)
    return path


def test_a_shipped_dataset_round_trips_through_zarr(tmp_path):
    src = dd.load_dataset(REPO / "results" / "datasets" / "pick_place_g0_states")
    path = dd.save_zarr(
        tmp_path / "pp.zarr", src.obs, src.action, src.episode_ends, src.meta, src.qpos, src.qvel
    )
    back = dd.load_dataset(path)
    for name in ("obs", "action", "episode_ends", "qpos", "qvel"):
        np.testing.assert_array_equal(getattr(back, name), getattr(src, name))
    assert back.meta["task"] == "pick_place" and back.assumed == ()
    assert back.fingerprint == dd.arrays_sha256(src.obs, src.action, src.episode_ends)
    # zarr format 2, which Diffusion Policy's zarr 2 reads
    assert zarr.open_group(str(path), mode="r")["data/obs"].metadata.zarr_format == 2
    with pytest.raises(ValueError, match="exists: a zarr dataset is written once"):
        dd.save_zarr(path, src.obs, src.action, src.episode_ends, src.meta)
    # altered arrays no longer match the recorded fingerprint
    zarr.open_group(str(path), mode="r+")["data/action"][0, 0] = 9.0
    with pytest.raises(ValueError, match="do not match its dataset_sha256"):
        dd.load_dataset(path)


def test_a_store_without_episode_ends_is_refused_by_name(tmp_path):
    obs, action, ends, _ = dd.two_mode_line_dataset(num_episodes=2)
    path = foreign_store(tmp_path / "x.zarr", obs, action, ends, with_ends=False)
    with pytest.raises(ValueError, match="lacks meta/episode_ends"):
        dd.load_dataset(path, {"task": "t"})


def test_benchmarks_train_reads_a_diffusion_policy_store(tmp_path):
    obs, action, ends, _ = dd.two_mode_line_dataset(num_episodes=4)
    path = foreign_store(tmp_path / "lines.zarr", obs, action, ends.astype(np.int32))
    with pytest.raises(ValueError, match="has no .*'task'"):
        dd.load_dataset(path)
    cmd = [sys.executable, "-m", "benchmarks.train", "--task", "two_mode_lines"]
    cmd += ["--data", str(path), "--out", str(tmp_path / "run"), "--config", "tiny"]
    cmd += ["--policy", "bc", "--steps", "3", "--no-progress"]
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "has no code_version, control_hz, gripper, robot, seed, task: taking" in result.stderr
    assert "trained bc to step 3" in result.stdout
