"""A C MuJoCo + numpy mirror of one task episode: reset, Cartesian controller, observation.

The peers of the compiled MJX loop in `benchmarks.perf.throughput` (the sequential reference and
the threaded `mujoco.rollout` peer) step the scene of `envs.scene.make_model` with C MuJoCo
(float64) and compute the controls with this numpy re-implementation of `envs.controller`:
the same damped-least-squares step on the flange Jacobian (``mujoco.mj_jac`` at the flange
site, as `mujoco.mjx.jac`), the same null-space pull, clamps, gains (`ControllerConfig`) and
joint-limit clipping, and the same servo reference (`ControllerConfig.servo`: held, or
the cubic segment of `envs.controller.servo_segment` per substep). The controller is
vectorised over a leading batch axis [B] (B = 1 for one episode): only the MuJoCo calls
(kinematics, Jacobian) run per episode.

Observations follow `envs.tasks.base.Task.observe` (flange position, 6-D tool rotation, jaw
opening, object pose, task target, pour's cup). Reset follows `Task.reset`: keyframe
``home``, the sampled object pose, kinematics, the task's setup (push: the flange put on
the object by 40 kinematic DLS steps and the jaws closed on it, as `envs.tasks.push`), and
the controller's target at the measured flange pose.

Simplifications (throughput peers, not evaluators): no outcome checks, contact-force
signals or episode freezing (every episode runs its full length, as the compiled loop also
computes every step of a decided episode); the policy's ``grasped`` flag comes from the jaw
opening alone (it only matters with a non-zero ``platform_shift``, which the benchmark does
not use).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs.controller import ArmIndex, ControllerConfig
from envs.tasks.base import ACT_WIDTH, Task


@dataclasses.dataclass
class Target:
    """The controller's target flange pose per episode: pos [B, 3], rot [B, 3, 3]; the
    joint reference at the end of the last period, q_ref and v_ref [B, 7] (None: not
    tracked; the ``cubic`` servos need it, `reset` sets it)."""

    pos: np.ndarray
    rot: np.ndarray
    q_ref: np.ndarray | None = None
    v_ref: np.ndarray | None = None

    def __getitem__(self, i) -> Target:
        def pick(x):
            return None if x is None else x[i]

        return Target(self.pos[i], self.rot[i], pick(self.q_ref), pick(self.v_ref))


@dataclasses.dataclass(frozen=True)
class Arm:
    """Kinematic quantities of B episodes, gathered from their MjData.

    flange [B, 3] flange site position; rot [B, 3, 3] ``tcp`` site rotation; q [B, 7] arm
    joints; jac [B, 6, 7] flange Jacobian (translation rows, then rotation); opening [B];
    object_pos [B, 3]; object_rot [B, 3, 3].
    """

    flange: np.ndarray
    rot: np.ndarray
    q: np.ndarray
    jac: np.ndarray
    opening: np.ndarray
    object_pos: np.ndarray
    object_rot: np.ndarray


class Scene:
    """Static facts of one compiled scene (one gripper) of ``task``."""

    def __init__(self, task: Task, model: mujoco.MjModel, gripper_index: int = 0):
        self.task = task
        self.model = model
        self.idx = ArmIndex.from_model(model)
        self.ids = self.idx.ids
        self.gripper = task.grippers[gripper_index]
        self.config: ControllerConfig = task.controller_config
        self.n_substeps = task.n_substeps
        ids = self.ids
        self.q_lo = model.jnt_range[ids.arm_joint, 0] + self.config.limit_margin
        self.q_hi = model.jnt_range[ids.arm_joint, 1] - self.config.limit_margin
        self.w_lo, self.w_hi = model.actuator_ctrlrange[ids.width_act]
        extra = [np.asarray(task.target(), np.float64)]
        if task.has_cup:
            extra.append(np.asarray(task.cup(), np.float64))
        self.extra_obs = np.concatenate(extra)
        self.key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))


# --- rotations (numpy mirrors of envs.controller) ---------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """[..., 3] -> [..., 3, 3]."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues' formula [..., 3] -> [..., 3, 3], safe at zero."""
    theta2 = np.sum(v * v, axis=-1)
    theta = np.sqrt(theta2 + 1e-30)
    small = theta2 < 1e-12
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(theta) / theta)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / (theta2 + 1e-30))
    k = skew(v)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """Inverse of `rotvec_to_matrix` for angles below pi: [..., 3, 3] -> [..., 3]."""
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    w = np.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]],
        -1,
    )
    sin = np.sin(theta)
    scale = np.where(sin < 1e-6, 0.5 + theta**2 / 12.0, theta / (2.0 * sin + 1e-30))
    return scale[..., None] * w


