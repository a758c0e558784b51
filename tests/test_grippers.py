"""GripperSpec validation, the catalogue, and the flange -> TCP geometry of every pairing."""

import mujoco
import numpy as np
import pytest

from envs import GRIPPERS, ROBOTS, GripperSpec, get_gripper, make_model, scene_ids
from envs.grippers import MIN_GRID_FINGER, MIN_PALM_HEIGHT, grid_decimals, grid_gripper

TCP_TOL = 1e-3  # m, the bound (the construction is exact up to float rounding)


def _allowed_pairs():
    return [
        (r, g)
        for r in sorted(ROBOTS)
        for g in sorted(GRIPPERS)
        if GRIPPERS[g].mass <= ROBOTS[r].max_tool_mass
    ]


def test_catalogue_matches_design_table():
    expected = {
        "G0": (0.1034, 0.080),
        "G1": (0.2134, 0.080),
        "G2": (0.1434, 0.080),
        "G3": (0.1234, 0.100),
        "G4": (0.0734, 0.080),
        "G5": (0.1500, 0.085),
        "G6": (0.2300, 0.155),
    }
    assert {k: (g.tcp_offset, g.max_opening) for k, g in GRIPPERS.items()} == expected
    assert GRIPPERS["G6"].mass == 2.3


@pytest.mark.parametrize("robot,gripper", _allowed_pairs())
def test_flange_to_tcp_distance_is_tcp_offset(robot, gripper):
    m = make_model(robot, gripper)
    d = mujoco.MjData(m)
    ids = scene_ids(m)
    rng = np.random.default_rng(1)
    lo, hi = np.array(ROBOTS[robot].joint_range).T
    for q in [np.array(ROBOTS[robot].home)] + [rng.uniform(lo, hi) for _ in range(5)]:
        d.qpos[ids.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        flange, tcp = d.site_xpos[ids.flange_site], d.site_xpos[ids.tcp_site]
        assert abs(np.linalg.norm(tcp - flange) - GRIPPERS[gripper].tcp_offset) < TCP_TOL
        # ... and along the flange z axis
        z = d.site_xmat[ids.flange_site].reshape(3, 3)[:, 2]
        np.testing.assert_allclose(tcp - flange, GRIPPERS[gripper].tcp_offset * z, atol=TCP_TOL)


@pytest.mark.parametrize("robot,gripper", _allowed_pairs())
def test_pads_meet_tcp_and_open_to_max_opening(robot, gripper):
    g = GRIPPERS[gripper]
    m = make_model(robot, gripper)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_kinematics(m, d)
    ids = scene_ids(m)
    left, right = (d.geom_xpos[i] for i in ids.grip_geoms[:2])
    np.testing.assert_allclose((left + right) / 2, d.site_xpos[ids.tcp_site], atol=1e-9)
    inner_gap = np.linalg.norm(left - right) - g.finger_thickness
    assert abs(inner_gap - g.max_opening) < 1e-9
    assert m.actuator_ctrlrange[ids.width_act, 1] == pytest.approx(g.max_opening)


@pytest.mark.parametrize("gripper", ["G0", "G1", "G5"])
def test_pad_edges_reach_the_fingertips_and_take_the_surface_pairs(gripper):
    """``pad_contact="edge"``: each pad's edge capsule spans the pad's width at its lower
    end (same lowest point as the box at home, where the tool points down) and replaces
    the pad in the surface pairs; the default keeps the pads."""
    m = make_model("franka", gripper, "pick_place", pad_contact="edge")
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_kinematics(m, d)
    ids = scene_ids(m)
    edges = ids.surface_grip_geoms[:2]
    assert [m.geom(int(i)).name for i in edges] == ["edge_left", "edge_right"]
    for pad, edge in zip(ids.grip_geoms[:2], edges, strict=True):
        pad_low = d.geom_xpos[pad][2] - np.abs(d.geom_xmat[pad].reshape(3, 3)[2]) @ m.geom_size[pad]
        axis = d.geom_xmat[edge].reshape(3, 3)[:, 2]
        r, half = m.geom_size[edge][:2]
        edge_low = d.geom_xpos[edge][2] - abs(axis[2]) * half - r
        assert abs(edge_low - pad_low) < 1e-9
        assert abs(2 * (half + r) - GRIPPERS[gripper].pad_width) < 1e-9
    default = scene_ids(make_model("franka", gripper, "pick_place"))
    np.testing.assert_array_equal(default.surface_grip_geoms, default.grip_geoms)
    with pytest.raises(ValueError, match="pad_contact='sphere' is unknown: allowed box, edge"):
        make_model("franka", gripper, "pick_place", pad_contact="sphere")


@pytest.mark.parametrize(
    "changes,field",
    [
        ({"tcp_offset": -0.1}, "tcp_offset"),
        ({"tcp_offset": 0.0}, "tcp_offset"),
        ({"max_opening": 0.0}, "max_opening"),
        ({"finger_length": -0.01}, "finger_length"),
        ({"finger_thickness": 0.0}, "finger_thickness"),
        ({"pad_height": 0.2}, "pad_height"),
        ({"friction": 0.0}, "friction"),
        ({"mass": -1.0}, "mass"),
        ({"adapter": -0.01}, "adapter"),
        ({"max_opening": 0.09}, "max_opening"),  # beyond 2 x finger travel 0.04
        ({"tcp_offset": 0.05}, "tcp_offset"),  # palm would be negative
        ({"tcp_offset": float("nan")}, "tcp_offset"),
    ],
)
def test_invalid_specs_name_the_field_and_range(changes, field):
    with pytest.raises(ValueError, match=rf"{field}=.*allowed"):
        GRIPPERS["G0"].replace(**changes)


def test_unknown_gripper_and_heavy_pairing_are_refused():
    with pytest.raises(ValueError, match=r"gripper='G9' is unknown: known ids are \['G0'"):
        get_gripper("G9")
    with pytest.raises(ValueError, match=r"G6 mass=2.3 kg is too heavy for franka: allowed"):
        make_model("franka", "G6")
    with pytest.raises(ValueError, match=r"robot='ur5' is unknown"):
        make_model("ur5", "G0")
    with pytest.raises(ValueError, match=r"task='stack' is unknown"):
        make_model("franka", "G0", task="stack")
    with pytest.raises(ValueError, match=r"unknown scene option"):
        make_model("franka", "G0", colour="red")
    with pytest.raises(ValueError, match=r"platform_h=1.0 is out of range"):
        make_model("franka", "G0", platform_h=1.0)


def test_grid_gripper_builds():
    g = GripperSpec(
        "grid", tcp_offset=0.18, max_opening=0.11, finger_travel=0.055, finger_length=0.13
    )
    m = make_model("franka", g)
    assert m.nu == 8


@pytest.mark.parametrize("task", ["pick_place", "push", "pour"])
def test_every_task_scene_compiles_and_rests(task):
    m = make_model("franka", "G0", task=task)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    ids = scene_ids(m)
    start = d.xpos[ids.object_body].copy()
    for _ in range(200):  # 1 s with the arm holding home
        mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))
    assert np.linalg.norm(d.xpos[ids.object_body] - start) < 5e-3  # props rest in place


