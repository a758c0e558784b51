"""benchmarks.collect: bad input is one line on stderr, exit 2, nothing written; a real run
writes a dataset that round-trips through `dpadapt_jax.data` and equals the library's
collection.

The real run is push on G0 with 3 episodes: the same environment signature and batch as
test_experts.py, so the suite compiles that program once.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import envs
from benchmarks.collect import main
from dpadapt_jax.data import REQUIRED_META, load_dataset
from envs.demonstrations import collect_demonstrations
from envs.tasks import outcomes as oc

REPO = Path(__file__).resolve().parents[1]
EPISODES = 3


def run_main(argv):
    try:
        return main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


def _argv(out, **changes):
    args = {"--task": "push", "--robot": "franka", "--gripper": "G0", "--episodes": EPISODES}
    args.update(changes)
    argv = [x for k, v in args.items() if v is not None for x in (k, v)]
    return [*argv, "--out", out, "--no-progress"]


# Changed arguments -> expected message; {tmp} is the test's temporary directory.
BAD_INPUT = {
    "unknown task": ({"--task": "stack"}, "unknown --task 'stack'; known: pick_place, pour, push"),
    "unknown robot": ({"--robot": "ur5"}, "unknown --robot 'ur5'; known: franka, kuka"),
    "unknown gripper": ({"--gripper": "G9"}, "unknown --gripper 'G9'; known: G0, G1"),
    "G6 on the Franka": ({"--gripper": "G6"}, "G6 mass=2.3 kg is too heavy for franka"),
    "no episodes": ({"--episodes": 0}, "--episodes=0 is out of range: allowed integers [1, 1000"),
    "negative episodes": ({"--episodes": -3}, "--episodes=-3 is out of range"),
    "bad episodes": ({"--episodes": "many"}, "invalid int value"),
    "missing argument": ({"--robot": None}, "the following arguments are required: --robot"),
    "bad option": ({"--option": "platform_h=0.2"}, "unknown push option(s) ['platform_h']"),
    "bad option value": ({"--option": "push_distance=2"}, "push_distance=2 is out of range"),
    "tail past max_steps": ({"--tail": 41}, "--tail=41 is out of range: allowed integers [0, 40]"),
    "negative tail": ({"--tail": -1}, "--tail=-1 is out of range"),
    "negative seed": ({"--seed": -1}, "--seed=-1 is out of range: allowed integers [0, 2147"),
    "seed past 2^31": ({"--seed": 2**32 + 5}, "--seed=4294967301 is out of range"),
    "too many episodes": ({"--episodes": 99999999999}, "allowed integers [1, 100000]"),
    "option of the wrong type": ({"--option": "collision_force=abc"}, "collision_force='abc'"),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_arguments_exit_2_with_one_line_and_write_nothing(case, tmp_path, capsys):
    changes, message = BAD_INPUT[case]
    out = tmp_path / "data"
    assert run_main(_argv(out, **changes)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not out.exists()


def test_existing_or_unwritable_out_is_refused(tmp_path, capsys):
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cases = {
        full: "exists and is not empty",
        blocker: "exists and is not a directory",
        blocker / "sub": "is not writable",
        Path("/proc/dpadapt_collect_test/out"): "is not writable",
    }
    for out, message in cases.items():
        assert run_main(_argv(out)) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (out, err)
    assert sorted(p.name for p in full.iterdir()) == ["keep.txt"]
    assert blocker.read_text() == "not a directory"


def test_entry_point_exits_2_on_bad_input(tmp_path):
    out = tmp_path / "data"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.collect", *map(str, _argv(out, **{"--robot": "ur5"}))],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "unknown --robot" in proc.stderr, proc.stderr
    assert not out.exists()


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "push_g0"
    return out, run_main(_argv(out, **{"--seed": 7}))


def test_collect_writes_a_dataset_that_round_trips(collected):
    out, code = collected
    assert code == 0
    data = load_dataset(out)
    for key in REQUIRED_META:
        assert key in data.meta
    meta = data.meta
    assert (meta["task"], meta["robot"], meta["gripper"], meta["seed"]) == (
        "push",
        "franka",
        "G0",
        7,
    )
    assert meta["control_hz"] == 10 and meta["code_version"]
    assert meta["obs_layout"]["flange_z"] == [2, 3] and meta["obs_layout"]["width"] == [9, 10]
    assert sum(meta["outcomes"].values()) == EPISODES
    assert data.obs.shape[1] == 22 and data.action.shape[1] == 7
    assert data.episode_ends.size == meta["episodes_kept"] == meta["outcomes"]["success"]
    # The library run with the same seed gives the same arrays (the CLI only wires).
    env = envs.load("push", robot="franka", gripper="G0")
    again = collect_demonstrations(env, EPISODES, seed=7, progress=False)
    np.testing.assert_array_equal(again.obs, data.obs)
    np.testing.assert_array_equal(again.action, data.action)
    np.testing.assert_array_equal(again.episode_ends, data.episode_ends)
    # Each kept episode ends at its deciding step: every kept one is a success here.
    assert np.all(again.outcomes[again.kept] == oc.SUCCESS)
    np.testing.assert_array_equal(np.diff(np.r_[0, data.episode_ends]), again.lengths[again.kept])


def test_tail_keeps_steps_past_the_decision_with_the_physics_running(collected):
    out, code = collected
    assert code == 0
    base = load_dataset(out)
    env = envs.load("push", robot="franka", gripper="G0")
    tail = collect_demonstrations(env, EPISODES, seed=7, progress=False, tail=5)
    # The same episodes are decided at the same steps, and agree up to there ...
    lengths = tail.lengths[tail.kept]
    np.testing.assert_array_equal(lengths, np.diff(np.r_[0, base.episode_ends]))
    kept = np.minimum(lengths + 5, env.max_steps)
    np.testing.assert_array_equal(np.diff(np.r_[0, tail.episode_ends]), kept)
    starts, base_starts = np.r_[0, tail.episode_ends[:-1]], np.r_[0, base.episode_ends[:-1]]
    for first, n, k, base_first in zip(starts, lengths, kept, base_starts, strict=True):
        np.testing.assert_array_equal(
            tail.obs[first : first + n], base.obs[base_first : base_first + n]
        )
        # ... and after it the state moves on: a frozen episode would repeat its last row.
        after = tail.obs[first + n : first + k]
        assert after.shape[0] == k - n > 0
        assert np.any(after != tail.obs[first + n - 1])


def test_collect_prints_the_summary_last(tmp_path, capsys):
    out = tmp_path / "push_g0"
    assert run_main(_argv(out, **{"--seed": 7})) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-8].startswith("success_rate=") and lines[-8].endswith(f"episodes={EPISODES}")
    rate = float(lines[-8].split()[0].split("=")[1])
    counts = dict(line.split("=") for line in lines[-7:])
    assert list(counts) == list(oc.OUTCOMES)
    assert sum(int(v) for v in counts.values()) == EPISODES
    assert rate == pytest.approx(int(counts["success"]) / EPISODES, abs=1e-4)
    assert json.loads((out / "meta.json").read_text())["success_rate"] == pytest.approx(
        rate, abs=1e-4
    )


def test_collect_writes_a_zarr_replay_buffer_of_the_same_demonstrations(collected, tmp_path):
    pytest.importorskip("zarr")
    out, code = collected
    assert code == 0
    store = tmp_path / "push_g0.zarr"
    assert run_main([*_argv(store, **{"--seed": 7}), "--format", "zarr"]) == 0
    npz, zarr_ds = load_dataset(out), load_dataset(store)
    for name in ("obs", "action", "episode_ends", "qpos", "qvel"):
        np.testing.assert_array_equal(getattr(zarr_ds, name), getattr(npz, name))
    assert zarr_ds.meta["task"] == "push" and zarr_ds.meta["seed"] == 7 and zarr_ds.assumed == ()


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"--format": "hdf5"}, "--format 'hdf5' is unknown; known: npz, zarr"),
        ({"--format": "zarr"}, "a zarr replay buffer's name ends in .zarr"),
    ],
)
def test_bad_formats_exit_2(changes, message, tmp_path, capsys):
    assert run_main(_argv(tmp_path / "out", **changes)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()
