"""Cartesian controller in JAX: flange displacement + width target -> actuator controls.

The controller integrates the commanded 6-D flange displacement (dx, dy, dz in the world
frame, then a world-frame rotation vector) into a target pose that it keeps in its state,
and each control step computes joint position targets by one damped-least-squares (DLS)
step on the MJX Jacobian of the flange, from the measured pose towards that target, with a
null-space pull towards the home posture and joint-limit clipping. The same code drives
every arm. Keeping the target (instead of re-anchoring at the measured pose) means servo lag
does not accumulate over a trajectory, and a target pushed into a surface builds up force,
as a real position-controlled arm does.

How the joint servos reach each new target is `ControllerConfig.servo` (`SERVOS`):

- ``cubic`` (the default): the reference moves from the previous target to the new one along a cubic
  Hermite segment per control period, evaluated at every physics substep, with velocity
  continuous across ticks and fed forward to the servos (`servo_segment`, `servo_ctrl`), as
  a real arm's joint interpolator does between the ticks of a slower command stream. A step
  in the reference of a stiff servo is an impulse of joint acceleration; spread over the
  period it is not, so a grasped object feels no jolt at the tick.
- ``hold``: the position servos get the new joint targets at the control tick and hold them
  for the whole control period (a step in the reference at 10 Hz). It was the only
  controller, and the default, until the Kuka's pour showed its jolts; the results measured
  with it say so (`envs.tasks.FORMER_DEFAULTS`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs.checks import check_range
from envs.geometry import matrix_to_rotvec, rotvec_to_matrix
from envs.scene import SceneIds, scene_ids

SERVOS = ("hold", "cubic")  # ControllerConfig.servo


def check_servo(value) -> None:
    if value not in SERVOS:
        raise ValueError(f"servo={value!r} is unknown: allowed {', '.join(SERVOS)}")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Gains of the DLS step (validated at construction).

    Attributes:
      damping: DLS damping lambda (m); larger is more robust near singularities.
      nullspace_gain: fraction of the home-posture error corrected per step in the
        Jacobian's null space.
      max_pos_error: position error clamp per step (m).
      max_rot_error: rotation error clamp per step (rad).
      limit_margin: distance kept from joint limits (rad).
      servo: how the joint servos reach each new target (`SERVOS`, module docstring).
    """

    damping: float = 0.02
    nullspace_gain: float = 0.1
    max_pos_error: float = 0.08
    max_rot_error: float = 0.4
    limit_margin: float = 0.02
    servo: str = "cubic"

    def __post_init__(self):
        check_servo(self.servo)
        for name, lo, hi in (
            ("damping", 0.0, 1.0),
            ("nullspace_gain", 0.0, 1.0),
            ("max_pos_error", 0.0, 1.0),
            ("max_rot_error", 0.0, 3.2),
            ("limit_margin", 0.0, 0.5),
        ):
            check_range(name, getattr(self, name), lo, hi)


@struct.dataclass
class ControllerState:
    """Target flange pose: ``pos`` [3] (m) and ``rot`` [3, 3] (world-from-tool rotation);
    the joint reference at the end of the last control period, ``q_ref`` [7] (rad) and
    ``v_ref`` [7] (rad/s) (``cubic`` servos start the next segment there; ``hold`` keeps
    them as they were set at the reset)."""

    pos: jax.Array
    rot: jax.Array
    q_ref: jax.Array
    v_ref: jax.Array


@dataclasses.dataclass(frozen=True)
class ArmIndex:
    """Static indices the controller needs (from `scene_ids`) plus the home posture."""

    ids: SceneIds
    home: np.ndarray

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> ArmIndex:
        ids = scene_ids(m)
        return cls(ids=ids, home=np.asarray(m.key_qpos[0][ids.arm_qpos]))


