"""Scene assembly: robot + gripper + task props -> one `mujoco.MjModel`, and its static ids.

World frame: the table top is the plane z = 0, the robot base sits at the origin, +x points
away from the robot. Physics settings start from what others found to work in MJX
(docs/design.md section 4): timestep 5 ms, implicitfast, 5 solver / 8 line-search iterations,
eulerdamp off, and the elliptic friction cone with impratio 10 (measured to hold a block
within 1 mm where the pyramidal cone slipped 4-6 mm).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs import props
from envs.cameras import HAND_CAMERA, SCENE_CAMERA, camera_mjcf
from envs.checks import check_range
from envs.grippers import GripperSpec, get_gripper
from envs.robots import RobotSpec, _fmt, arm_actuators_mjcf, arm_mjcf, get_robot

TASKS = ("pick_place", "push", "pour")
OBJECTS = ("block", "banana")
TIMESTEP = 0.005  # s

GRIP_GEOMS = ("pad_left", "pad_right", "palm")
SOLVER_ITERATIONS = 5  # the scenes' default opt.iterations (SceneOptions.solver_iterations)
PAD_CONTACTS = ("box", "edge")  # SceneOptions.pad_contact; edge geoms: "edge_left/right"
SURFACE_FRICTION = 0.8  # object <-> table / platform


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    """Layout of a task scene (metres); validated at construction.

    Attributes:
      object: "block" (seen in training) or "banana" (unseen) for pick_place / push.
      platform_h: platform top height (pick_place target, pour start).
      object_xy: nominal object position on the table (pick_place, push) or platform (pour).
      platform_xy: platform centre.
      cup_xy: cup centre (pour).
      pad_contact: what of each pad touches the table and platform: "box" (the pad itself,
        box-plane / box-box, 4 contacts a pair) or "edge" (a capsule along the pad's lower
        edge, 2 contacts a pair, cheaper; `PAD_CONTACTS`). The object always touches the
        pad boxes.
      solver_iterations: the constraint solver's iterations (``opt.iterations``; 5, the
        default, is what every shipped record ran). At 5 the JAX backend's solver throws the
        block out of some fast-closing grips that C MuJoCo converged and MJX-Warp hold
        (`results/README.md`, "Table I with the Warp backend"); 20 holds them.
    """

    object: str = "block"
    platform_h: float = 0.09
    object_xy: tuple[float, float] = (0.50, -0.12)
    platform_xy: tuple[float, float] = (0.50, 0.15)
    cup_xy: tuple[float, float] = (0.55, 0.12)
    pad_contact: str = "box"
    solver_iterations: int = SOLVER_ITERATIONS

    def __post_init__(self):
        check_range("solver_iterations", self.solver_iterations, 1, 100, integer=True)
        if self.pad_contact not in PAD_CONTACTS:
            raise ValueError(
                f"pad_contact={self.pad_contact!r} is unknown: allowed {', '.join(PAD_CONTACTS)}"
            )
        if self.object not in OBJECTS:
            raise ValueError(f"object={self.object!r} is unknown: known objects are {OBJECTS}")
        check_range("platform_h", self.platform_h, 0.02, 0.4)
        for field in ("object_xy", "platform_xy", "cup_xy"):
            xy = getattr(self, field)
            if len(xy) != 2 or not (0.2 <= xy[0] <= 0.75 and -0.4 <= xy[1] <= 0.4):
                raise ValueError(
                    f"{field}={xy!r} is out of reach: allowed x in [0.2, 0.75], y in [-0.4, 0.4]"
                )


def check_pairing(robot: RobotSpec, gripper: GripperSpec) -> None:
    """Refuses grippers heavier than the arm's tool budget (e.g. G6 on the Franka)."""
    if gripper.mass > robot.max_tool_mass:
        raise ValueError(
            f"gripper {gripper.name} mass={gripper.mass} kg is too heavy for {robot.name}: "
            f"allowed (0, {robot.max_tool_mass}] kg (payload {robot.payload} kg)"
        )


def _pair(g1: str, g2: str, friction: float, condim: int = 3) -> str:
    return (
        f'<pair geom1="{g1}" geom2="{g2}" condim="{condim}" '
        f'friction="{friction:g} {friction:g} 0.005 0.0001 0.0001"/>'
    )


