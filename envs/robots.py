"""Robot arms from their published kinematic (DH) tables: Franka Panda and Kuka iiwa 14.

Each arm is a chain of seven hinge joints built in MJCF from its DH table, so that
forward kinematics of the model equals the table (tested). Links carry no collision
geometry (only the gripper and objects collide, docs/design.md section 4); their masses are
rough public values and every arm body is gravity compensated, as the real controllers do.
The frame of site ``flange`` on the last link is the DH flange frame.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

PI = math.pi
# The arm's own bodies (``arm_mjcf``), link1 to link7: what a robot mask takes out of a camera
# image. The flange's tool (gripper) and the fingers are not among them.
ARM_BODIES = tuple(f"link{i}" for i in range(1, 8))


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """Kinematic and actuation facts of one arm.

    Attributes:
      name: registry key.
      convention: "modified" (Craig; the Franka documentation) or "standard" DH.
      dh: per joint (a, d, alpha) in the table's convention (m, m, rad).
      flange_d: flange distance along the last joint axis (m).
      joint_range: per joint (low, high) (rad).
      home: a joint configuration with the flange pointing down above the workspace.
      kp, kv: joint position-servo gains (N m / rad, N m s / rad).
      torque_limit: actuator force limits (N m).
      link_mass: rough link masses (kg).
      armature: reflected rotor inertia per joint (kg m^2).
      payload: rated payload (kg).
      max_tool_mass: heaviest gripper we mount (kg); leaves payload for objects and
        dynamic loads (our choice, see README).
      base_pos: world position of the robot base (m); the Kuka stands back so that the
        shared task layout (objects around x = 0.5 m) sits mid-reach for it too.
      mount_yaw: rotation of the gripper about the flange z axis (rad), chosen so that the
        tool frame at ``home`` is the same on every arm (x along world x, z down; the
        fingers close along world y), as the Franka hand's -pi/4 mount does at the ready
        pose.
    """

    name: str
    convention: str
    dh: tuple[tuple[float, float, float], ...]
    flange_d: float
    joint_range: tuple[tuple[float, float], ...]
    home: tuple[float, ...]
    kp: tuple[float, ...]
    kv: tuple[float, ...]
    torque_limit: tuple[float, ...]
    link_mass: tuple[float, ...]
    armature: float
    payload: float
    max_tool_mass: float
    mount_yaw: float
    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def n_joints(self) -> int:
        return len(self.dh)


FRANKA = RobotSpec(
    name="franka",
    convention="modified",
    dh=(
        (0.0, 0.333, 0.0),
        (0.0, 0.0, -PI / 2),
        (0.0, 0.316, PI / 2),
        (0.0825, 0.0, PI / 2),
        (-0.0825, 0.384, -PI / 2),
        (0.0, 0.0, PI / 2),
        (0.088, 0.0, PI / 2),
    ),
    flange_d=0.107,
    joint_range=(
        (-2.8973, 2.8973),
        (-1.7628, 1.7628),
        (-2.8973, 2.8973),
        (-3.0718, -0.0698),
        (-2.8973, 2.8973),
        (-0.0175, 3.7525),
        (-2.8973, 2.8973),
    ),
    home=(0.0, -PI / 4, 0.0, -3 * PI / 4, 0.0, PI / 2, PI / 4),
    kp=(1000.0, 1000.0, 750.0, 750.0, 300.0, 300.0, 300.0),
    # Damping raised from the reference 20/20/4/4/2/2/2, which oscillated by 3-6 mm in our
    # tracking test, to about critical for the links' reflected inertia.
    kv=(60.0, 60.0, 40.0, 40.0, 15.0, 15.0, 15.0),
    torque_limit=(87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0),
    link_mass=(4.97, 0.646, 3.229, 3.588, 1.226, 1.666, 0.735),
    armature=0.1,
    payload=3.0,
    max_tool_mass=1.5,
    mount_yaw=-PI / 4,
)

_KUKA_LIMIT = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)

KUKA = RobotSpec(
    name="kuka",
    convention="standard",
    dh=(
        (0.0, 0.36, -PI / 2),
        (0.0, 0.0, PI / 2),
        (0.0, 0.42, PI / 2),
        (0.0, 0.0, -PI / 2),
        (0.0, 0.40, -PI / 2),
        (0.0, 0.0, PI / 2),
        (0.0, 0.0, 0.0),
    ),
    flange_d=0.126,
    joint_range=tuple((-math.radians(v), math.radians(v)) for v in _KUKA_LIMIT),
    # Flange pointing down at (0.45, 0, 0.59) in the base frame; with mount_yaw = pi the tool
    # frame then equals the Franka's at its ready pose (x along world x, z down; see tests).
    home=(0.0, 0.13035009, 0.0, -1.59211937, 0.0, 1.41912319, 0.0),
    kp=(2000.0,) * 7,
    # The reference kv 200 lagged 5.5 mm at 10 cm/s; 100 is about critical.
    kv=(100.0,) * 7,
    torque_limit=(320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0),
    link_mass=(5.76, 6.35, 3.5, 3.5, 3.5, 1.8, 1.2),
    armature=0.1,
    payload=14.0,
    max_tool_mass=7.0,
    mount_yaw=PI,
    base_pos=(-0.15, 0.0, 0.0),
)

ROBOTS: dict[str, RobotSpec] = {r.name: r for r in (FRANKA, KUKA)}


def get_robot(robot: str | RobotSpec) -> RobotSpec:
    """Looks up a robot by name, or passes a `RobotSpec` through."""
    if isinstance(robot, RobotSpec):
        return robot
    if robot not in ROBOTS:
        raise ValueError(f"robot={robot!r} is unknown: known robots are {sorted(ROBOTS)}")
    return ROBOTS[robot]


# ---------------------------------------------------------------------------------------
# DH forward kinematics (the reference the MJCF is tested against).


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def dh_flange_pose(robot: str | RobotSpec, q) -> np.ndarray:
    """Homogeneous flange pose [4, 4] in the base frame, straight from the DH table.

    The world pose adds ``RobotSpec.base_pos`` (the base is not rotated).
    """
    spec = get_robot(robot)
    q = np.asarray(q, dtype=float)
    t = np.eye(4)
    for (a, d, alpha), qi in zip(spec.dh, q, strict=True):
        if spec.convention == "modified":
            t = t @ _rot_x(alpha) @ _trans(a, 0, 0) @ _rot_z(qi) @ _trans(0, 0, d)
        else:
            t = t @ _rot_z(qi) @ _trans(0, 0, d) @ _trans(a, 0, 0) @ _rot_x(alpha)
    return t @ _trans(0, 0, spec.flange_d)


# ---------------------------------------------------------------------------------------
# MJCF


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.atleast_1d(v))


def _quat_x(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])


def _link_inertial(mass: float, com) -> str:
    # A crude solid of 6 cm radius: good enough for a gravity-compensated servoed arm.
    inertia = mass * np.array([0.012, 0.012, 0.006])
    return f'<inertial pos="{_fmt(com)}" mass="{mass:.6g}" diaginertia="{_fmt(inertia)}"/>'


def arm_mjcf(robot: str | RobotSpec, tool_xml: str) -> str:
    """MJCF of the arm chain (a ``<body>`` for the worldbody) with ``tool_xml`` at the flange.

    Body ``link{i}`` carries hinge ``joint{i}`` (i = 1..7) about its local z axis; site
    ``flange`` sits on ``link7``; the tool body is attached at the flange rotated by
    ``mount_yaw``.
    """
    spec = get_robot(robot)
    n = spec.n_joints
    # Per body: (pos, quat) relative to its parent body, and the offset to its child.
    frames = []
    if spec.convention == "modified":
        for a, d, alpha in spec.dh:
            pos = np.array([a, -d * math.sin(alpha), d * math.cos(alpha)])
            frames.append((pos, _quat_x(alpha)))
        flange_pos = np.array([0.0, 0.0, spec.flange_d])
    else:
        frames.append((np.zeros(3), np.array([1.0, 0, 0, 0])))
        for a, d, alpha in spec.dh[:-1]:
            frames.append((np.array([a, 0.0, d]), _quat_x(alpha)))
        a, d, alpha = spec.dh[-1]
        if a != 0.0 or alpha != 0.0:
            raise ValueError("standard-DH last joint must have a = alpha = 0")
        flange_pos = np.array([0.0, 0.0, d + spec.flange_d])

    yaw = spec.mount_yaw
    tool_quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    xml = []
    for i in range(n):
        pos, quat = frames[i]
        if i == 0:
            pos = pos + np.asarray(spec.base_pos)
        child = frames[i + 1][0] if i + 1 < n else flange_pos
        lo, hi = spec.joint_range[i]
        seg_len = float(np.linalg.norm(child))
        xml.append(f'<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">')
        xml.append(_link_inertial(spec.link_mass[i], 0.5 * child))
        xml.append(
            f'<joint name="joint{i + 1}" type="hinge" axis="0 0 1" range="{lo:.6g} {hi:.6g}"'
            f' armature="{spec.armature}" damping="1"/>'
        )
        if seg_len > 1e-6:
            xml.append(
                f'<geom class="visual" type="capsule" size="0.045" '
                f'fromto="0 0 0 {_fmt(child)}" rgba="0.9 0.9 0.9 1"/>'
            )
        else:
            xml.append('<geom class="visual" type="sphere" size="0.055" rgba="0.9 0.9 0.9 1"/>')
    xml.append(f'<site name="flange" pos="{_fmt(flange_pos)}" size="0.01" rgba="1 0 0 1"/>')
    xml.append(f'<body name="tool" pos="{_fmt(flange_pos)}" quat="{_fmt(tool_quat)}" gravcomp="1">')
    xml.append(tool_xml)
    xml.append("</body>")
    xml.extend("</body>" for _ in range(n))
    return "\n".join(xml)


def arm_actuators_mjcf(robot: str | RobotSpec) -> str:
    """Position servos ``act{i}`` on each arm joint."""
    spec = get_robot(robot)
    lines = []
    for i in range(spec.n_joints):
        lo, hi = spec.joint_range[i]
        t = spec.torque_limit[i]
        lines.append(
            f'<position name="act{i + 1}" joint="joint{i + 1}" kp="{spec.kp[i]}" '
            f'kv="{spec.kv[i]}" ctrlrange="{lo:.6g} {hi:.6g}" forcerange="{-t} {t}"/>'
        )
    return "\n".join(lines)
