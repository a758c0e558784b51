"""benchmarks.report on constructed rows: the catalogue table and the grid matrices."""

import pytest

from benchmarks import report


def row(method, gripper, d, w, successes, n=10, sha="abc", device="cpu"):
    low, high = report.wilson(successes, n)
    return {
        "task": "pick_place", "robot": "franka", "object": "block", "platform_h": "0.0900",
        "gripper": gripper, "tcp_offset": f"{d:.4f}", "max_opening": f"{w:.4f}",
        "method": method, "episodes": str(n), "successes": str(successes),
        "success_rate": f"{successes / n:.4f}", "ci_low": f"{low:.4f}", "ci_high": f"{high:.4f}",
        "missed_grasp": str(n - successes), "collision": "0", "drop": "0", "spill": "0",
        "timeout": "0", "sim_error": "0", "qp_max_violation": "", "seed": "0",
        "checkpoint": "p@1", "git_sha": sha, "jax_version": "0", "device": device,
        "wall_s": "1.0",
    }  # fmt: skip


def test_catalogue_table_is_methods_by_grippers():
    rows = [row("dp", "G0", 0.1034, 0.08, 9), row("dp", "G1", 0.2134, 0.08, 0)]
    rows.append(row("dp_ap", "G0", 0.1034, 0.08, 10, sha="def", device="gpu"))
    md = report.markdown(rows)
    assert "| method | G0 | G1 |" in md
    assert "| dp | 90 [60, 98] (n=10) | 0 [0, 28] (n=10) |" in md
    assert "| dp_ap | 100 [72, 100] (n=10) |  |" in md
    assert "device cpu, gpu; git abc, def." in md  # every device and commit is named
    assert "dp/G1: missed_grasp 10" in md


def test_columns_where_the_oracle_fails_are_flagged():
    rows = [row("dp", g, 0.15, 0.085, 3) for g in ("G5", "G6")]
    rows += [row("oracle", "G5", 0.15, 0.085, 10), row("oracle", "G6", 0.23, 0.155, 4)]
    md = report.markdown(rows)
    assert "oracle) succeeds in under 50% of episodes on G6:" in md
    assert "G5:" not in md.split("oracle) succeeds")[1]
    # No flag when the oracle succeeds everywhere, or when there is no oracle row.
    assert "scripted expert" not in report.markdown(rows[:3])
    assert "scripted expert" not in report.markdown(rows[:2])


def test_grid_gets_one_matrix_per_method_widest_opening_first():
    grid = [(d, w) for d in (0.06, 0.08, 0.10) for w in (0.06, 0.12)]
    rows = [row(m, f"d{d:.3f}_w{w:.3f}", d, w, k % 11) for m in ("dp", "dp_ap")
            for k, (d, w) in enumerate(grid)]  # fmt: skip
    md = report.markdown(rows)
    assert md.count("rows max_opening (cm), columns tcp_offset d (cm)") == 2
    lines = md.splitlines()
    head = lines.index("| w \\ d | 6 | 8 | 10 |")
    # w = 12 cm first: grid indices 1, 3, 5 -> 1, 3, 5 successes of 10
    assert lines[head + 2] == "| 12.0 | 10 [2, 40] n=10 | 30 [11, 60] n=10 | 50 [24, 76] n=10 |"
    assert lines[head + 3].startswith("| 6.0 | 0 [0, 28] n=10 | 20 [6, 51] n=10 |")


def test_a_fine_grid_gets_headers_that_tell_its_columns_apart():
    rows = [row("dp", f"d{d:.4f}_w0.080", d, 0.08, 5) for d in (0.1, 0.1005, 0.1011)]
    assert "| w \\ d | 10.00 | 10.05 | 10.11 |" in report.markdown(rows)


@pytest.mark.parametrize("grid", [False, True])
def test_plot_writes_a_png(grid, tmp_path):
    if grid:
        rows = [row("dp", f"d{d}_w0.08", d, 0.08, 5) for d in (0.06, 0.1)]
    else:
        rows = [row("dp", "G0", 0.1034, 0.08, 5)]
    report.plot(rows, tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


def _report_main(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        report.main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1, err
    return err


def test_bad_csv_inputs_are_one_line_errors_that_write_nothing(tmp_path, capsys):
    folder = tmp_path / "sweep.csv"
    folder.mkdir()
    assert "is a directory, not a sweep CSV" in _report_main([folder], capsys)
    # Two rows of one cell (other counts): refused, naming the cell and both rows.
    twice = tmp_path / "twice.csv"
    twice.write_text(
        report.csv_text([row("dp", "G0", 0.1034, 0.08, 9), row("dp", "G0", 0.1, 0.08, 3)])
    )
    err = _report_main([twice], capsys)
    assert "rows 2 and 3 are the same cell (task=pick_place, robot=franka" in err
    assert "gripper=G0, method=dp)" in err
    # A field past the csv module's limit is a message, not a traceback.
    huge = tmp_path / "huge.csv"
    huge.write_text(",".join(report.FIELDS) + "\n" + "x" * 200_000 + "\n")
    assert "is not a readable CSV" in _report_main([huge], capsys)
    # The Markdown beside the CSV cannot be written: refused before anything is written.
    good = tmp_path / "good.csv"
    good.write_text(report.csv_text([row("dp", "G0", 0.1034, 0.08, 9)]))
    md, png = report.side_paths(good)
    md.mkdir()
    assert "exists and is not a writable file" in _report_main([good], capsys)
    assert not png.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "good.csv",
        "good.md",
        "huge.csv",
        "sweep.csv",
        "twice.csv",
    ]


def test_task_options_off_their_defaults_are_named(tmp_path):
    import dataclasses
    import json

    from envs.tasks import make_config

    csv_path = tmp_path / "sweep.csv"
    assert report.changed_options(csv_path) == {}  # no settings file
    config = dataclasses.asdict(make_config("pick_place", servo="hold", platform_h=0.22))
    settings = {"task": "pick_place", "robot": "franka", "task_config": config}
    csv_path.with_suffix(".json").write_text(json.dumps(settings))
    options = report.changed_options(csv_path)
    assert options == {"servo": "hold"}  # the platform is in the table's title
    md = report.markdown([row("dp", "G0", 0.1034, 0.08, 9)], options)
    assert "Task options other than the defaults: servo='hold'." in md
    del config["servo"]  # a file from before the servo option: its servos were hold
    csv_path.with_suffix(".json").write_text(json.dumps(settings))
    assert report.changed_options(csv_path) == {"servo": "hold"}
    config["servo"] = "cubic"
    csv_path.with_suffix(".json").write_text(json.dumps(settings))
    assert report.changed_options(csv_path) == {}
    assert "Task options" not in report.markdown([row("dp", "G0", 0.1034, 0.08, 9)])