def scene_mjcf(
    robot: str | RobotSpec,
    gripper: str | GripperSpec,
    task: str = "pick_place",
    options: SceneOptions | None = None,
) -> str:
    """The scene's MJCF text. See `make_model`."""
    spec = get_robot(robot)
    g = get_gripper(gripper)
    check_pairing(spec, g)
    if task not in TASKS:
        raise ValueError(f"task={task!r} is unknown: known tasks are {TASKS}")
    o = options or SceneOptions()

    world = []
    pairs = []
    surfaces = ["table"]
    objects: list[str] = []

    if task in ("pick_place", "push"):
        maker = props.block_mjcf if o.object == "block" else props.banana_mjcf
        rest = props.BLOCK_SIZE / 2 if o.object == "block" else props.BANANA_RADIUS
        xml, info = maker((o.object_xy[0], o.object_xy[1], rest))
        world.append(xml)
        objects += info.geoms
        if task == "pick_place":
            world.append(props.platform_mjcf(o.platform_xy, o.platform_h))
            surfaces.append("platform")
    else:  # pour
        world.append(props.platform_mjcf(o.object_xy, o.platform_h))
        surfaces.append("platform")
        xml, info = props.teapot_mjcf((o.object_xy[0], o.object_xy[1], o.platform_h + 0.04))
        world.append(xml)
        objects += info.geoms
        cup_xml, cup_geoms = props.cup_mjcf(o.cup_xy)
        world.append(cup_xml)
        for og in objects:
            for cg in cup_geoms:
                pairs.append(_pair(og, cg, SURFACE_FRICTION))

    for gg in GRIP_GEOMS:
        for og in objects:
            pairs.append(_pair(gg, og, g.friction))
        toucher = gg.replace("pad_", "edge_") if o.pad_contact == "edge" else gg
        for sg in surfaces:
            pairs.append(_pair(toucher, sg, SURFACE_FRICTION))
    for og in objects:
        for sg in surfaces:
            pairs.append(_pair(og, sg, SURFACE_FRICTION))

    tendon, equality, grip_act = props.gripper_actuation_mjcf(g)
    home = " ".join(f"{q:.9g}" for q in spec.home)
    return f"""
<mujoco model="{spec.name}_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" iterations="{o.solver_iterations}" ls_iterations="8"
          integrator="implicitfast" cone="elliptic" impratio="10">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="4M"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <geom contype="0" conaffinity="0" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <default class="visual"><geom mass="0" group="1"/></default>
  </default>
  <worldbody>
    <light pos="0.5 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="front" pos="1.4 0 0.7" xyaxes="0 1 0 -0.4 0 0.9"/>
    {camera_mjcf(SCENE_CAMERA)}
    <geom name="table" type="plane" size="1.0 1.0 0.01" pos="0.4 0 0" rgba="0.75 0.75 0.7 1"/>
    <geom class="visual" type="cylinder" size="0.08 0.01" pos="{_fmt(spec.base_pos)}"
          rgba="0.2 0.2 0.2 1"/>
    {arm_mjcf(spec, props.gripper_mjcf(g) + camera_mjcf(HAND_CAMERA, spec.mount_yaw))}
    {"".join(world)}
  </worldbody>
  <contact>
    {"".join(pairs)}
  </contact>
  <tendon>{tendon}</tendon>
  <equality>{equality}</equality>
  <actuator>
    {arm_actuators_mjcf(spec)}
    {grip_act}
  </actuator>
  <keyframe>
    <key name="home" qpos="{home} {_home_fingers(g)} {_object_qpos(task, o)}"
         ctrl="{home} {g.max_opening:.6g}"/>
  </keyframe>
</mujoco>
"""


def _home_fingers(g: GripperSpec) -> str:
    return f"{g.max_opening / 2:.6g} {g.max_opening / 2:.6g}"


def _object_qpos(task: str, o: SceneOptions) -> str:
    if task == "pour":
        pos = (o.object_xy[0], o.object_xy[1], o.platform_h + 0.04)
    else:
        rest = props.BLOCK_SIZE / 2 if o.object == "block" else props.BANANA_RADIUS
        pos = (o.object_xy[0], o.object_xy[1], rest)
    return f"{_fmt(pos)} 1 0 0 0"