def rot6(r: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 6]: the first two columns."""
    return np.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


# --- kinematics, observation, controller ------------------------------------------------------


def gather(s: Scene, d: mujoco.MjData) -> tuple[np.ndarray, ...]:
    """One episode's `Arm` fields (unbatched) from ``d`` (kinematics up to date)."""
    ids = s.ids
    mujoco.mj_jacSite(s.model, d, s._jacp, s._jacr, ids.flange_site)
    return (
        d.site_xpos[ids.flange_site].copy(),
        d.site_xmat[ids.tcp_site].reshape(3, 3).copy(),
        d.qpos[ids.arm_qpos].copy(),
        np.concatenate([s._jacp[:, ids.arm_dof], s._jacr[:, ids.arm_dof]], axis=0),
        d.qpos[ids.finger_qpos[0]] + d.qpos[ids.finger_qpos[1]],
        d.xpos[ids.object_body].copy(),
        d.xmat[ids.object_body].reshape(3, 3).copy(),
    )


def stack(rows: list[tuple[np.ndarray, ...]]) -> Arm:
    """`Arm` [B] from B `gather` rows."""
    return Arm(*(np.asarray(x) for x in zip(*rows, strict=True)))


def arm_state(scenes: list[Scene], datas: list[mujoco.MjData]) -> Arm:
    """`Arm` [B] of B episodes, each with its own data (kinematics up to date)."""
    return stack([gather(s, d) for s, d in zip(scenes, datas, strict=True)])


def kinematics(s: Scene, d: mujoco.MjData) -> None:
    """Positions, frames and the quantities the Jacobian needs (``mj_comPos``)."""
    mujoco.mj_kinematics(s.model, d)
    mujoco.mj_comPos(s.model, d)


def observe(scenes: list[Scene], arm: Arm) -> np.ndarray:
    """[B, Do] float32 observations, as `Task.observe`."""
    extra = np.stack([s.extra_obs for s in scenes])
    obs = np.concatenate(
        [arm.flange, rot6(arm.rot), arm.opening[:, None], arm.object_pos, rot6(arm.object_rot)]
        + [extra],
        axis=1,
    )
    return obs.astype(np.float32)


def control(
    scenes: list[Scene], arm: Arm, target: Target, delta: np.ndarray, width: np.ndarray
) -> tuple[np.ndarray, Target]:
    """One controller step of B episodes: (ctrl [B, nu], new target), as `envs.controller`.

    ``delta`` [B, 6] flange displacement (world frame), ``width`` [B] jaw opening target.
    """
    cfg = scenes[0].config
    target_pos = target.pos + delta[:, :3]
    target_rot = rotvec_to_matrix(delta[:, 3:6]) @ target.rot

    err_p = target_pos - arm.flange
    norm_p = np.linalg.norm(err_p, axis=-1, keepdims=True)
    err_p = err_p * np.minimum(1.0, cfg.max_pos_error / (norm_p + 1e-9))
    err_r = matrix_to_rotvec(target_rot @ np.swapaxes(arm.rot, -1, -2))
    norm_r = np.linalg.norm(err_r, axis=-1, keepdims=True)
    err_r = err_r * np.minimum(1.0, cfg.max_rot_error / (norm_r + 1e-9))
    err = np.concatenate([err_p, err_r], axis=-1)  # [B, 6]

    jac = arm.jac  # [B, 6, 7]
    jt = np.swapaxes(jac, -1, -2)
    jjt = jac @ jt + cfg.damping**2 * np.eye(6)
    jpinv = jt @ np.linalg.inv(jjt)  # [B, 7, 6]
    dq = np.einsum("bij,bj->bi", jpinv, err)
    null = np.eye(7) - jpinv @ jac
    home = np.stack([s.idx.home for s in scenes])
    dq = dq + cfg.nullspace_gain * np.einsum("bij,bj->bi", null, home - arm.q)

    q_lo = np.stack([s.q_lo for s in scenes])
    q_hi = np.stack([s.q_hi for s in scenes])
    q_cmd = np.clip(arm.q + dq, q_lo, q_hi)
    w_lo = np.array([s.w_lo for s in scenes])
    w_hi = np.array([s.w_hi for s in scenes])
    ids = scenes[0].ids
    ctrl = np.zeros((len(scenes), scenes[0].model.nu))
    ctrl[:, ids.arm_act] = q_cmd
    ctrl[:, ids.width_act] = np.clip(width, w_lo, w_hi)
    return ctrl, Target(target_pos, target_rot, target.q_ref, target.v_ref)


