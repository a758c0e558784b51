"""benchmarks.train: bad input is one line on stderr, exit code 2, nothing written."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.train import main
from dpadapt_jax.data import save_dataset, two_mode_line_dataset

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    obs, action, ends, meta = two_mode_line_dataset(num_episodes=4)
    return save_dataset(tmp_path_factory.mktemp("data") / "lines", obs, action, ends, meta)


def run_main(argv):
    try:
        return main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


# argv with placeholders {data} (a valid dataset), {corrupt}, {nowhere}; the message expected.
BAD_INPUT = {
    "missing dataset": (["--data", "{nowhere}"], "does not exist"),
    "corrupt dataset": (["--data", "{corrupt}"], "lacks required keys"),
    "unknown config": (["--data", "{data}", "--config", "huge"], "known: tiny, small, default"),
    "unknown policy": (["--data", "{data}", "--policy", "gan"], "known: diffusion, bc"),
    "wrong task": (["--data", "{data}", "--task", "pour"], "the dataset is of"),
    "bad steps": (["--data", "{data}", "--steps", "0"], "--steps=0"),
    "bad argument": (["--data", "{data}", "--steps", "many"], "invalid int value"),
    "missing argument": (["--task", "two_mode_lines"], "required"),
    "existing export": (["--data", "{data}", "--export", "{data}"], "already exists"),
    # Where the run and the export go is checked before the training state is built.
    "out is a file": (["--data", "{data}", "--out", "{data}/meta.json"], "is not a directory"),
    "out under /proc": (["--data", "{data}", "--out", "/proc/run"], "'/proc' is not writable"),
    "export under a file": (
        ["--data", "{data}", "--export", "{data}/meta.json/policy"],
        "--export",
    ),
    "export is out": (
        ["--data", "{data}", "--out", "{nowhere}", "--export", "{nowhere}"],
        "is --out",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, dataset_dir, tmp_path, capsys):
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "dataset.npz").write_bytes(b"not a zip")
    (corrupt / "meta.json").write_text(json.dumps({"task": "two_mode_lines"}))
    places = {"data": dataset_dir, "corrupt": corrupt, "nowhere": tmp_path / "nowhere"}
    template, message = BAD_INPUT[case]
    argv = [a.format(**places) for a in template]
    out = tmp_path / "run"
    if case != "missing argument":
        defaults = {"--task": "two_mode_lines", "--out": out, "--config": "tiny"}
        argv += [str(x) for flag, v in defaults.items() if flag not in argv for x in (flag, v)]
    assert run_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not out.exists()


def test_valid_run_trains_and_checkpoints(dataset_dir, tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.train",
        "--task",
        "two_mode_lines",
        "--data",
        str(dataset_dir),
        "--out",
        str(out),
        "--config",
        "tiny",
        "--policy",
        "bc",
        "--steps",
        "3",
        "--no-progress",
        "--export",
        str(tmp_path / "policy"),
    ]
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "trained bc to step 3" in result.stdout
    assert (out / "checkpoints" / "3").is_dir() and (out / "log.jsonl").is_file()
    assert (tmp_path / "policy" / "checkpoints" / "3" / "ema_params").is_dir()
    assert not (tmp_path / "policy" / "checkpoints" / "3" / "train").exists()
