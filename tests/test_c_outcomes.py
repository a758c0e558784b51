"""benchmarks.tools.c_outcomes: one shipped-policy episode closed loop in C MuJoCo grasps and
places the block with the solver converged, its record says so, and bad input exits 2 with one
line and nothing written."""

import json

import pytest

from benchmarks.tools import c_outcomes


def run_main(argv):
    try:
        return c_outcomes.main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


@pytest.mark.parametrize(
    "case",
    [
        (["--method", "bc"], "--method"),
        (["--method", "dp3_ap"], "--method"),
        (["--gripper", "G6"], "--gripper"),
        (["--episodes", "0"], "--episodes"),
        (["--iterations", "0"], "--iterations"),
        (["--ls-iterations", "0"], "--ls-iterations"),
        (["--out", "{tmp}"], "--out"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, tmp_path, capsys):
    extra, needle = case
    argv = ["--out", tmp_path / "c.json", *[a.format(tmp=tmp_path) for a in extra]]
    assert run_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_the_shipped_policy_grasps_and_places_in_converged_c_mujoco(tmp_path):
    """Episode 0 of the sweep's `dp` cell on G0: the jaws close on the block (no miss before
    the lift), lift it and leave it at the platform's resting height; the record names the
    converged solver and the scenes' own."""
    out = tmp_path / "c.json"
    assert run_main(["--method", "dp", "--episodes", "1", "--out", out]) == 0
    doc = json.loads(out.read_text())
    (row,) = doc["rows"]
    assert row["finite"] and row["lifted_step"] is not None and row["placed"]
    assert row["missed_step"] is None or row["missed_step"] > row["lifted_step"]
    assert doc["summary"] == dict(
        episodes=1, missed_before_lift=0, lifted=1, placed=1, non_finite=0, missed_episodes=[]
    )
    assert (doc["solver_iterations"], doc["ls_iterations"]) == (100, 50)
    assert doc["scene_solver_iterations"] == [5, 8]
    assert doc["servo"] == "cubic" and doc["gripper"] == "G0"
