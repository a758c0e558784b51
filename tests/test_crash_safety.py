"""Crashes mid-write: a killed training run resumes to the same weights, and a disk that fills
up during a write leaves the previous file (or checkpoint) as it was, with nothing beside it.

Orbax writes a checkpoint step into ``<step>.orbax-checkpoint-tmp`` beside the steps and renames
it when every item is written. A kill is simulated in-process inside that write (its items
written, or none yet): the save raises, and the temporary folder is put back as it was at that
moment, which is what a killed process leaves (an exception lets `dpadapt_jax.checkpoint`
clean up; a kill does not). A full disk is ``OSError(ENOSPC)``: from ``os.write`` for
`dpadapt_jax.files.write_atomic` (which writes with it), from inside orbax's write for a
checkpoint.
"""

import errno
import os
import shutil
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from benchmarks import report
from dpadapt_jax import checkpoint, files
from dpadapt_jax import normalizer as nz
from dpadapt_jax.config import policy_config, train_config
from dpadapt_jax.data import save_dataset, two_mode_line_dataset
from dpadapt_jax.train import read_log, train

OBS, ACTION, ENDS, META = two_mode_line_dataset()
POLICY = policy_config("tiny", obs_dim=OBS.shape[1], action_dim=ACTION.shape[1])
# 40 steps, a checkpoint at 20 and 40: the shortest run with a checkpoint to resume from.
TRAIN = train_config(
    "tiny", total_steps=40, warmup_steps=5, checkpoint_every=20, log_every=10, batch_size=16
)
STEPS = TRAIN.total_steps
TMP = checkpoint.TMP_SUFFIX


class Killed(BaseException):
    """What the simulated kill raises (not an Exception: nothing on the way catches it)."""


def bits(tree) -> list[bytes]:
    return [np.asarray(leaf).tobytes() for leaf in jax.tree.leaves(tree)]


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return save_dataset(tmp_path_factory.mktemp("data") / "lines", OBS, ACTION, ENDS, META)


@pytest.fixture(scope="module")
def uninterrupted(dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "uninterrupted"
    return out, train(POLICY, TRAIN, dataset_dir, out, progress=False)


def _handler_save(monkeypatch, step: int, write_items: bool, then, keep: Path | None = None):
    """Orbax's write of ``step`` calls ``then`` (which raises) inside its temporary folder,
    after writing every item (``write_items``) or before writing any; the checkpoint folder
    as it is at that moment is copied to ``keep``."""
    real = ocp.CompositeCheckpointHandler.save

    def save(self, directory, *args, **kwargs):  # directory: orbax's own path type
        if not Path(directory).name.startswith(f"{step}{TMP}"):
            return real(self, directory, *args, **kwargs)
        if write_items:
            real(self, directory, *args, **kwargs)
        if keep is not None:
            shutil.copytree(Path(directory).parent, keep)
        then()

    monkeypatch.setattr(ocp.CompositeCheckpointHandler, "save", save)


@pytest.mark.parametrize(
    "step, write_items", [(STEPS, True), (STEPS, False), (TRAIN.checkpoint_every, True)]
)
def test_a_run_killed_mid_checkpoint_resumes_to_the_same_weights(
    step, write_items, uninterrupted, dataset_dir, tmp_path, monkeypatch
):
    full_out, full = uninterrupted
    out, kept = tmp_path / "killed", tmp_path / "at_the_kill"

    def kill():
        raise Killed

    _handler_save(monkeypatch, step, write_items, kill, kept)
    with pytest.raises(Killed):
        train(POLICY, TRAIN, dataset_dir, out, progress=False)
    monkeypatch.undo()
    # What the kill leaves: the checkpoints as they were, the half-written step among them.
    folder = checkpoint.checkpoint_dir(out)
    shutil.rmtree(folder)
    shutil.copytree(kept, folder)
    assert (folder / f"{step}{TMP}").is_dir()
    assert read_log(out)[-1]["step"] == step  # the log ran ahead of the checkpoint
    earlier = step - TRAIN.checkpoint_every or None
    assert checkpoint.latest_step(out) == earlier  # the half-written step is not taken
    if earlier is not None:
        assert checkpoint.read_meta(out)["train_config"]["total_steps"] == STEPS

    resumed = train(POLICY, TRAIN, dataset_dir, out, progress=False)  # the rerun
    assert int(resumed.step) == STEPS
    assert bits(resumed.ema_params) == bits(full.ema_params)  # bit for bit
    assert bits(resumed) == bits(full)  # parameters and optimizer state too
    assert bits(checkpoint.load_policy(out)[1]) == bits(checkpoint.load_policy(full_out)[1])
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        p.name for p in checkpoint.checkpoint_dir(full_out).iterdir()
    )  # the leftover is gone

    def timeless(log):
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in log]

    assert timeless(read_log(out)) == timeless(read_log(full_out))