def test_grid_grippers_follow_the_catalogue_and_validate():
    g = grid_gripper(tcp_offset=GRIPPERS["G1"].tcp_offset)
    assert g.name == "d0.213" and g.finger_length == pytest.approx(GRIPPERS["G1"].finger_length)
    assert g.palm_height == pytest.approx(GRIPPERS["G0"].palm_height)
    short = grid_gripper(tcp_offset=0.06, max_opening=0.12)
    assert short.name == "d0.060_w0.120" and short.finger_length == MIN_GRID_FINGER
    assert short.finger_travel == pytest.approx(0.06) and short.palm_height >= MIN_PALM_HEIGHT
    for tcp in np.linspace(0.06, 0.24, 10):  # the heatmap grid of the reproduction
        for width in np.linspace(0.06, 0.12, 4):
            spec = grid_gripper(tcp_offset=tcp, max_opening=width)
            assert spec.tcp_offset == pytest.approx(tcp)
    with pytest.raises(ValueError, match="grid field 'colour' is unknown"):
        grid_gripper(colour=1.0)
    with pytest.raises(ValueError, match="max_opening=0.3 is out of range"):
        grid_gripper(max_opening=0.3)


def test_grid_names_take_the_decimals_their_values_need():
    assert grid_decimals(np.linspace(0.06, 0.24, 10)) == 3  # the shipped heatmap's names
    assert grid_decimals(np.linspace(0.10, 0.11, 20).round(6)) == 4
    assert grid_decimals([0.1, 0.10004]) == 5 and grid_decimals([40.0, 40.0]) == 3
    g = grid_gripper(tcp_offset=0.1005, max_opening=0.08, decimals={"tcp_offset": 4})
    assert g.name == "d0.1005_w0.080"