def flange_pose(idx: ArmIndex, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Measured flange position [3] and tool rotation [3, 3] (the ``tcp`` site's frame)."""
    return d.site_xpos[idx.ids.flange_site], d.site_xmat[idx.ids.tcp_site].reshape(3, 3)


def init_controller(idx: ArmIndex, d: mjx.Data) -> ControllerState:
    """Targets the measured pose, the joint reference at rest at the measured joints (call
    after `mjx.forward` / a step)."""
    pos, rot = flange_pose(idx, d)
    q = d.qpos[idx.ids.arm_qpos]
    return ControllerState(pos=pos, rot=rot, q_ref=q, v_ref=jnp.zeros_like(q))


def servo_segment(
    q0: jax.Array, v0: jax.Array, q1: jax.Array, period: float, n: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The ``cubic`` servos' joint reference over one control period.

    A cubic Hermite segment from ``q0`` with velocity ``v0`` to ``q1`` with velocity
    ``v1 = (q1 - q0) / period`` (the period's mean velocity, so a target moving at constant
    speed is followed without ripple, and the next segment starts where this one ends, at
    the same velocity), sampled at the ends of the ``n`` substeps (the last sample is q1).

    Returns:
      (q [n, 7], qdot [n, 7], v1 [7]).
    """
    v1 = (q1 - q0) / period
    s = jnp.arange(1, n + 1, dtype=q0.dtype)[:, None] / n
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, 3 * s2 - 2 * s3, s3 - s2
    q = h00 * q0 + h10 * period * v0 + h01 * q1 + h11 * period * v1
    d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, 6 * s - 6 * s2, 3 * s2 - 2 * s
    qdot = (d00 * q0 + d01 * q1) / period + d10 * v0 + d11 * v1
    return q, qdot, v1


def servo_ctrl(m: mjx.Model, idx: ArmIndex, q: jax.Array, qdot: jax.Array) -> jax.Array:
    """Arm actuator controls [..., 7] that make the position servos track ``q`` with
    velocity ``qdot``: MuJoCo's position actuator applies kp (ctrl - q) - kv q', so
    ctrl = q_ref + (kv / kp) q'_ref gives kp (q_ref - q) + kv (q'_ref - q'). Clipped to the
    actuators' control range."""
    act = idx.ids.arm_act
    kp = m.actuator_gainprm[act, 0]
    kv = -m.actuator_biasprm[act, 2]
    ctrl = q + (kv / kp) * qdot
    return jnp.clip(ctrl, m.actuator_ctrlrange[act, 0], m.actuator_ctrlrange[act, 1])


def control(
    m: mjx.Model,
    d: mjx.Data,
    idx: ArmIndex,
    state: ControllerState,
    delta: jax.Array,
    width: jax.Array,
    config: ControllerConfig = ControllerConfig(),
) -> tuple[jax.Array, ControllerState]:
    """One control step.

    Args:
      m, d: the scene and its current data (kinematics up to date).
      idx: static indices of the scene structure.
      state: the controller's target pose.
      delta: [6] flange displacement (dx, dy, dz, rx, ry, rz), world frame (m, rad).
      width: [] jaw opening target (m), clipped to the gripper's range.
      config: DLS gains.

    Returns:
      (ctrl [nu], new state).
    """
    ids = idx.ids
    target_pos = state.pos + delta[:3]
    target_rot = rotvec_to_matrix(delta[3:]) @ state.rot
    pos, rot = flange_pose(idx, d)

    err_p = target_pos - pos
    err_p = err_p * jnp.minimum(1.0, config.max_pos_error / (jnp.linalg.norm(err_p) + 1e-9))
    err_r = matrix_to_rotvec(target_rot @ rot.T)
    err_r = err_r * jnp.minimum(1.0, config.max_rot_error / (jnp.linalg.norm(err_r) + 1e-9))
    err = jnp.concatenate([err_p, err_r])

    jacp, jacr = mjx.jac(m, d, pos, ids.flange_body)
    jac = jnp.concatenate([jacp[ids.arm_dof].T, jacr[ids.arm_dof].T], axis=0)  # [6, 7]
    jjt = jac @ jac.T + config.damping**2 * jnp.eye(6)
    jpinv = jac.T @ jnp.linalg.solve(jjt, jnp.eye(6))  # [7, 6]
    q = d.qpos[ids.arm_qpos]
    dq = jpinv @ err
    null = jnp.eye(7) - jpinv @ jac
    dq = dq + config.nullspace_gain * (null @ (jnp.asarray(idx.home) - q))

    lo = m.jnt_range[ids.arm_joint, 0] + config.limit_margin
    hi = m.jnt_range[ids.arm_joint, 1] - config.limit_margin
    q_cmd = jnp.clip(q + dq, lo, hi)
    w_lo, w_hi = m.actuator_ctrlrange[ids.width_act, 0], m.actuator_ctrlrange[ids.width_act, 1]
    ctrl = jnp.zeros(m.nu)
    ctrl = ctrl.at[ids.arm_act].set(q_cmd)
    ctrl = ctrl.at[ids.width_act].set(jnp.clip(width, w_lo, w_hi))
    return ctrl, state.replace(pos=target_pos, rot=target_rot)


def solve_flange_ik(
    m: mjx.Model,
    d: mjx.Data,
    idx: ArmIndex,
    pos: jax.Array,
    rot: jax.Array,
    iterations: int = 40,
) -> mjx.Data:
    """Arm joints that put the flange at ``pos`` [3] with tool rotation ``rot`` [3, 3].

    Kinematics only (no dynamics): repeated damped-least-squares steps of the controller
    from the current joints. Returns ``d`` with the new arm ``qpos`` and kinematics updated.
    """
    arm = idx.ids.arm_qpos
    rest = jnp.zeros(len(arm), dtype=pos.dtype)
    target = ControllerState(pos=pos, rot=rot, q_ref=rest, v_ref=rest)

    def body(_, d):
        d = mjx.com_pos(m, mjx.kinematics(m, d))
        ctrl, _ = control(m, d, idx, target, jnp.zeros(6), jnp.float32(0.0))
        return d.replace(qpos=d.qpos.at[arm].set(ctrl[idx.ids.arm_act]))

    d = jax.lax.fori_loop(0, iterations, body, d)
    return mjx.com_pos(m, mjx.kinematics(m, d))
