"""The episode state of a task and its parts: gripper geometry, start, metrics, signals.

`State` is one episode (batch it with `envs.batching.batched`); its fields are traced, so
episodes of different grippers share one compiled program. `Signals` are what one control
step measured, from which a task's `events` decide the outcome.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from envs.controller import ControllerState
from envs.grippers import GripperSpec
from envs.tasks import outcomes as oc


@struct.dataclass
class GripperGeometry:
    """The true gripper geometry as traced arrays (scalars per episode, or [G] stacked).

    These are what experts (and adaptation code) may read; all lengths in metres.
    """

    tcp_offset: jax.Array
    max_opening: jax.Array
    pad_height: jax.Array
    pad_width: jax.Array
    finger_thickness: jax.Array
    finger_length: jax.Array

    @property
    def fingertip_offset(self) -> jax.Array:
        return self.tcp_offset + self.pad_height / 2

    @classmethod
    def stack(cls, specs: Sequence[GripperSpec]) -> GripperGeometry:
        fields = [f.name for f in dataclasses.fields(cls)]
        return cls(
            **{f: jnp.asarray([getattr(s, f) for s in specs], dtype=jnp.float32) for f in fields}
        )


@struct.dataclass
class Start:
    """The episode's initial conditions: sampled object pose and initial flange target.

    object_pos [3]; object_yaw []; flange_pos [3]; flange_rot [3, 3].
    """

    object_pos: jax.Array
    object_yaw: jax.Array
    flange_pos: jax.Array
    flange_rot: jax.Array


@struct.dataclass
class Metrics:
    """Per-episode metrics, latched over time (scalars per episode).

    outcome: int32, `outcomes.RUNNING` until decided, then the outcome code (never changes).
    done_step: int32, the control step (0-based) whose result decided the outcome, else -1.
    lifted: the object has been held `LIFT_MIN` above its start.
    poured: pour only: tilted past the pour angle with the spout over the cup.
    gripped: push from above only: both pads have held the object at some step.
    max_surface_force: largest gripper-vs-table/platform normal force so far (N).
    max_rise: largest object height above its start so far (m).
    """

    outcome: jax.Array
    done_step: jax.Array
    lifted: jax.Array
    poured: jax.Array
    gripped: jax.Array
    max_surface_force: jax.Array
    max_rise: jax.Array

    @classmethod
    def initial(cls) -> Metrics:
        return cls(
            outcome=jnp.int32(oc.RUNNING),
            done_step=jnp.int32(-1),
            lifted=jnp.array(False),
            poured=jnp.array(False),
            gripped=jnp.array(False),
            max_surface_force=jnp.float32(0.0),
            max_rise=jnp.float32(0.0),
        )


@struct.dataclass
class State:
    """One episode. Batched states carry a leading [B] axis on every leaf.

    data: the MJX data; ctrl: the controller's target flange pose; obs: [Do] observation of
    ``data``; t: int32 control steps taken; config: int32 index into `Task.grippers`;
    gripper: that gripper's `GripperGeometry`; start: `Start`; metrics: `Metrics`.
    """

    data: mjx.Data
    ctrl: ControllerState
    obs: jax.Array
    t: jax.Array
    config: jax.Array
    gripper: GripperGeometry
    start: Start
    metrics: Metrics

    @property
    def done(self) -> jax.Array:
        return self.metrics.outcome >= 0


@struct.dataclass
class Signals:
    """What the physics of one control step tells a task's outcome rules.

    surface_force: max over substeps of the gripper-vs-table/platform normal force (N).
    pad_force: [2] normal force of the left / right pad on the object at the step's end (N).
    opening: measured jaw opening (m). tcp: [3] TCP position. object_pos: [3];
    object_rot: [3, 3]; object_vel: [3] linear velocity (m/s).
    """

    surface_force: jax.Array
    pad_force: jax.Array
    opening: jax.Array
    tcp: jax.Array
    object_pos: jax.Array
    object_rot: jax.Array
    object_vel: jax.Array

    @property
    def held(self) -> jax.Array:
        return jnp.all(self.pad_force > oc.HOLD_FORCE)

    @property
    def touching(self) -> jax.Array:
        return jnp.any(self.pad_force > oc.HOLD_FORCE)