def servo_controls(s: Scene, target: Target, ctrl: np.ndarray) -> tuple[np.ndarray, Target]:
    """The ``cubic`` servos' controls of one episode over one period, as `envs.tasks.base`:
    (ctrl [n_substeps, nu], the target with the segment's end as its joint reference).

    ``target`` is `control`'s new target (its q_ref/v_ref still those of the last period)
    and ``ctrl`` [nu] its controls.
    """
    m, act, n = s.model, s.ids.arm_act, s.n_substeps
    period = s.task.dt
    q0, v0, q1 = target.q_ref[0], target.v_ref[0], ctrl[act]
    v1 = (q1 - q0) / period
    x = np.arange(1, n + 1)[:, None] / n
    x2, x3 = x * x, x * x * x
    q = (2 * x3 - 3 * x2 + 1) * q0 + (x3 - 2 * x2 + x) * period * v0
    q = q + (3 * x2 - 2 * x3) * q1 + (x3 - x2) * period * v1
    qdot = ((6 * x2 - 6 * x) * q0 + (6 * x - 6 * x2) * q1) / period
    qdot = qdot + (3 * x2 - 4 * x + 1) * v0 + (3 * x2 - 2 * x) * v1
    kp, kv = m.actuator_gainprm[act, 0], -m.actuator_biasprm[act, 2]
    ctrls = np.repeat(ctrl[None], n, axis=0)
    ctrls[:, act] = np.clip(q + kv / kp * qdot, *m.actuator_ctrlrange[act].T)
    return ctrls, Target(target.pos, target.rot, q1[None], v1[None])


def stack_targets(targets: list[Target]) -> Target:
    """One `Target` of B episodes from B single-episode ones (as `reset` returns them)."""

    def cat(name):
        rows = [getattr(t, name) for t in targets]
        return None if rows[0] is None else np.concatenate(rows)

    return Target(cat("pos"), cat("rot"), cat("q_ref"), cat("v_ref"))


def servo_batch(scenes: list[Scene], target: Target, ctrl: np.ndarray) -> tuple[np.ndarray, Target]:
    """The servos' controls of B episodes over one period: ctrl [B, n_substeps, nu] (the
    period's controls held for ``hold``, `servo_controls` per episode for ``cubic``) and the
    target with the new joint references."""
    n = scenes[0].n_substeps
    if scenes[0].config.servo != "cubic":
        return np.repeat(ctrl[:, None], n, axis=1), target
    rows = [servo_controls(s, target[b : b + 1], ctrl[b]) for b, s in enumerate(scenes)]
    ctrls = np.stack([c for c, _ in rows])
    new = stack_targets([t for _, t in rows])
    return ctrls, Target(target.pos, target.rot, new.q_ref, new.v_ref)


def _flange_ik(s: Scene, d: mujoco.MjData, goal: Target, iterations: int = 40) -> None:
    """`envs.tasks.base.solve_flange_ik`: kinematic DLS steps of the controller to ``goal``."""
    ids = s.ids
    for _ in range(iterations):
        kinematics(s, d)
        ctrl, _ = control([s], arm_state([s], [d]), goal, np.zeros((1, 6)), np.zeros(1))
        d.qpos[ids.arm_qpos] = ctrl[0, ids.arm_act]


def _tcp_start(s: Scene, d: mujoco.MjData) -> None:
    """`envs.tasks.base.Task.setup` with ``start_pose="tcp"``: the TCP at `REFERENCE_TCP`."""
    from envs.tasks.base import REFERENCE_TCP

    rot = d.site_xmat[s.ids.tcp_site].reshape(3, 3).copy()
    flange = np.asarray(REFERENCE_TCP) - rot[:, 2] * s.gripper.tcp_offset
    _flange_ik(s, d, Target(flange[None], rot[None]))
    d.ctrl[s.ids.arm_act] = d.qpos[s.ids.arm_qpos]