def make_model(
    robot: str | RobotSpec,
    gripper: str | GripperSpec,
    task: str = "pick_place",
    **options,
) -> mujoco.MjModel:
    """Compiles the scene of ``task`` with ``robot`` and ``gripper`` in C MuJoCo.

    Args:
      robot: "franka" | "kuka" or a `RobotSpec`.
      gripper: a catalogue id ("G0".."G6") or a `GripperSpec`.
      task: one of `TASKS`.
      **options: fields of `SceneOptions` (object, platform_h, object_xy, platform_xy, cup_xy,
        pad_contact, solver_iterations).

    Returns:
      The compiled model; keyframe ``home`` holds the robot's home pose, open fingers and
      the object at its nominal pose.
    """
    unknown = set(options) - {f.name for f in dataclasses.fields(SceneOptions)}
    if unknown:
        raise ValueError(
            f"unknown scene option(s) {sorted(unknown)}: known are "
            f"{[f.name for f in dataclasses.fields(SceneOptions)]}"
        )
    return mujoco.MjModel.from_xml_string(scene_mjcf(robot, gripper, task, SceneOptions(**options)))


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Static indices into one scene structure (identical across a gripper batch).

    Attributes:
      arm_joint, arm_qpos, arm_dof: joint ids and qpos / dof addresses of the 7 arm joints.
      finger_qpos: qpos addresses of (left, right) fingers.
      arm_act, width_act: actuator indices.
      flange_site, tcp_site: site ids; flange_body: body carrying the flange site.
      object_body: the graspable object's body (-1 if none); object_qpos: its freejoint
        qpos address.
      grip_geoms, object_geoms, surface_geoms: geom ids of pads+palm, the object, table
        (+ platform).
      surface_grip_geoms: the (left, right, palm) geoms paired with the surfaces: the pads,
        or their edge capsules (``SceneOptions.pad_contact``).
    """

    arm_joint: np.ndarray
    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    finger_qpos: np.ndarray
    arm_act: np.ndarray
    width_act: int
    flange_site: int
    tcp_site: int
    flange_body: int
    object_body: int
    object_qpos: int
    grip_geoms: np.ndarray
    object_geoms: np.ndarray
    surface_geoms: np.ndarray
    surface_grip_geoms: np.ndarray


def scene_ids(m: mujoco.MjModel) -> SceneIds:
    """Looks up the static indices of a scene built by `make_model`."""

    def jid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

    def gid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

    arm_j = [jid(f"joint{i}") for i in range(1, 8)]
    obj_body, obj_qpos = -1, -1
    for name in ("block", "banana", "teapot"):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        if b >= 0:
            obj_body = b
            obj_qpos = int(m.jnt_qposadr[m.body_jntadr[b]])
    object_geoms = [i for i in range(m.ngeom) if obj_body >= 0 and m.geom_bodyid[i] == obj_body]
    surfaces = [g for g in (gid("table"), gid("platform")) if g >= 0]
    paired = {int(g) for pair in zip(m.pair_geom1, m.pair_geom2, strict=True) for g in pair}
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    return SceneIds(
        arm_joint=np.array(arm_j),
        arm_qpos=np.array([m.jnt_qposadr[j] for j in arm_j]),
        arm_dof=np.array([m.jnt_dofadr[j] for j in arm_j]),
        finger_qpos=np.array(
            [m.jnt_qposadr[jid("finger_left")], m.jnt_qposadr[jid("finger_right")]]
        ),
        arm_act=np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"act{i}") for i in range(1, 8)]
        ),
        width_act=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_width"),
        flange_site=flange,
        tcp_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        flange_body=int(m.site_bodyid[flange]),
        object_body=obj_body,
        object_qpos=obj_qpos,
        grip_geoms=np.array([gid(n) for n in GRIP_GEOMS]),
        object_geoms=np.array(object_geoms, dtype=int),
        surface_geoms=np.array(surfaces),
        surface_grip_geoms=np.array([_surface_toucher(gid, n, paired) for n in GRIP_GEOMS]),
    )


def _surface_toucher(gid, name: str, paired: set[int]) -> int:
    """The geom standing for grip geom ``name`` in the pairs with the surfaces: its edge
    capsule where that has pairs (``pad_contact="edge"``), else the geom itself."""
    edge = gid(name.replace("pad_", "edge_")) if name.startswith("pad_") else -1
    return edge if edge >= 0 and edge in paired else gid(name)
