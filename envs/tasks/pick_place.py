"""pick_place: pick the block (seen) or banana (unseen) off the table, place it on the platform.

Outcome rules (thresholds in `envs.tasks.outcomes`; the first step any fires decides):

- collision: pads or palm push on the table or platform with more than ``collision_force``
  (N, default 10: grazing contacts stay under 1 N, a position-servoed arm driven into a
  surface builds tens to hundreds of N);
- drop: the object was lifted (held `LIFT_MIN` above its start) and is back at table level
  (its origin within 1 cm of its resting height on the table) with no pad touching it: it
  fell off the jaws or the platform;
- missed_grasp: the jaws closed on nothing (opening below `MISS_RATIO` x the object's width
  with neither pad touching it);
- success: the object rests on the platform top (origin within 1 cm of its resting height
  there, inside the footprint, slower than `REST_SPEED`) and is released (no pad touches it,
  jaws open wider than the object by `RELEASE_MARGIN`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from envs import props
from envs.checks import check_range
from envs.controller import check_servo
from envs.scene import SOLVER_ITERATIONS, SceneOptions
from envs.tasks import experts
from envs.tasks import outcomes as oc
from envs.tasks.base import SurfaceModel, Task, as_tuple, check_start_pose
from envs.tasks.state import Signals, State

PLACE_Z_TOL = 0.01  # m, origin height band of "resting on the surface"

# Per object: (resting height of the origin, height, grasp width, yaw symmetry period).
OBJECT_FACTS = {
    "block": (props.BLOCK_SIZE / 2, props.BLOCK_SIZE, props.BLOCK_SIZE, math.pi / 2),
    "banana": (props.BANANA_RADIUS, 2 * props.BANANA_RADIUS, 2 * props.BANANA_RADIUS, math.pi),
}


@dataclasses.dataclass(frozen=True)
class PickPlaceConfig:
    """pick_place settings (validated at construction; `dataclasses.replace` to change).

    Attributes:
      object: "block" (seen in training) or "banana" (unseen).
      platform_h: platform top height (m): 0.09 in training, 0.22 in case 3.
      object_xy: nominal object position on the table (m).
      platform_xy: platform centre (m).
      position_noise: half-range of the uniform object position offset in x and y (m).
      yaw_noise: half-range of the uniform object yaw (rad).
      max_steps: episode length limit in control steps (10 Hz).
      collision_force: gripper-vs-table/platform force that counts as a collision (N).
      start_pose: "tcp" (the TCP starts where G0's does) or "joint" (the robot's home
        joints); see `envs.tasks.base.START_POSES`.
      pad_contact: "box" (the pads themselves meet the table and platform) or "edge" (a
        capsule along each pad's lower edge does: fewer contacts); `envs.scene.PAD_CONTACTS`.
      solver_iterations: the constraint solver's iterations (5, the default and every shipped
        record's; `envs.scene.SceneOptions`).
      servo: how the joint servos reach each control tick's targets: "cubic" (the default)
        or "hold" (the default until the cubic servos; `envs.controller.SERVOS`).
    """

    object: str = "block"
    platform_h: float = 0.09
    object_xy: tuple[float, float] = SceneOptions.object_xy
    platform_xy: tuple[float, float] = SceneOptions.platform_xy
    position_noise: float = 0.03
    yaw_noise: float = math.radians(30.0)
    max_steps: int = 100
    collision_force: float = oc.DEFAULT_COLLISION_FORCE
    start_pose: str = "tcp"
    pad_contact: str = "box"
    solver_iterations: int = SOLVER_ITERATIONS
    servo: str = "cubic"

    def __post_init__(self):
        as_tuple(self, "object_xy", "platform_xy")
        SceneOptions(**self.scene_options())  # validates object, platform_h, positions
        check_servo(self.servo)
        check_range("position_noise", self.position_noise, 0.0, 0.05)
        check_range("yaw_noise", self.yaw_noise, 0.0, math.pi / 2)
        check_range("max_steps", self.max_steps, 1, 10_000, integer=True)
        check_range("collision_force", self.collision_force, 0.1, 1000.0)
        check_start_pose(self.start_pose)

    def scene_options(self) -> dict:
        return {
            "object": self.object,
            "platform_h": self.platform_h,
            "object_xy": tuple(self.object_xy),
            "platform_xy": tuple(self.platform_xy),
            "pad_contact": self.pad_contact,
            "solver_iterations": self.solver_iterations,
        }

    def replace(self, **changes) -> PickPlaceConfig:
        return dataclasses.replace(self, **changes)


def default_config() -> PickPlaceConfig:
    """A fresh default config."""
    return PickPlaceConfig()


class PickPlace(Task):
    name = "pick_place"
    objects = tuple(OBJECT_FACTS)

    @property
    def grasp_width(self) -> float:
        return float(OBJECT_FACTS[self.config.object][2])

    @property
    def platform_shift(self) -> float:
        return float(self.config.platform_h - default_config().platform_h)

    def surface_model(self) -> SurfaceModel:
        c = self.config
        return SurfaceModel(
            platform_top=c.platform_h,
            platform_center=c.platform_xy,
            platform_half=props.PLATFORM_HALF,
        )

    def nominal_object_pos(self):
        rest = OBJECT_FACTS[self.config.object][0]
        return (*self.config.object_xy, rest)

    def target(self) -> jax.Array:
        c = self.config
        return jnp.array([c.platform_xy[0], c.platform_xy[1], c.platform_h], dtype=jnp.float32)

    def events(self, state: State, sig: Signals):
        c = self.config
        rest, _, width, _ = OBJECT_FACTS[c.object]
        m = state.metrics
        pos = sig.object_pos
        lifted = m.lifted | (sig.held & (pos[2] > state.start.object_pos[2] + oc.LIFT_MIN))
        on_table = pos[2] < rest + PLACE_Z_TOL
        half = jnp.asarray(props.PLATFORM_HALF)
        inside = jnp.all(jnp.abs(pos[:2] - jnp.asarray(c.platform_xy)) < half)
        on_platform = inside & (jnp.abs(pos[2] - (c.platform_h + rest)) < PLACE_Z_TOL)
        at_rest = jnp.linalg.norm(sig.object_vel) < oc.REST_SPEED
        released = ~sig.touching & (sig.opening > width + oc.RELEASE_MARGIN)
        events = {
            oc.COLLISION: sig.surface_force > c.collision_force,
            oc.DROP: lifted & on_table & ~sig.touching,
            oc.MISSED_GRASP: (sig.opening < oc.MISS_RATIO * width) & ~sig.touching,
            oc.SUCCESS: lifted & on_platform & at_rest & released,
        }
        return events, {"lifted": lifted}

    def expert(self, state: State) -> jax.Array:
        c = self.config
        _, height, _, symmetry = OBJECT_FACTS[c.object]
        return experts.pick_place(state, height, symmetry, c.platform_xy, c.platform_h)
