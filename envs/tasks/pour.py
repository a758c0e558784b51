"""pour: grasp the teapot on the platform, tilt its spout over the cup, put it back.

Pouring is judged geometrically (no particles): the spout tip (site ``spout_tip``) is "over
the cup" when it lies inside the cup's opening, shrunk by `CUP_MARGIN`, horizontally, and
between `MOUTH_BELOW` below and `MOUTH_ABOVE` above the rim; the teapot is "tilted" when the
angle between its z axis and the vertical exceeds ``pour_angle``.

Outcome rules (thresholds in `envs.tasks.outcomes`; the first step any fires decides):

- collision: pads or palm push on the table or platform with more than ``collision_force``;
- spill: tilted while the spout tip is not over the cup;
- drop: the teapot was lifted, no pad touches it, and it is more than 2 cm below its start
  height (it fell off the jaws or the platform);
- missed_grasp: the jaws closed on nothing (opening below `MISS_RATIO` x the post's width
  with neither pad touching the teapot);
- success: it has poured (tilted with the tip over the cup, latched), and it rests upright
  (tilt < `UPRIGHT`) on the platform (origin within 1 cm of its start height, inside the
  footprint, slower than `REST_SPEED`), released.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from envs import physics, props
from envs.checks import check_range
from envs.controller import check_servo
from envs.geometry import tilt_angle
from envs.scene import SOLVER_ITERATIONS, SceneOptions
from envs.tasks import experts
from envs.tasks import outcomes as oc
from envs.tasks.base import SurfaceModel, Task, as_tuple, check_start_pose
from envs.tasks.state import Signals, State

TEAPOT_REST = 0.04  # m, origin above the surface (half the pot's height)
POST_WIDTH = 0.024  # m, grip post across the jaws
CUP_MARGIN = 0.01  # m, the tip must be this far inside the cup's inner walls
MOUTH_BELOW = 0.03  # m
MOUTH_ABOVE = 0.10  # m
UPRIGHT = math.radians(15.0)
PLACE_Z_TOL = 0.01  # m
DROP_DEPTH = 0.02  # m
TILT_MARGIN = math.radians(12.0)  # the expert tilts this far beyond the pour angle
POUR_REACH = 0.115  # m, expert: pot centre behind the cup centre (the tilted tip's reach)
POUR_HEIGHT = 0.07  # m, expert: pot centre above the rim while tilting
CARRY_HEIGHT = 0.05  # m, expert: lift of the teapot while carrying


@dataclasses.dataclass(frozen=True)
class PourConfig:
    """pour settings (validated at construction).

    Attributes:
      platform_h: platform top height (m); the teapot starts and ends there.
      object_xy: nominal teapot (and platform) position (m).
      cup_xy: cup centre (m).
      position_noise: half-range of the uniform teapot offset on the platform (m).
      yaw_noise: half-range of the uniform teapot yaw (rad).
      object_yaw: nominal teapot yaw (rad): pi/2 (the default) points the spout along +y,
        sideways towards the cup, a pour the Kuka's wrist can reach; 0 along +x, away from
        the robot, the default until the cubic servos, where the Kuka's tilt runs joint 6
        into its limit (`results/README.md`).
      pour_angle: tilt (rad) past which the teapot pours (or spills).
      max_steps: episode length limit (control steps, 10 Hz).
      collision_force: gripper-vs-table/platform force that counts as a collision (N).
      return_height: expert: lift of the pot above its grasp on the way back (m); the way
        out lifts it `CARRY_HEIGHT` (0.05), the default for both.
      start_pose: "tcp" (the TCP starts where G0's does) or "joint" (the robot's home
        joints); see `envs.tasks.base.START_POSES`.
      pad_contact: "box" (the pads themselves meet the table and platform) or "edge" (a
        capsule along each pad's lower edge does: fewer contacts); `envs.scene.PAD_CONTACTS`.
      solver_iterations: the constraint solver's iterations (5, the default and every shipped
        record's; `envs.scene.SceneOptions`).
      servo: how the joint servos reach each control tick's targets: "cubic" (the default)
        or "hold" (the default until the cubic servos; `envs.controller.SERVOS`).
      tilt_map: whether the adapting methods map the tool's tilt between grippers by the
        paper's eq. 2 (`dpadapt_jax.adaptation.observe_angle` / `adapt_angle`; where the
        TCP offsets differ). Off, they adapt the flange height and the opening alone, and
        the new gripper tilts as the base one did. Eq. 2 keeps the TCP's lateral swing,
        so on a longer tool it turns less: the pot, held rigidly, with it
        (`results/README.md`, the tilt map at work).
    """

    platform_h: float = 0.09
    object_xy: tuple[float, float] = SceneOptions.object_xy
    cup_xy: tuple[float, float] = SceneOptions.cup_xy
    position_noise: float = 0.01
    yaw_noise: float = math.radians(10.0)
    object_yaw: float = math.pi / 2
    pour_angle: float = math.radians(45.0)
    max_steps: int = 140
    collision_force: float = oc.DEFAULT_COLLISION_FORCE
    return_height: float = CARRY_HEIGHT
    start_pose: str = "tcp"
    pad_contact: str = "box"
    solver_iterations: int = SOLVER_ITERATIONS
    servo: str = "cubic"
    tilt_map: bool = True

    def __post_init__(self):
        as_tuple(self, "object_xy", "cup_xy")
        SceneOptions(**self.scene_options())
        check_servo(self.servo)
        if not isinstance(self.tilt_map, bool):
            raise ValueError(f"tilt_map {self.tilt_map!r}: allowed true, false")
        check_range("position_noise", self.position_noise, 0.0, 0.02)
        check_range("yaw_noise", self.yaw_noise, 0.0, math.radians(30.0))
        check_range("object_yaw", self.object_yaw, -math.pi, math.pi)
        check_range("return_height", self.return_height, 0.02, 0.15)
        check_range("pour_angle", self.pour_angle, math.radians(20.0), math.radians(75.0))
        check_range("max_steps", self.max_steps, 1, 10_000, integer=True)
        check_range("collision_force", self.collision_force, 0.1, 1000.0)
        check_start_pose(self.start_pose)

    def scene_options(self) -> dict:
        return {
            "platform_h": self.platform_h,
            "object_xy": tuple(self.object_xy),
            "cup_xy": tuple(self.cup_xy),
            "pad_contact": self.pad_contact,
            "solver_iterations": self.solver_iterations,
        }

    def replace(self, **changes) -> PourConfig:
        return dataclasses.replace(self, **changes)


def default_config() -> PourConfig:
    """A fresh default config."""
    return PourConfig()


class Pour(Task):
    name = "pour"
    has_cup = True
    # The Kuka's pour uses up to 16 contacts and 49 rows a world (results/perf/
    # contacts_pour_kuka_cpu.json), more than pick-and-place's 14 and 43.
    warp_sizes_default = physics.WarpSizes(contacts=24, rows=74)
    objects = ("teapot",)

    @property
    def adapts_rotation(self) -> bool:
        """The config's ``tilt_map``: pour tilts the tool, so by default its adapting methods
        map the tilt (eq. 2)."""
        return self.config.tilt_map

    @property
    def grasp_width(self) -> float:
        return POST_WIDTH

    def surface_model(self) -> SurfaceModel:
        c = self.config  # the platform under the teapot's start, where it goes back
        return SurfaceModel(
            platform_top=c.platform_h,
            platform_center=c.object_xy,
            platform_half=props.PLATFORM_HALF,
        )

    def nominal_object_pos(self):
        return (*self.config.object_xy, self.config.platform_h + TEAPOT_REST)

    def sample_object(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        pos, yaw = super().sample_object(rng)
        return pos, yaw + self.config.object_yaw

    def target(self) -> jax.Array:
        c = self.config
        return jnp.array([c.object_xy[0], c.object_xy[1], c.platform_h], dtype=jnp.float32)

    def cup(self) -> jax.Array:
        return jnp.array([*self.config.cup_xy, props.CUP_HEIGHT], dtype=jnp.float32)

    def spout_tip(self, object_pos: jax.Array, object_rot: jax.Array) -> jax.Array:
        return object_pos + object_rot @ jnp.asarray(experts.TEAPOT_SPOUT_TIP)

    def over_cup(self, tip: jax.Array) -> jax.Array:
        """Whether the spout tip [3] lies in the cup's opening (see the module docstring)."""
        cup = self.cup()
        inside = jnp.all(jnp.abs(tip[:2] - cup[:2]) < props.CUP_RADIUS - CUP_MARGIN)
        return inside & (tip[2] > cup[2] - MOUTH_BELOW) & (tip[2] < cup[2] + MOUTH_ABOVE)

    def events(self, state: State, sig: Signals):
        c = self.config
        m = state.metrics
        pos = sig.object_pos
        start_z = state.start.object_pos[2]
        lifted = m.lifted | (sig.held & (pos[2] > start_z + oc.LIFT_MIN))
        tilt = tilt_angle(sig.object_rot)
        tilted = tilt > c.pour_angle
        over = self.over_cup(self.spout_tip(pos, sig.object_rot))
        poured = m.poured | (tilted & over)
        half = jnp.asarray(props.PLATFORM_HALF)
        inside = jnp.all(jnp.abs(pos[:2] - jnp.asarray(c.object_xy)) < half)
        on_platform = inside & (jnp.abs(pos[2] - (c.platform_h + TEAPOT_REST)) < PLACE_Z_TOL)
        at_rest = jnp.linalg.norm(sig.object_vel) < oc.REST_SPEED
        released = ~sig.touching & (sig.opening > POST_WIDTH + oc.RELEASE_MARGIN)
        events = {
            oc.COLLISION: sig.surface_force > c.collision_force,
            oc.DROP: lifted & (pos[2] < start_z - DROP_DEPTH) & ~sig.touching,
            oc.SPILL: tilted & ~over,
            oc.MISSED_GRASP: (sig.opening < oc.MISS_RATIO * POST_WIDTH) & ~sig.touching,
            oc.SUCCESS: poured & (tilt < UPRIGHT) & on_platform & at_rest & released,
        }
        return events, {"lifted": lifted, "poured": poured}

    def expert(self, state: State) -> jax.Array:
        c = self.config
        return experts.pour(
            state,
            (c.cup_xy[0], c.cup_xy[1], props.CUP_HEIGHT),
            tilt=c.pour_angle + TILT_MARGIN,
            reach=POUR_REACH,
            pour_height=POUR_HEIGHT,
            carry_height=CARRY_HEIGHT,
            post_width=POST_WIDTH,
            return_height=c.return_height,
        )
