"""benchmarks.perf.wheel_parts: a wheel split into parts that fit beside the tree, gathered
one call at a time, joins to the same bytes; a damaged part or a missing one is refused."""

import os
from pathlib import Path

import pytest

from benchmarks.perf import wheel_parts as wp

REPO = Path(__file__).resolve().parents[1]


def run(argv, capsys):
    try:
        code = wp.main([str(a) for a in argv])
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr()


def test_split_gather_join_round_trip(tmp_path, capsys):
    wheel = tmp_path / "big-1.0-py3-none-any.whl"
    wheel.write_bytes(os.urandom(5 * 2**20 + 123))
    tree = wp.tree_bytes(REPO, []) / 2**20
    limit = tree + wp.MARGIN_MIB + 1.5  # room for 1.5 MiB parts: 4 of them
    parts = tmp_path / "parts"
    code, out = run(["split", wheel, "--out", parts, "--limit-mib", limit], capsys)
    assert code == 0 and "4 parts" in out.out, out
    manifest = wp.read_manifest(parts)
    assert sum(p["bytes"] for p in manifest["parts"]) == wheel.stat().st_size
    assert max(p["bytes"] for p in manifest["parts"]) <= 1.5 * 2**20
    gathered = tmp_path / "gathered"
    for k, part in enumerate(manifest["parts"]):  # one device call per part
        carried = tmp_path / f"call{k}"
        carried.mkdir()
        (carried / part["name"]).write_bytes((parts / part["name"]).read_bytes())
        (carried / wp.MANIFEST).write_bytes((parts / wp.MANIFEST).read_bytes())
        if k == 1:  # the join refuses while parts are missing
            code, out = run(["join", gathered, "--out", tmp_path / "w"], capsys)
            assert code == 2 and "lacks part-01, part-02, part-03" in out.err
        code, out = run(["gather", carried, gathered], capsys)
        assert code == 0 and f"{k + 1} of 4 parts" in out.out
    assert "all there" in out.out
    code, out = run(["join", gathered, "--out", tmp_path / "wheels"], capsys)
    assert code == 0
    assert (tmp_path / "wheels" / wheel.name).read_bytes() == wheel.read_bytes()


def test_a_damaged_part_is_refused(tmp_path, capsys):
    wheel = tmp_path / "w.whl"
    wheel.write_bytes(os.urandom(3 * 2**20))
    parts = tmp_path / "parts"
    limit = wp.tree_bytes(REPO, []) / 2**20 + wp.MARGIN_MIB + 1.0
    assert run(["split", wheel, "--out", parts, "--limit-mib", limit], capsys)[0] == 0
    data = bytearray((parts / "part-01").read_bytes())
    data[10] ^= 1
    (parts / "part-01").write_bytes(bytes(data))
    code, out = run(["gather", parts, tmp_path / "g"], capsys)
    assert code == 2 and "part-01 does not match its sha256" in out.err
    code, out = run(["split", wheel, "--out", parts, "--limit-mib", 1], capsys)
    assert code == 2 and "is not empty" in out.err
    code, out = run(["split", wheel, "--out", tmp_path / "p2", "--limit-mib", 1], capsys)
    assert code == 2 and "too little for a part" in out.err


@pytest.mark.parametrize("verb", ["gather", "join"])
def test_a_folder_without_a_manifest_is_refused(verb, tmp_path, capsys):
    argv = (
        [verb, tmp_path, tmp_path / "x"]
        if verb == "gather"
        else [verb, tmp_path, "--out", tmp_path]
    )
    code, out = run(argv, capsys)
    assert code == 2 and "has no manifest.json" in out.err


def test_runs_before_the_project_dependencies_are_installed():
    """The device has no mujoco until the parts are joined and installed: the tool must not
    import it (through dpadapt_jax, whose package imports envs)."""
    import subprocess
    import sys

    probe = (
        "import sys, benchmarks.perf.wheel_parts as wp; "
        "print(sorted(m for m in ('mujoco', 'jax', 'envs', 'dpadapt_jax') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]", out


def test_a_folder_moved_aside_leaves_room_for_larger_parts(tmp_path, capsys):
    """The shipped policies are moved out of the tree for the carrying calls: --aside takes
    their bytes off the tree, so the parts may be that much larger."""
    policies = wp.tree_bytes(REPO, []) - wp.tree_bytes(REPO, [], ("results/policies",))
    assert policies > 2**20  # the shipped policies are tracked, and counted without --aside
    wheel = tmp_path / "big-1.0-py3-none-any.whl"
    wheel.write_bytes(os.urandom(3 * 2**20))
    limit = wp.tree_bytes(REPO, []) / 2**20 + wp.MARGIN_MIB + 1.0
    sizes = []
    for extra in ([], ["--aside", "results/policies"]):
        out_dir = tmp_path / f"parts{len(extra)}"
        code, _ = run(["split", wheel, "--out", out_dir, "--limit-mib", limit, *extra], capsys)
        assert code == 0
        sizes.append(max(p["bytes"] for p in wp.read_manifest(out_dir)["parts"]))
    assert sizes[0] <= 2**20 < sizes[1] <= 2**20 + policies
    code, out = run(["split", wheel, "--out", tmp_path / "x", "--aside", "/abs"], capsys)
    assert code == 2 and "--aside '/abs': give a folder inside the repository" in out.err
