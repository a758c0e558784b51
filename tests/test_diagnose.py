"""benchmarks.tools.diagnose: the per-episode measures on a constructed trace, a short real run
(the tiny push policy the trajectory-figure test also uses, so the rollout program is shared),
and bad input (exit code 2, one line on stderr, nothing written)."""

import json

import numpy as np
import pytest

from benchmarks.common import shipped_policy
from benchmarks.tools import diagnose
from envs.tasks.base import ACT_WIDTH, OBS_FLANGE_POS, OBS_OBJECT_POS, OBS_SIZE

MAX_STEPS = 8


def run_main(argv):
    try:
        return diagnose.main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


def constructed_trace():
    """10 steps: the flange comes down 1 cm a step with its target 2 mm ahead; the object is
    pushed 1 mm a step in x over steps 4-6, then lifted 3 cm from step 8; the jaws are
    commanded shut (below the 5 cm object) from step 6 on."""
    t_steps = 10
    obs = np.zeros((t_steps + 1, OBS_SIZE))
    obs[:, OBS_FLANGE_POS] = [[0.5, 0.0, 0.3 - 0.01 * t] for t in range(t_steps + 1)]
    obj = np.tile([0.5, 0.0, 0.025], (t_steps + 1, 1))
    for t in range(t_steps + 1):
        obj[t, 0] += 0.001 * min(max(t - 3, 0), 3)
        obj[t, 2] += 0.03 if t >= 8 else 0.0
    obs[:, OBS_OBJECT_POS] = obj
    actions = np.zeros((t_steps, 7))
    actions[:, 2] = -0.01
    actions[:, ACT_WIDTH] = np.where(np.arange(t_steps) >= 6, 0.0, 0.085)
    target = obs[1:, OBS_FLANGE_POS] + [0.0, 0.0, -0.002]
    return obs, actions, target


def test_episode_measures_on_a_constructed_trace():
    obs, actions, target = constructed_trace()
    row = diagnose.episode_measures(obs, actions, target, 10, width=0.05, fingertip_offset=0.2)
    assert row["close_step"] == 6
    assert row["close_flange_z"] == pytest.approx(0.24)
    assert row["close_tip_above_object_origin"] == pytest.approx(0.24 - 0.2 - 0.025)
    assert row["close_object_shift"] == pytest.approx(0.003)
    assert row["max_object_shift_before_lift"] == pytest.approx(0.003)
    assert row["track_mean"] == pytest.approx(0.002)
    assert row["track_max"] == pytest.approx(0.002)
    assert row["command_speed"] == pytest.approx(0.01)
    assert row["flange_speed"] == pytest.approx(0.01)


def test_an_episode_that_never_closes_is_measured_over_its_length():
    obs, actions, target = constructed_trace()
    actions[:, ACT_WIDTH] = 0.085
    row = diagnose.episode_measures(obs, actions, target, 10, width=0.05, fingertip_offset=0.2)
    assert row["close_step"] is None
    assert row["close_flange_z"] is None and row["close_object_shift"] is None
    assert row["track_mean"] == pytest.approx(0.002)


def test_summary_splits_successes_from_failures():
    rows = [
        {"episode": 0, "outcome": "success", "steps": 5, "close_step": 2, "track_mean": 0.001},
        {
            "episode": 1,
            "outcome": "missed_grasp",
            "steps": 4,
            "close_step": None,
            "track_mean": 0.003,
        },
        {"episode": 2, "outcome": "success", "steps": 5, "close_step": 3, "track_mean": 0.002},
    ]
    summary = diagnose.summarize(rows)
    assert summary["outcomes"] == {"success": 2, "missed_grasp": 1}
    assert summary["success"]["episodes"] == 2
    assert summary["success"]["track_mean"] == pytest.approx(0.0015)
    assert summary["failure"]["track_mean"] == pytest.approx(0.003)


def test_short_real_run_writes_rows_and_consistent_traces(tiny_push_policy, tmp_path, capsys):
    out, npz = tmp_path / "d" / "diag.json", tmp_path / "d" / "diag.npz"
    argv = ["--task", "push", "--gripper", "G1", "--method", "dp_ap", "--episodes", 2]
    argv += ["--policy", tiny_push_policy, "--max-steps", MAX_STEPS, "--out", out, "--npz", npz]
    assert run_main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["task"] == "push" and doc["method"] == "dp_ap" and len(doc["rows"]) == 2
    assert sum(doc["summary"]["outcomes"].values()) == 2
    for row in doc["rows"]:
        assert 1 <= row["steps"] <= MAX_STEPS
        assert np.isfinite(row["track_mean"]) and row["track_max"] >= row["track_mean"]
        assert ("contacts" in row) == (row["outcome"] != "success")
    traces = np.load(npz)
    assert traces["obs"].shape == (2, MAX_STEPS + 1, OBS_SIZE)
    assert traces["actions"].shape == (2, MAX_STEPS, 7)
    assert traces["target"].shape == (2, MAX_STEPS, 3)
    # The controller integrates the commanded displacements: target_t = target_{t-1} + a_t,
    # starting from the flange position at reset.
    start = traces["obs"][:, 0, OBS_FLANGE_POS]
    expected = start[:, None] + np.cumsum(traces["actions"][..., :3], axis=1)
    np.testing.assert_allclose(traces["target"], expected, atol=1e-5)
    assert "wrote" in capsys.readouterr().out


def test_point_cloud_rows_take_their_policy_and_mask_arm_only_changes_the_clouds():
    """A point-cloud row reads the shipped point-cloud policy by default, and ``--mask-arm``
    hands the rollout that policy with the arm's links out of its clouds, nothing else."""
    args = diagnose._parser().parse_args(["--method", "dp3_ap", "--gripper", "G5"])
    plain = diagnose.validate(args)
    assert plain["policy"] == shipped_policy("pick_place", "dp3")
    assert plain["loaded"][0].vision.mask_arm is False
    args.mask_arm = True
    masked = diagnose.validate(args)["loaded"][0]
    assert masked.vision.mask_arm is True
    assert masked.replace(vision=masked.vision.replace(mask_arm=False)) == plain["loaded"][0]


@pytest.mark.parametrize(
    "case",
    [
        (["--method", "dp,dp_ap"], "--method"),
        (["--method", "bc"], "bc"),
        (["--method", "nope"], "nope"),
        (["--episodes", "0"], "--episodes"),
        (["--object", "teapot"], "--object"),
        (["--robot", "ur5"], "--robot"),
        (["--max-steps", "0"], "max_steps"),
        (["--out", "{tmp}/d.txt"], "--out"),
        (["--npz", "{tmp}/d.npy"], "--npz"),
        (["--policy", "{tmp}/missing"], "--policy"),
        (["--option", "start_pose=nowhere"], "start_pose"),
        (["--option", "object=banana"], "--object"),
        (["--option", "max_steps=9"], "give it as --max-steps"),
        (["--option", "nope=1"], "nope"),
        (["--mask-arm"], "--mask-arm goes with a point-cloud method"),
        (["--solver-iterations", "0"], "--solver-iterations"),
        (["--ls-iterations", "101"], "--ls-iterations"),
        (["--option", "solver_iterations=20"], "give it as --solver-iterations"),
        (["--method", "dp3_ap", "--policy", "results/policies/pick_place/diffusion"], "state"),
        (["--method", "ours", "--policy", "results/policies/pick_place/dp3"], "G*prob"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, tmp_path, capsys):
    extra, needle = case
    argv = ["--task", "pick_place", "--out", tmp_path / "d.json"]
    argv += [a.format(tmp=tmp_path) for a in extra]
    assert run_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []
