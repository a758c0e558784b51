"""The shipped state policy, exported to Diffusion Policy's format, imported back and run as a
user's denoiser (`benchmarks.examples.denoiser` through ``--policy``), gives the smoke
sweep's cell outcome for outcome: the DP round trip and the policy interface end to end, in
one sweep beside the smoke sweep's other users (one worker, one smoke run)."""

import csv
from pathlib import Path

from conftest import run_main

from benchmarks import export_dp, import_dp, report
from benchmarks.common import shipped_policy

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / shipped_policy("pick_place")  # the smoke sweep's default policy


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_round_tripped_policy_as_a_users_denoiser_gives_the_smoke_cell(smoke, tmp_path):
    exported = tmp_path / "policy.npz"
    assert export_dp.main([str(SHIPPED), "--out", str(exported)]) == 0
    back = tmp_path / "imported"
    assert import_dp.main([str(exported), "--task", "pick_place", "--out", str(back)]) == 0
    out = tmp_path / "cell.csv"
    argv = ["--config", "smoke", "--grippers", "G1", "--methods", "dp_ap", "--quiet"]
    argv += ["--policy", "benchmarks.examples.denoiser:factory"]
    argv += ["--policy-arg", f"checkpoint={back}", "--out", out]
    assert run_main(argv) == 0
    (got,) = rows(out)
    (want,) = [r for r in rows(smoke) if r["method"] == "dp_ap" and r["gripper"] == "G1"]
    assert (
        got["checkpoint"]
        == f"policy:benchmarks.examples.denoiser:factory(checkpoint={back})@{back.as_posix()}@0"
    )
    same = ("episodes", "successes", *report.OUTCOME_FIELDS)
    assert {k: got[k] for k in same} == {k: want[k] for k in same}
