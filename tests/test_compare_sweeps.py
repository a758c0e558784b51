"""benchmarks.tools.compare_sweeps: the statistics against published values, which cells it
calls moved, and bad input."""

import pytest
from test_report import row

from benchmarks import report
from benchmarks.tools import compare_sweeps as cs


def test_newcombe_interval_matches_the_published_example():
    # Newcombe (1998), Statistics in Medicine 17:873, example (a): 56/70 against 48/80, the
    # hybrid score interval (method 10) of the difference is 0.0524 to 0.3339.
    d, low, high = cs.newcombe(48, 80, 56, 70)
    assert d == pytest.approx(56 / 70 - 48 / 80)
    assert (low, high) == pytest.approx((0.0524, 0.3339), abs=5e-5)


def test_fisher_matches_the_tea_tasting_table():
    # 3 of 4 against 1 of 4: two-sided p = 34/70 (hypergeometric, all tables at least as extreme)
    assert cs.fisher_p(3, 4, 1, 4) == pytest.approx(34 / 70)
    assert cs.fisher_p(50, 100, 50, 100) == pytest.approx(1.0)


def _write(path, rows):
    path.write_text(report.csv_text(rows))
    return path


@pytest.fixture
def pair(tmp_path):
    before = [
        row("dp", "G0", 0.1034, 0.08, 90, n=100),
        row("dp", "G1", 0.2134, 0.08, 40, n=100),
        row("bc", "G0", 0.1034, 0.08, 70, n=100),
    ]
    after = [
        row("dp", "G0", 0.1034, 0.08, 88, n=100, sha="def"),  # within noise
        row("dp", "G1", 0.2134, 0.08, 75, n=100, sha="def"),  # moved
        row("oracle", "G0", 0.1034, 0.08, 100, n=100, sha="def"),
    ]
    return _write(tmp_path / "before.csv", before), _write(tmp_path / "after.csv", after)


def test_moved_cells_are_marked_and_counted(pair, tmp_path):
    out = tmp_path / "diff.md"
    assert cs.main([str(pair[0]), str(pair[1]), "--out", str(out)]) == 0
    md = out.read_text()
    lines = {line.split(" | ")[0]: line for line in md.splitlines() if line.startswith("| G")}
    assert "| no |" in lines["| G0, `dp`"] and "-2 [" in lines["| G0, `dp`"]
    assert "| **yes** |" in lines["| G1, `dp`"] and "+35 [" in lines["| G1, `dp`"]
    assert "missed_grasp 60 -> missed_grasp 25" in lines["| G1, `dp`"]
    assert "2 cells in both; 1 moved (p < 0.05); about 0.1 would by chance" in md
    assert "Only before: `bc` on G0." in md and "Only after: `oracle` on G0." in md
    assert "git abc" in md and "git def" in md
    # --check fails on a moved cell; a stricter alpha moves nothing
    assert cs.main([str(pair[0]), str(pair[1]), "--check"]) == 1
    assert cs.main([str(pair[0]), str(pair[1]), "--check", "--alpha", "1e-9"]) == 0


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--alpha", "1.5"], "--alpha 1.5: allowed 0 < alpha < 1"),
        (["--out", "diff.txt"], "expected a .md path"),
    ],
)
def test_bad_options_exit_2_and_write_nothing(pair, tmp_path, capsys, monkeypatch, extra, message):
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.iterdir())
    with pytest.raises(SystemExit) as err:
        cs.main([str(pair[0]), str(pair[1]), *extra])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert sorted(tmp_path.iterdir()) == before


def test_bad_files_exit_2(pair, tmp_path, capsys):
    other = _write(tmp_path / "other.csv", [row("dp", "G5", 0.15, 0.085, 3)])
    broken = tmp_path / "broken.csv"
    broken.write_text("not,a,sweep\n1,2,3\n")
    cases = [
        ([str(tmp_path / "missing.csv"), str(pair[1])], "before"),
        ([str(pair[0]), str(broken)], "not a sweep CSV"),
        ([str(pair[0]), str(other)], "have no cell in common"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as err:
            cs.main([*argv, "--out", str(tmp_path / "diff.md")])
        assert err.value.code == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "diff.md").exists()