def _full_disk(monkeypatch, target: str, room: int = 64):
    """``os.write`` as on a disk with ``room`` bytes left, for the temporary files of
    `files.write_atomic` whose target is named ``target`` (others write normally)."""
    real = os.write
    left = [room]

    def write(fd, data):
        name = Path(os.readlink(f"/proc/self/fd/{fd}")).name
        if not name.startswith(f".{target}."):
            return real(fd, data)
        if left[0] <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written = real(fd, bytes(data[: left[0]]))
        left[0] -= written
        return written

    monkeypatch.setattr(files.os, "write", write)


def _rows(successes: int) -> list[dict]:
    low, high = report.wilson(successes, 10)
    row = {f: "0" for f in report.FIELDS}
    row.update(task="pick_place", robot="franka", object="block", platform_h="0.0900")
    row.update(gripper="G0", tcp_offset="0.1034", max_opening="0.0800", method="dp")
    row.update(episodes="10", successes=str(successes), success_rate=f"{successes / 10:.4f}")
    row.update(ci_low=f"{low:.4f}", ci_high=f"{high:.4f}", missed_grasp=str(10 - successes))
    row.update(checkpoint="p@1", wall_s="1.0")
    return [row]


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names descriptors via /proc")
@pytest.mark.parametrize("full_at", ["sweep.csv", "sweep.md"])
def test_a_full_disk_leaves_the_previous_sweep_files_and_no_temporary(
    full_at, tmp_path, monkeypatch
):
    csv_path = tmp_path / "sweep.csv"
    old, new = _rows(3), _rows(7)
    report.write_all(csv_path, old)
    before = files_of(tmp_path)
    _full_disk(monkeypatch, full_at)
    with pytest.raises(OSError) as err:
        report.write_all(csv_path, new)  # CSV, then Markdown, then PNG, each atomically
    monkeypatch.undo()
    assert err.value.errno == errno.ENOSPC
    after = files_of(tmp_path)
    assert sorted(after) == ["sweep.csv", "sweep.md", "sweep.png"]  # no temporary file
    if full_at == "sweep.csv":
        assert after == before and report.read_rows(csv_path) == old
    else:  # the CSV was written in full before the disk filled up
        assert report.read_rows(csv_path) == new
        assert after["sweep.md"] == before["sweep.md"]
        assert after["sweep.png"] == before["sweep.png"]


def test_a_full_disk_mid_save_leaves_the_previous_checkpoint_and_no_temporary(
    uninterrupted, tmp_path, monkeypatch
):
    full_out, full = uninterrupted
    out = tmp_path / "run"
    first = TRAIN.checkpoint_every
    shutil.copytree(checkpoint.checkpoint_dir(full_out) / str(first), out / "checkpoints" / "20")
    folder = checkpoint.checkpoint_dir(out)
    before = files_of(folder)
    loaded = checkpoint.load_policy(out)

    def disk_full():
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    info = checkpoint.read_meta(out)["dataset"]
    normalizer = nz.fit_policy(OBS, ACTION)
    for write_items in (True, False):
        _handler_save(monkeypatch, STEPS, write_items, disk_full)
        with pytest.raises(OSError) as err:
            checkpoint.save(out, full, POLICY, TRAIN, normalizer, info)
        monkeypatch.undo()
        assert err.value.errno == errno.ENOSPC
        assert sorted(p.name for p in folder.iterdir()) == [str(first)]  # no temporary folder
        assert files_of(folder) == before and checkpoint.latest_step(out) == first
        again = checkpoint.load_policy(out)
        assert again[0] == loaded[0] and bits(again[1:]) == bits(loaded[1:])
    # With room again, the same save completes.
    assert checkpoint.save(out, full, POLICY, TRAIN, normalizer, info) == STEPS
    assert bits(checkpoint.load_policy(out)[1]) == bits(full.ema_params)
