"""The perf suite's caps from the last wall times (`benchmarks.perf.part_walls`)."""

import json

from benchmarks.perf import part_walls as pw

CARD = "NVIDIA H200"


def test_cap_is_the_default_until_a_part_is_recorded(tmp_path):
    walls = tmp_path / "walls.json"
    assert pw.cap(pw.read(walls), CARD, "physics16k", 240) == 240
    pw.record(walls, CARD, "physics16k", 133.0)
    assert json.loads(walls.read_text()) == {"nvidia-h200": {"physics16k": 133.0}}
    assert pw.cap(pw.read(walls), CARD, "physics16k", 240) == 260  # 1.5 x 133 + 60, rounded up
    assert pw.cap(pw.read(walls), "NVIDIA H100 80GB HBM3", "physics16k", 240) == 240
    assert pw.cap(pw.read(walls), CARD, "loop16k", 560) == 560


def test_merge_keeps_other_cards_and_takes_the_newer_walls(tmp_path):
    record, stage = tmp_path / "record.json", tmp_path / "stage.json"
    pw.record(record, "NVIDIA H100 80GB HBM3", "sweep", 150)
    pw.record(record, CARD, "loop16k", 400)
    pw.record(stage, CARD, "loop16k", 300)
    pw.record(stage, CARD, "edge16k", 90)
    merged = pw.merge(stage, record)
    assert merged == {
        "nvidia-h100-80gb-hbm3": {"sweep": 150.0},
        "nvidia-h200": {"edge16k": 90.0, "loop16k": 300.0},
    }
    assert json.loads(record.read_text()) == merged


def test_the_command_line(tmp_path, capsys):
    walls = tmp_path / "w.json"
    assert pw.main(["record", str(walls), CARD, "roofline", "40"]) == 0
    assert pw.main(["cap", CARD, "roofline", "120", "--walls", str(walls)]) == 0
    assert capsys.readouterr().out.strip() == "120"
    walls.write_text("[1, 2]")
    assert pw.main(["cap", CARD, "roofline", "120", "--walls", str(walls)]) == 2
    assert "is not a part-walls record" in capsys.readouterr().err
