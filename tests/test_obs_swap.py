"""benchmarks.tools.obs_swap: a window that differs from another in one part is told apart by
that part's swap alone (same keys, same windows, same chunks), and bad input exits 2 with one
line, writing nothing."""

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.tools import obs_swap
from envs.tasks.base import OBS_FLANGE_ROT

REPO = Path(__file__).resolve().parents[1]
POLICY = REPO / "results" / "policies" / "push" / "above"
DATA = REPO / "results" / "datasets" / "push_g0_above" / "dataset.npz"


def run_main(argv):
    try:
        return obs_swap.main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


@pytest.fixture(scope="module")
def traces(tmp_path_factory):
    """A: the first 12 steps of a demonstration; B: the same with the tool rotation of
    another demonstration's steps."""
    root = tmp_path_factory.mktemp("traces")
    with np.load(DATA) as z:
        obs, ends = z["data/obs"], z["meta/episode_ends"]
    a = obs[:12][None].astype(np.float32)
    b = a.copy()
    b[0, :, OBS_FLANGE_ROT] = obs[ends[0] : ends[0] + 12, OBS_FLANGE_ROT]
    for name, x in (("a", a), ("b", b)):
        np.savez(root / f"{name}.npz", obs=x)
    return root


def test_only_the_part_that_differs_moves_the_chunks(traces, tmp_path, capsys):
    out = tmp_path / "swap.json"
    argv = ["--task", "push", "--gripper", "G1", "--policy", POLICY, "--step", 6]
    argv += ["--a", traces / "a.npz", "--b", traces / "b.npz", "--samples", 4]
    argv += ["--tilt-y", "0.2", "--out", out]
    assert run_main(argv) == 0
    doc = json.loads(out.read_text())
    rows = {r["variant"]: {k: v for k, v in r.items() if k != "variant"} for r in doc["rows"]}
    parts = ["flange_pos", "flange_rot6", "width", "object_pos", "object_rot6", "target"]
    assert list(rows) == [
        "A",
        "B",
        *[f"A with B's {p}" for p in parts],
        "A tilted +0.2 deg about y",
    ]
    for part in parts:
        same = rows["B"] if part == "flange_rot6" else rows["A"]
        assert rows[f"A with B's {part}"] == same, part
    assert rows["A"] != rows["B"]  # the rotations differ, and the policy reads them
    for r in rows.values():
        assert r["dz_min_m"] <= r["dz_mean_m"] <= r["dz_max_m"] and 0 <= r["closes"] <= 1
    assert doc["step"] == 6 and doc["adapt"] == "on" and "wrote" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--step", "0"], "--step"),
        (["--step", "12"], "--step"),
        (["--episode", "1"], "--episode"),
        (["--adapt", "maybe"], "--adapt"),
        (["--tilt-y", "up"], "--tilt-y"),
        (["--samples", "0"], "--samples"),
        (["--a", "{tmp}/none.npz"], "--a"),
        (["--out", "{tmp}/x.txt"], "--out"),
        (["--policy", "{tmp}"], "--policy"),
        (["--robot", "ur5"], "ur5"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    traces, tmp_path, capsys, extra, needle
):
    argv = ["--task", "push", "--gripper", "G1", "--policy", POLICY, "--step", "6"]
    argv += ["--a", traces / "a.npz", "--b", traces / "b.npz", "--out", tmp_path / "s.json"]
    argv += [str(a).format(tmp=tmp_path) for a in extra]
    assert run_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not list(tmp_path.iterdir())
