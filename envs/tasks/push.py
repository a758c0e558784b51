"""push: slide the object >= 12 cm forward (+x) on the table, held in the jaws.

Where the episode starts is ``start_pose`` (`PUSH_STARTS`):

- ``grasped`` (the default, the paper's push): at reset the arm is placed by inverse
  kinematics at the grasp pose of the episode's gripper (the pick_place grasp rule, true
  geometry) with the jaws closed on the object, which rests on the table at its sampled
  pose. The start itself then carries the gripper's geometry: a policy that pushes along
  the table at the height it starts at succeeds whatever the gripper.
- ``tcp`` or ``joint`` (`envs.tasks.base.START_POSES`): the arm starts as pick_place's
  does, above the table with the jaws open, and the expert descends to the grasp, closes
  and pushes (`experts.push_from_above`). The policy must find the grasp height itself, so
  the gripper's length and pad height decide whether its fingertips reach the object or
  the table. These episodes need ``max_steps`` >= `APPROACH_STEPS`.

Outcome rules (thresholds in `envs.tasks.outcomes`; the first step any fires decides):

- collision: pads or palm push on the table with more than ``collision_force`` (N);
- drop: the object left its constraint: it rose more than ``max_rise`` (1 cm) above its
  start height, i.e. was lifted off the table, or it left the jaws (its centre more than
  `LOST_DISTANCE` from the TCP horizontally; from above, only once both pads have held it,
  ``Metrics.gripped``). The issue's outcome list has no separate
  "lifted" code; lifting the object is the failure of this task, so it is reported as drop;
- missed_grasp: the jaws closed on nothing (opening below `MISS_RATIO` x the object's width
  with neither pad touching it);
- success: the object's x advanced ``push_distance`` beyond its start.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs.checks import check_range
from envs.controller import check_servo, solve_flange_ik
from envs.geometry import rot_z
from envs.scene import SOLVER_ITERATIONS, SceneOptions
from envs.tasks import experts
from envs.tasks import outcomes as oc
from envs.tasks.base import START_POSES, Task, as_tuple
from envs.tasks.pick_place import OBJECT_FACTS
from envs.tasks.state import GripperGeometry, Signals, Start, State

LOST_DISTANCE = 0.03  # m; a held 5 cm block sits within ~1 cm of the TCP horizontally
SQUEEZE = 0.003  # m, initial pad penetration of both pads together (settles in one step)
PUSH_OVERSHOOT = 0.03  # m, the expert pushes this much beyond push_distance
PUSH_STARTS = ("grasped", *START_POSES)  # PushConfig.start_pose
APPROACH_STEPS = experts.PUSH_FROM_ABOVE_STEPS  # the expert's path from above


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """push settings (validated at construction).

    Attributes:
      object: "block" or "banana".
      object_xy: nominal object start position (m).
      position_noise: half-range of the uniform start offset in x and y (m).
      yaw_noise: half-range of the uniform start yaw (rad).
      push_distance: required advance along +x (m).
      max_rise: largest allowed object rise above its start height (m).
      max_steps: episode length limit (control steps, 10 Hz).
      collision_force: gripper-vs-table force that counts as a collision (N).
      start_pose: "grasped" (on the object, jaws closed), or "tcp" / "joint" (above the
        table, jaws open: the expert descends and grasps first); see the module docstring.
      pad_contact: "box" (the pads themselves meet the table) or "edge" (a
        capsule along each pad's lower edge does: fewer contacts); `envs.scene.PAD_CONTACTS`.
      solver_iterations: the constraint solver's iterations (5, the default and every shipped
        record's; `envs.scene.SceneOptions`).
      servo: how the joint servos reach each control tick's targets: "cubic" (the default)
        or "hold" (the default until the cubic servos; `envs.controller.SERVOS`).
    """

    object: str = "block"
    object_xy: tuple[float, float] = SceneOptions.object_xy
    position_noise: float = 0.03
    yaw_noise: float = math.radians(15.0)
    push_distance: float = 0.12
    max_rise: float = 0.01
    max_steps: int = 40
    collision_force: float = oc.DEFAULT_COLLISION_FORCE
    start_pose: str = "grasped"
    pad_contact: str = "box"
    solver_iterations: int = SOLVER_ITERATIONS
    servo: str = "cubic"

    def __post_init__(self):
        as_tuple(self, "object_xy")
        if self.start_pose not in PUSH_STARTS:
            raise ValueError(
                f"start_pose={self.start_pose!r} is unknown: allowed {', '.join(PUSH_STARTS)}"
            )
        if self.start_pose != "grasped" and self.max_steps < APPROACH_STEPS:
            raise ValueError(
                f"max_steps={self.max_steps} is too short for start_pose={self.start_pose!r}: "
                f"the expert's push from above takes {APPROACH_STEPS} steps; allowed "
                f"max_steps >= {APPROACH_STEPS}"
            )
        SceneOptions(**self.scene_options())
        check_servo(self.servo)
        check_range("position_noise", self.position_noise, 0.0, 0.05)
        check_range("yaw_noise", self.yaw_noise, 0.0, math.pi / 2)
        check_range("push_distance", self.push_distance, 0.01, 0.25)
        check_range("max_rise", self.max_rise, 0.001, 0.05)
        check_range("max_steps", self.max_steps, 1, 10_000, integer=True)
        check_range("collision_force", self.collision_force, 0.1, 1000.0)
        if self.object_xy[0] + self.position_noise + self.push_distance > 0.75:
            raise ValueError(
                f"object_xy={self.object_xy!r}: the push ends out of reach; allowed "
                f"object_xy[0] + position_noise + push_distance <= 0.75"
            )

    def scene_options(self) -> dict:
        return {
            "object": self.object,
            "object_xy": tuple(self.object_xy),
            "pad_contact": self.pad_contact,
            "solver_iterations": self.solver_iterations,
        }

    def replace(self, **changes) -> PushConfig:
        return dataclasses.replace(self, **changes)


def default_config() -> PushConfig:
    """A fresh default config."""
    return PushConfig()


class Push(Task):
    name = "push"
    objects = tuple(OBJECT_FACTS)
    start_poses = PUSH_STARTS

    @property
    def grasp_width(self) -> float:
        return float(OBJECT_FACTS[self.config.object][2])

    def nominal_object_pos(self):
        return (*self.config.object_xy, OBJECT_FACTS[self.config.object][0])

    def target(self) -> jax.Array:
        c = self.config
        x, y = c.object_xy
        return jnp.array([x + c.push_distance, y, OBJECT_FACTS[c.object][0]], dtype=jnp.float32)

    def setup(self, m: mjx.Model, d: mjx.Data, geometry: GripperGeometry, start: Start):
        if self.config.start_pose != "grasped":
            return super().setup(m, d, geometry, start)  # pick_place's start, jaws open
        _, height, width, symmetry = OBJECT_FACTS[self.config.object]
        tcp_z = experts.grasp_tcp_height(jnp.float32(height), jnp.float32(0.0), geometry)
        rot = rot_z(experts.fold_yaw(start.object_yaw, symmetry)) @ start.flange_rot
        flange = jnp.array([start.object_pos[0], start.object_pos[1], tcp_z + geometry.tcp_offset])
        d = solve_flange_ik(m, d, self.idx, flange, rot)
        ids = self.ids
        finger = (width - SQUEEZE) / 2
        qpos = d.qpos.at[ids.finger_qpos].set(finger)
        ctrl = d.ctrl.at[ids.arm_act].set(d.qpos[ids.arm_qpos]).at[ids.width_act].set(0.0)
        return mjx.com_pos(m, mjx.kinematics(m, d.replace(qpos=qpos, ctrl=ctrl)))

    def events(self, state: State, sig: Signals):
        c = self.config
        width = OBJECT_FACTS[c.object][2]
        start = state.start.object_pos
        rise = sig.object_pos[2] - start[2]
        lost = jnp.linalg.norm(sig.object_pos[:2] - sig.tcp[:2]) > LOST_DISTANCE
        updates = {}
        if c.start_pose != "grasped":  # from above: lost only once the jaws have held it
            gripped = state.metrics.gripped | sig.held
            lost = lost & gripped
            updates = {"gripped": gripped}
        events = {
            oc.COLLISION: sig.surface_force > c.collision_force,
            oc.DROP: (rise > c.max_rise) | lost,
            oc.MISSED_GRASP: (sig.opening < oc.MISS_RATIO * width) & ~sig.touching,
            oc.SUCCESS: sig.object_pos[0] - start[0] >= c.push_distance,
        }
        return events, updates

    def expert(self, state: State) -> jax.Array:
        c = self.config
        distance = c.push_distance + PUSH_OVERSHOOT
        if c.start_pose == "grasped":
            return experts.push(state, distance)
        _, height, _, symmetry = OBJECT_FACTS[c.object]
        return experts.push_from_above(state, height, symmetry, distance)