def _push_setup(s: Scene, d: mujoco.MjData, object_pos: np.ndarray, object_yaw: float):
    """`envs.tasks.push.Push.setup`: flange over the object by kinematic DLS, jaws closed."""
    from envs.tasks import experts
    from envs.tasks.push import OBJECT_FACTS, SQUEEZE

    _, height, width, symmetry = OBJECT_FACTS[s.task.config.object]
    g = s.gripper
    pad_half = g.pad_height / 2
    tcp_z = max(height - experts.GRASP_DEPTH - pad_half, experts.TABLE_CLEARANCE + pad_half)
    yaw = float(np.mod(object_yaw + symmetry / 2, symmetry) - symmetry / 2)
    c, sn = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    home_rot = d.site_xmat[s.ids.tcp_site].reshape(3, 3).copy()
    goal = Target(
        np.array([[object_pos[0], object_pos[1], tcp_z + g.tcp_offset]]), (rz @ home_rot)[None]
    )
    ids = s.ids
    _flange_ik(s, d, goal)
    d.qpos[ids.finger_qpos] = (width - SQUEEZE) / 2
    d.ctrl[ids.arm_act] = d.qpos[ids.arm_qpos]
    d.ctrl[ids.width_act] = 0.0


def reset(s: Scene, d: mujoco.MjData, object_pos, object_yaw: float) -> Target:
    """Resets ``d`` as `Task.reset` with the object at ``object_pos`` [3], ``object_yaw``.

    Returns the controller's initial target (the measured flange pose); ``d`` ends with
    `mujoco.mj_forward` done.
    """
    m, ids = s.model, s.ids
    mujoco.mj_resetDataKeyframe(m, d, s.key)
    qa = ids.object_qpos
    d.qpos[qa : qa + 3] = np.asarray(object_pos, np.float64)
    d.qpos[qa + 3 : qa + 7] = [np.cos(object_yaw / 2), 0.0, 0.0, np.sin(object_yaw / 2)]
    kinematics(s, d)
    start_pose = getattr(s.task.config, "start_pose", "joint")
    if start_pose == "grasped":  # push's default
        _push_setup(s, d, np.asarray(object_pos), float(object_yaw))
    elif start_pose == "tcp":
        _tcp_start(s, d)
    mujoco.mj_forward(m, d)
    q = d.qpos[ids.arm_qpos].copy()[None]
    return Target(
        d.site_xpos[ids.flange_site].copy()[None],
        d.site_xmat[ids.tcp_site].reshape(1, 3, 3),
        q,
        np.zeros_like(q),
    )


def substeps(s: Scene, d: mujoco.MjData, ctrl: np.ndarray) -> None:
    """``n_substeps`` `mujoco.mj_step` (one control period) with ``ctrl``: [nu] held for
    the period, or [n_substeps, nu], one row per substep."""
    rows = np.broadcast_to(ctrl, (s.n_substeps, ctrl.shape[-1]))
    for row in rows:
        d.ctrl[:] = row
        mujoco.mj_step(s.model, d)


def step(
    s: Scene, d: mujoco.MjData, target: Target, action: np.ndarray, arm: Arm | None = None
) -> Target:
    """One control step of one episode: controller, then `substeps`; returns the new target.

    ``d`` must have up-to-date kinematics (after `reset` or a previous `step`: MuJoCo's
    data after ``mj_step`` holds the kinematics of the last substep's start, as MJX's);
    ``arm`` is ``arm_state([s], [d])`` if already gathered.
    """
    arm = arm_state([s], [d]) if arm is None else arm
    action = np.asarray(action, np.float64)[None]
    ctrl, target = control([s], arm, target, action[:, :6], action[:, ACT_WIDTH])
    ctrl = ctrl[0]
    if s.config.servo == "cubic":
        ctrl, target = servo_controls(s, target, ctrl)
    substeps(s, d, ctrl)
    return target


def replay(
    s: Scene, d: mujoco.MjData, object_pos, object_yaw: float, actions: np.ndarray
) -> np.ndarray:
    """One episode's actions [T, 7] from `reset` with the given object pose: the observation
    before each action [T, Do]; ``d`` holds the state after the last one."""
    target = reset(s, d, np.asarray(object_pos), float(object_yaw))
    rows = []
    for action in actions:
        arm = arm_state([s], [d])
        rows.append(observe([s], arm)[0])
        target = step(s, d, target, action, arm)
    return np.stack(rows)
