"""benchmarks.sweep: the smoke sweep end to end on the shipped policies, resume, bad input.

One uninterrupted smoke sweep (the session fixture ``smoke`` of conftest, in-process; its
compiled programs are cached for the other runs), one killed in a subprocess after its first
batch and resumed, and the bad-input battery (exit 2, one line, no files).
"""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from conftest import SMOKE_LOG, run_main

from benchmarks import report, sweep
from benchmarks.sweep import parse_grid

REPO = Path(__file__).resolve().parents[1]
POLICIES = REPO / "results" / "policies"
SMOKE_CELLS = 2 * 4  # G0, G1 x dp, dp_ap, bc, oracle


def rows_without_wall(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def test_smoke_sweep_writes_a_valid_csv_table_and_plot(smoke):
    rows = report.read_rows(smoke)  # validates every row against the schema
    assert len(rows) == SMOKE_CELLS
    assert [r["method"] for r in rows] == ["dp", "dp", "dp_ap", "dp_ap", "bc", "bc"] + [
        "oracle"
    ] * 2
    assert {r["gripper"] for r in rows} == {"G0", "G1"}
    for r in rows:
        assert r["episodes"] == "3" and r["seed"] == "0" and r["device"] == "cpu"
        assert r["task"] == "pick_place" and r["platform_h"] == "0.0900"
        assert (r["qp_max_violation"] != "") == (r["method"] == "dp_ap")
        want = "expert" if r["method"] == "oracle" else "results/policies/pick_place/"
        assert r["checkpoint"].startswith(want)
    md, png = report.side_paths(smoke)
    assert "| dp_ap |" in md.read_text()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_sweep_compiles_one_program_for_all_methods(smoke):
    # dp, dp_ap, bc and the oracle: one policy rollout, no scripted rollout, one batch of 24
    compiled = [line for line in SMOKE_LOG if line.endswith("_rollout)")]
    assert compiled == ["compile jit(policy_rollout)"], SMOKE_LOG
    batches = [line for line in SMOKE_LOG if "episodes 24/24" in line]
    assert len(batches) == 1 and batches[0].startswith("diffusion+bc+oracle:"), SMOKE_LOG


def batch_groups(err: str, done: str) -> list[str]:
    """The programs (group names) of the progress lines that report ``done`` episodes."""
    return re.findall(rf"^([\w+]+): episodes {done} ", err, re.MULTILINE)


# The oracle's own program at batches of 3 (a cell's episodes): the per-kind, oracle-only and
# killed-sweep tests share it (in process, and through the compilation cache in the killed
# sweep's subprocess), and its cells are compared with the smoke sweep's (one batch of 24).
ORACLE_BATCH = ["--batch", "3"]


def test_per_kind_programs_give_the_same_cells(smoke, tmp_path, capsys):
    # a program of its own for bc and one of its own for the oracle, in batches of 3
    out = tmp_path / "per_kind.csv"
    argv = ["--config", "smoke", "--methods", "bc,oracle", "--programs", "per-kind"]
    assert run_main([*argv, *ORACLE_BATCH, "--out", out]) == 0
    batches = batch_groups(capsys.readouterr().err, "6/6")
    assert batches == ["bc", "oracle"], batches
    same = [r for r in rows_without_wall(smoke) if r["method"] in ("bc", "oracle")]
    assert rows_without_wall(out) == same


def test_an_oracle_only_sweep_runs_the_experts_own_program(smoke, tmp_path, capsys):
    # no policy loaded: the oracle's own program (cached by the test above)
    out = tmp_path / "oracle.csv"
    assert run_main(["--config", "smoke", "--methods", "oracle", *ORACLE_BATCH, "--out", out]) == 0
    batches = batch_groups(capsys.readouterr().err, "6/6")
    assert batches == ["oracle"], batches
    assert rows_without_wall(out) == [
        r for r in rows_without_wall(smoke) if r["method"] == "oracle"
    ]


def test_rerun_skips_finished_cells_and_same_seed_is_identical(smoke, tmp_path, capsys):
    before = smoke.read_bytes()
    assert run_main(["--config", "smoke", "--out", smoke]) == 0
    assert "all 8 cells are in" in capsys.readouterr().err
    assert smoke.read_bytes() == before
    again = tmp_path / "again.csv"
    assert run_main(["--config", "smoke", "--out", again, "--quiet"]) == 0
    assert rows_without_wall(again) == rows_without_wall(smoke)


def test_killed_sweep_resumes_to_the_uninterrupted_result(smoke, tmp_path):
    out = tmp_path / "killed.csv"
    # the oracle's two cells in two batches of 3 (the smoke sweep's 24 episodes are one
    # batch): the kill lands between them; the method does not matter to the resume
    args = ["--config", "smoke", "--methods", "oracle", *ORACLE_BATCH, "--out", str(out)]
    cmd = [sys.executable, "-m", "benchmarks.sweep", *args]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    seen = []
    guard = threading.Timer(600, proc.kill)  # a hung run ends the read below
    guard.start()
    try:  # killed as soon as it reports its first batch (written before it says so)
        for line in proc.stderr:
            seen.append(line)
            if "episodes 3/6" in line:
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        guard.cancel()
        proc.kill()
        proc.wait()
    assert any("episodes 3/6" in line for line in seen), "".join(seen)
    partial = report.read_rows(out)  # whatever the kill left is a valid CSV
    assert len(partial) == 1
    assert run_main([*args, "--quiet"]) == 0
    oracle = [r for r in rows_without_wall(smoke) if r["method"] == "oracle"]
    assert rows_without_wall(out) == oracle  # batches of 3 as of 24


def test_other_settings_on_an_existing_output_are_refused(smoke, capsys):
    before = smoke.read_bytes()
    assert run_main(["--config", "smoke", "--out", smoke, "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "with seed='0', not '1'" in err
    assert smoke.read_bytes() == before
    # The task config beside the CSV: another start pose (or episode length) is refused.
    settings = json.loads(sweep.settings_path(smoke).read_text())
    assert settings["task_config"]["start_pose"] == "tcp"
    assert settings["task_config"]["max_steps"] == 16
    assert run_main(["--config", "smoke", "--out", smoke, "--start-pose", "joint"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "start_pose='tcp', not 'joint'" in err
    assert run_main(["--config", "smoke", "--out", smoke, "--pad-contact", "edge"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pad_contact='box', not 'edge'" in err
    assert run_main(["--config", "smoke", "--out", smoke, "--option", "servo=hold"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "servo='cubic', not 'hold'" in err
    # A settings file from before the servo option: its cells ran with the hold servos.
    settings_file = sweep.settings_path(smoke)
    original = settings_file.read_text()
    del settings["task_config"]["servo"]
    settings_file.write_text(json.dumps(settings))
    try:
        assert run_main(["--config", "smoke", "--out", smoke]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "servo='hold', not 'cubic'" in err
    finally:
        settings_file.write_text(original)
    assert smoke.read_bytes() == before


def test_a_settings_file_from_before_a_new_field_still_resumes(smoke, tmp_path, capsys):
    out = tmp_path / "old.csv"
    out.write_bytes(smoke.read_bytes())
    settings = json.loads(sweep.settings_path(smoke).read_text())
    del settings["task_config"]["pad_contact"]  # written before the field existed
    sweep.settings_path(out).write_text(json.dumps(settings))
    assert run_main(["--config", "smoke", "--out", out]) == 0  # every cell is finished
    assert "all 8 cells are in" in capsys.readouterr().err
    assert out.read_bytes() == smoke.read_bytes()


BAD_INPUT = {
    "unknown task": (["--task", "juggle"], "unknown --task 'juggle'; known: pick_place"),
    "unknown gripper": (["--grippers", "G0,G9"], "unknown gripper 'G9'"),
    "unknown method": (["--methods", "dp,magic"], "known"),
    "malformed grid": (["--grid", "tcp_offset=0.06:0.24"], "start:stop:count"),
    "unknown grid field": (["--grid", "colour=1"], "--grid field 'colour' is unknown"),
    "grid out of range": (["--grid", "max_opening=0.3"], "max_opening=0.3 is out of range"),
    "huge grid": (
        ["--grid", "tcp_offset=0.06:0.24:1000,max_opening=0.06:0.12:1000"],
        "--grid gives 1000000 grippers: allowed at most 10000",
    ),
    "settings path is a directory": (["--out", "{jsondir}.csv"], "exists and is not a writable"),
    "negative seed": (["--seed", "-1"], "--seed=-1 is out of range: allowed integers [0, 2147"),
    "zero episodes": (["--episodes", "0"], "--episodes=0 is out of range"),
    "bad number": (["--episodes", "many"], "invalid int value"),
    "heavy gripper": (["--grippers", "G6"], "G6"),
    "missing checkpoint": (["--checkpoint", "{nowhere}"], "does not exist"),
    "not a checkpoint": (["--checkpoint", "{tmp}"], "is not a policy checkpoint"),
    "other task's policy": (
        ["--checkpoint", str(POLICIES / "push" / "diffusion")],
        "was trained on task 'push'",
    ),
    "bc as diffusion": (["--checkpoint", str(POLICIES / "pick_place" / "bc")], "is a bc policy"),
    "unwritable output": (["--out", "{file}/out.csv"], "is not writable"),
    "not a csv": (["--out", "{tmp}/out.txt"], "ending in .csv"),
    "platform on push": (["--task", "push", "--platform-h", "0.1"], "push has no platform"),
    "unknown start pose": (["--start-pose", "home"], "--start-pose 'home' is unknown; known: tcp"),
    "start pose on push": (
        ["--task", "push", "--start-pose", "home"],
        "--start-pose 'home' is unknown; known: grasped, tcp, joint",
    ),
    "push from above too short": (
        ["--task", "push", "--start-pose", "tcp"],
        "max_steps=16 is too short for start_pose='tcp'",
    ),
    "unknown pad contact": (["--pad-contact", "disc"], "--pad-contact 'disc' is unknown; known:"),
    "unknown backend": (["--backend", "mjx"], "--backend 'mjx' is unknown; known: jax, warp"),
    "unknown config": (["--config", "huge"], "unknown --config 'huge'"),
    "unknown option": (["--option", "colour=red"], "unknown pick_place option(s) ['colour']"),
    "unknown servo": (["--option", "servo=linear"], "servo='linear' is unknown: allowed hold"),
    "option without value": (["--option", "servo"], "--option 'servo' must look like KEY=VALUE"),
    "option twice": (["--option", "servo=hold", "--option", "servo=cubic"], "gives 'servo' twice"),
    "option for a flag": (["--option", "platform_h=0.1"], "--option platform_h: give it as"),
    "yaw out of range": (
        ["--task", "pour", "--option", "object_yaw=4"],
        "object_yaw=4 is out of range",
    ),
    "unknown programs": (
        ["--programs", "two"],
        "--programs 'two' is unknown; known: one, per-kind",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    (tmp_path / "settings.json").mkdir()  # where a sweep at settings.csv keeps its settings
    places = {"nowhere": tmp_path / "nowhere", "tmp": tmp_path, "file": tmp_path / "file"}
    places["jsondir"] = tmp_path / "settings"
    template, message = BAD_INPUT[case]
    argv = [a.format(**places) for a in template]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "out" / "sweep.csv")]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert run_main(["--config", "smoke", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_grid_values_and_wilson_intervals():
    cells = parse_grid("tcp_offset=0.06:0.24:10,max_opening=0.06:0.12:4")
    assert len(cells) == 40 and cells[0] == {"tcp_offset": 0.06, "max_opening": 0.06}
    assert cells[-1] == {"tcp_offset": 0.24, "max_opening": 0.12}
    assert parse_grid("mass=0.9") == [{"mass": 0.9}]
    # Wilson 95% (z = 1.96): 5/10 -> [0.2366, 0.7634]; 0/10 -> [0, 0.2775]
    assert report.wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert report.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)


def test_batches_split_the_sweep_evenly():
    from benchmarks.sweep import batch_size

    assert batch_size(4200, 4096) == 2100
    assert batch_size(8, 64) == 8
    assert batch_size(100, 100) == 100 and batch_size(101, 100) == 51


def test_every_reproduction_command_is_valid_input(tmp_path):
    from benchmarks import reproduce
    from benchmarks.sweep import _parser, build_spec

    for name in reproduce.EXPERIMENTS:
        sweep = reproduce.commands(name, 100, 0, tmp_path)[0]
        assert sweep[0] == "benchmarks.sweep"
        spec = build_spec(_parser().parse_args(sweep[1:]))  # validates, compiles nothing
        assert spec.episodes == 100 and len(spec.methods) >= 4
    assert not list(tmp_path.iterdir())


def test_a_fine_grid_names_every_point_and_refuses_points_that_would_merge(tmp_path):
    from benchmarks.sweep import _parser, build_spec

    argv = ["--grid", "tcp_offset=0.10:0.11:20", "--methods", "oracle"]
    spec = build_spec(_parser().parse_args([*argv, "--out", str(tmp_path / "fine.csv")]))
    names = [g.name for g in spec.grippers]
    assert len(set(names)) == 20, names
    assert names[:3] == ["d0.1000", "d0.1005", "d0.1011"] and names[-1] == "d0.1100"
    assert len({report.length(g.tcp_offset) for g in spec.grippers}) == 20  # 20 CSV keys
    # Points that stay equal after rounding, or that the CSV's 0.1 mm would merge: named.
    with pytest.raises(ValueError, match=r"gives 0\.1 twice \(grid values are rounded to 6"):
        parse_grid("tcp_offset=0.1:0.1000001:3")
    with pytest.raises(ValueError, match=r"the points 0\.1 and 0\.10004 are both 0\.1000 in the"):
        parse_grid("tcp_offset=0.1:0.10004:2,max_opening=0.08")
    with pytest.raises(ValueError, match="--grippers names G1 twice"):
        build_spec(
            _parser().parse_args(["--grippers", "G0,G1,G1", "--out", str(tmp_path / "x.csv")])
        )
    assert not list(tmp_path.iterdir())


def _shipped_experiments() -> list[str]:
    from benchmarks import reproduce

    return [n for n in reproduce.EXPERIMENTS if (REPO / "results" / "sweeps" / f"{n}.csv").exists()]


@pytest.mark.parametrize("name", _shipped_experiments())
def test_every_shipped_experiment_is_its_reproduction_command(name, tmp_path):
    """Each shipped experiment's sweep is `benchmarks.reproduce`'s command for it, whole: the
    command resumes the shipped file (settings, policies, episodes and seed agree) and has no
    cell left to run. So the servos, the pot's yaw and the policies a record names are the ones
    its command runs (today's defaults, or `reproduce.HOLD`'s)."""
    import shutil

    from benchmarks import reproduce
    from benchmarks.sweep import _parser, build_spec, cell_key, cells_of

    shipped = REPO / "results" / "sweeps" / f"{name}.csv"
    for path in (shipped, sweep.settings_path(shipped)):
        shutil.copy(path, tmp_path / path.name)
    spec = build_spec(_parser().parse_args(reproduce.commands(name, 100, 0, tmp_path)[0][1:]))
    rows = report.read_rows(tmp_path / f"{name}.csv")
    assert {report.row_key(r) for r in rows} == {cell_key(spec, c) for c in cells_of(spec)}
    if name.endswith("_vision"):
        assert {r["method"] for r in rows} == set(reproduce.TABLE_I.split(","))
    if name == "heatmap":  # the grid's 40 grippers keep their names
        assert len(rows) == len(spec.grippers) * len(spec.methods) == 160


def test_the_shipped_experiments_cover_the_paper():
    assert set(_shipped_experiments()) == set(
        "case1 case2 case3 case1_vision case2_vision case3_vision push_franka push_kuka "
        "pour_franka pour_kuka heatmap".split()
    )
