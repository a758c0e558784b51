"""What every task shares: observations, contact forces and the `Task` base class.

A task is built for one robot and G grippers of one model structure (`envs.load`): the G
scenes are one batched `mjx.Model` (`envs.batching.batch_models`) and each episode carries
the index of its gripper, so one flat batch of episodes can mix grippers inside one
compiled program. `Task.reset(rng, config)` and `Task.step(state, action)` are pure
functions of one episode (Playground style); batch them over episodes with
`envs.batching.batched` (or `Task.reset_batch` / `Task.step_batch`).

Observation layout (Do = 22; pour appends the cup, Do = 25): `envs.tasks.layout.ObsLayout`,
the task's instance is `Task.obs_layout`; the OBS_* indices below are its parts.

Actions [Da = 7]: flange displacement (dx, dy, dz, then a rotation vector), world frame, per
control step (10 Hz), then the jaw opening target (m); executed by `envs.controller`.

Contact forces: MJX keeps constraint forces in ``d._impl.efc_force``; with the elliptic
friction cone the first row of each contact (``contact.efc_address``) is its normal force
(N). The gripper-vs-surface force is the sum over the contacts of pads + palm with the
table and the platform, taken as its maximum over the 20 substeps of a control step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import physics
from envs.batching import batch_models, batched, initial_data, model_picker
from envs.controller import (
    ArmIndex,
    ControllerConfig,
    control,
    flange_pose,
    init_controller,
    servo_ctrl,
    servo_segment,
    solve_flange_ik,
)
from envs.geometry import rot6
from envs.grippers import GripperSpec, get_gripper
from envs.robots import RobotSpec, get_robot
from envs.scene import TIMESTEP, check_pairing, make_model
from envs.tasks import outcomes as oc
from envs.tasks.layout import ObsLayout
from envs.tasks.state import GripperGeometry, Metrics, Signals, Start, State

CONTROL_HZ = 10
N_SUBSTEPS = round(1.0 / (CONTROL_HZ * TIMESTEP))  # 20 physics steps of 5 ms
ACTION_SIZE = 7

# Indices of the observation parts, from the one layout (`ObsLayout`; OBS_CUP: pour only).
_FULL = ObsLayout.for_task(with_cup=True)
OBS_FLANGE_POS = _FULL.span("flange_pos")
OBS_FLANGE_Z = _FULL.flange_z
OBS_FLANGE_ROT = _FULL.span("flange_rot6")
OBS_WIDTH = _FULL.width
OBS_OBJECT_POS = _FULL.span("object_pos")
OBS_OBJECT_ROT = _FULL.span("object_rot6")
OBS_TARGET = _FULL.span("target")
OBS_CUP = _FULL.span("cup")
OBS_SIZE = ObsLayout().obs_dim

ACT_TRANSLATION = slice(0, 3)
ACT_ROTATION = slice(3, 6)
ACT_WIDTH = 6


# ---------------------------------------------------------------------------------------
# Configs


def as_tuple(config: Any, *names: str) -> None:
    """Stores sequence fields of a frozen config as tuples (hashable, JSON-able)."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, list | tuple) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise ValueError(f"{name}={value!r} must be a pair of numbers (x, y)")
        object.__setattr__(config, name, tuple(float(v) for v in value))


START_POSES = ("tcp", "joint")
"""How an episode places the arm (pick_place and pour; push starts on the object):

- ``tcp``: the TCP starts where the base configuration's (Franka + G0 at its home joints)
  does, `REFERENCE_TCP`, with the robot's home tool rotation (an IK reset): every gripper
  and robot faces the same task situation, and only the flange reading differs;
- ``joint``: the robot's home joints, whatever the gripper: a longer gripper starts with its
  TCP lower (G1: 11 cm), a state the base configuration's demonstrations never visit.
"""


def check_start_pose(value: Any) -> None:
    if value not in START_POSES:
        raise ValueError(f"start_pose={value!r} is unknown: allowed {', '.join(START_POSES)}")


def _reference_tcp() -> np.ndarray:
    """World TCP position of Franka + G0 at its home joints (the demonstrations' start)."""
    from envs.grippers import BASE_GRIPPER
    from envs.robots import dh_flange_pose

    robot = get_robot("franka")
    pose = dh_flange_pose(robot, robot.home)
    flange = pose[:3, 3] + np.asarray(robot.base_pos)
    return flange + pose[:3, 2] * get_gripper(BASE_GRIPPER).tcp_offset


REFERENCE_TCP = tuple(float(v) for v in _reference_tcp())


# ---------------------------------------------------------------------------------------
# State


@dataclasses.dataclass(frozen=True)
class SurfaceModel:
    """A table top at ``table_z`` and at most one axis-aligned platform (static facts).

    Attributes:
      table_z: table top height (m).
      platform_top: platform top height (m), or None for the open table.
      platform_center: platform centre xy (m).
      platform_half: half extents of the platform top in x and y (m).
    """

    table_z: float = 0.0
    platform_top: float | None = None
    platform_center: tuple[float, float] = (0.0, 0.0)
    platform_half: tuple[float, float] = (0.0, 0.0)


def _select(pred: jax.Array, on_true, on_false):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


# ---------------------------------------------------------------------------------------
# The task base


class Task:
    """Base of the task environments (subclasses: PickPlace, Push, Pour).

    Attributes:
      name: task name (registry key); config: the task's frozen config.
      robot: `RobotSpec`; grippers: the G `GripperSpec`s (``State.config`` indexes them).
      mj_models: the G compiled C models; model / model_axes: the batched `mjx.Model` and
        its ``in_axes`` (`batch_models`, MJX's JAX implementation: kinematics, cameras);
        backend: the physics backend that steps the scenes (`envs.physics`: ``jax`` or
        ``warp``, with `physics_model_at` its model); idx: static indices; geometry:
        `GripperGeometry` [G]; observation_size: Do; action_size: Da = 7; dt: control
        period (s).
    """

    name: ClassVar[str] = ""
    has_cup: ClassVar[bool] = False
    # What the task's config accepts as ``object``, the default first (empty: no choice).
    objects: ClassVar[tuple[str, ...]] = ()
    # Whether the adapting methods map the tool's tilt (eq. 2): pour's config decides (tilt_map).
    adapts_rotation: ClassVar[bool] = False
    # What the config's ``start_pose`` accepts (push adds its grasped start).
    start_poses: ClassVar[tuple[str, ...]] = START_POSES
    # MJX-Warp's capacities a world (`envs.physics.WarpSizes`: 1.5 x the counts of
    # `benchmarks.perf.contacts` on the task's scenes, results/perf/contacts_*.json).
    warp_sizes_default: ClassVar[physics.WarpSizes] = physics.WarpSizes()

    def __init__(
        self,
        robot: str | RobotSpec,
        grippers: Sequence[str | GripperSpec],
        config: Any,
        *,
        backend: str = "jax",
        warp_sizes: physics.WarpSizes | None = None,
    ):
        self.backend = physics.check_backend(backend)
        if warp_sizes is not None and not isinstance(warp_sizes, physics.WarpSizes):
            raise ValueError(f"warp_sizes={warp_sizes!r} must be an envs.physics.WarpSizes")
        self.warp_sizes = warp_sizes or self.warp_sizes_default
        if self.backend == "warp":
            physics.require_warp()
        self.robot = get_robot(robot)
        if isinstance(grippers, str | GripperSpec):
            grippers = (grippers,)
        self.grippers = tuple(get_gripper(g) for g in grippers)
        if not self.grippers:
            raise ValueError("grippers must name at least one gripper")
        for g in self.grippers:
            check_pairing(self.robot, g)
        self.config = config
        self.mj_models = [
            make_model(self.robot, g, task=self.name, **config.scene_options())
            for g in self.grippers
        ]
        self.model, self.model_axes = batch_models(self.mj_models)
        self._models = {"jax": model_picker(self.model, self.model_axes)}  # impl -> picker
        if self.backend == "warp":
            model, axes = batch_models(self.mj_models, impl="warp")
            self._models["warp"] = model_picker(physics.quiet_solver_limits(model), axes)
        self.idx = ArmIndex.from_model(self.mj_models[0])
        self.ids = self.idx.ids
        m0 = self.mj_models[0]
        self.object_dof = int(m0.jnt_dofadr[m0.body_jntadr[self.ids.object_body]])
        self.init_data = initial_data(self.mj_models)
        self.geometry = GripperGeometry.stack(self.grippers)
        self.controller_config = ControllerConfig(
            servo=getattr(config, "servo", ControllerConfig.servo)
        )
        self.obs_layout = ObsLayout.for_task(self.has_cup)
        self.observation_size = self.obs_layout.obs_dim
        self.action_size = ACTION_SIZE
        self.dt = 1.0 / CONTROL_HZ
        self.n_substeps = N_SUBSTEPS
        self._grip = np.asarray(self.ids.grip_geoms)  # pad_left, pad_right, palm
        self._surfaces = np.asarray(self.ids.surface_geoms)
        self._surface_grip = np.asarray(self.ids.surface_grip_geoms)  # pads or their edges
        self._object_geoms = np.asarray(self.ids.object_geoms)

    # -- task hooks -------------------------------------------------------------------

    @property
    def grasp_width(self) -> float:
        """Width across the jaws of what the task grasps (m): the calibration grasp width."""
        raise NotImplementedError

    @property
    def platform_shift(self) -> float:
        """How much higher (m) the task's platform is than in the demonstrations (the task's
        default config): the task-requirement shift h that adapting methods subtract."""
        return 0.0

    def surface_model(self) -> SurfaceModel:
        """The surfaces the gripper must stay above: the table and the task's platform."""
        return SurfaceModel()

    @property
    def max_steps(self) -> int:
        return int(self.config.max_steps)

    @property
    def signature(self) -> tuple:
        """Everything the environment is built from (hashable): equal signatures build
        equal environments, so compiled programs may be shared between them."""
        return (
            type(self).__qualname__,
            self.robot,
            self.grippers,
            self.config,
            self.controller_config,
            self.backend,
            self.warp_sizes if self.backend == "warp" else None,
        )

    def target(self) -> jax.Array:
        """[3] the task target of the observation (OBS_TARGET)."""
        raise NotImplementedError

    def cup(self) -> jax.Array:
        """[3] the cup mouth (pour only)."""
        raise NotImplementedError

    def sample_object(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(position [3], yaw []) of the object for one episode."""
        cfg = self.config
        k_pos, k_yaw = jax.random.split(rng)
        nominal = jnp.asarray(self.nominal_object_pos(), dtype=jnp.float32)
        noise = cfg.position_noise
        offset = jax.random.uniform(k_pos, (2,), minval=-noise, maxval=noise)
        yaw = jax.random.uniform(k_yaw, (), minval=-cfg.yaw_noise, maxval=cfg.yaw_noise)
        return nominal.at[:2].add(offset), yaw

    def nominal_object_pos(self) -> tuple[float, float, float]:
        raise NotImplementedError

    def setup(self, m: mjx.Model, d: mjx.Data, geometry: GripperGeometry, start: Start) -> mjx.Data:
        """Task-specific initial state (push overrides it: jaws closed on the object).

        The default places the arm for the config's ``start_pose`` (`START_POSES`).
        """
        if getattr(self.config, "start_pose", "joint") == "joint":
            return d
        approach = start.flange_rot[:, 2]  # the tool z axis at home (points down)
        flange = jnp.asarray(REFERENCE_TCP, dtype=jnp.float32) - approach * geometry.tcp_offset
        d = solve_flange_ik(m, d, self.idx, flange, start.flange_rot)
        ids = self.ids
        return d.replace(ctrl=d.ctrl.at[ids.arm_act].set(d.qpos[ids.arm_qpos]))

    def events(
        self, state: State, sig: Signals
    ) -> tuple[dict[int, jax.Array], dict[str, jax.Array]]:
        """(terminal events {outcome code: bool}, updated Metrics fields) of one step."""
        raise NotImplementedError

    def expert(self, state: State) -> jax.Array:
        """The scripted expert's action [7] (true geometry: ``state.gripper``)."""
        raise NotImplementedError

    # -- batch helpers ------------------------------------------------------------------

    def model_at(self, config: jax.Array) -> mjx.Model:
        """The JAX-implementation `mjx.Model` of gripper ``config`` (a traced int is fine):
        kinematics, ray casting and cameras, whatever the physics backend."""
        return self._models["jax"](config)

    def physics_model_at(self, config: jax.Array) -> mjx.Model:
        """The model of gripper ``config`` that the physics backend steps (`model_at` for
        ``jax``; MJX-Warp's for ``warp``)."""
        return self._models[self.backend](config)

    def view_data(self, state: State) -> mjx.Data:
        """JAX-implementation data of the episode's scene for what reads only the poses that
        kinematics computes from ``qpos`` (cameras: `dpadapt_jax.vision.frames_from_qpos`):
        the state's own with the JAX backend, its gripper's keyframe data with Warp."""
        if self.backend == "jax":
            return state.data
        return jax.tree_util.tree_map(lambda x: x[state.config], self.init_data)

    def reset_batch(self, rngs: jax.Array, configs: jax.Array) -> State:
        """`reset` over [B] keys and [B] gripper indices."""
        return batched(self.reset)(rngs, configs)

    def step_batch(self, states: State, actions: jax.Array) -> State:
        """`step` over [B] states and actions [B, 7]."""
        return batched(self.step)(states, actions)

    # -- the environment ----------------------------------------------------------------

    def reset(self, rng: jax.Array, config: jax.Array | int = 0) -> State:
        """A fresh episode of gripper ``config`` with the object pose sampled from ``rng``."""
        config = jnp.asarray(config, dtype=jnp.int32)
        m = self.physics_model_at(config)
        d = jax.tree_util.tree_map(lambda x: x[config], self.init_data)
        if self.backend == "warp":  # the keyframe's state in MJX-Warp data (its own pool)
            d = physics.initial_data(self.mj_models[0], d, self.warp_sizes)
        geometry = jax.tree_util.tree_map(lambda x: x[config], self.geometry)
        pos, yaw = self.sample_object(rng)
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        qa = self.ids.object_qpos
        d = d.replace(qpos=d.qpos.at[qa : qa + 3].set(pos).at[qa + 3 : qa + 7].set(quat))
        d = mjx.com_pos(m, mjx.kinematics(m, d))
        home_pos, home_rot = flange_pose(self.idx, d)
        start = Start(object_pos=pos, object_yaw=yaw, flange_pos=home_pos, flange_rot=home_rot)
        d = self.setup(m, d, geometry, start)
        ctrl = init_controller(self.idx, d)
        start = start.replace(flange_pos=ctrl.pos, flange_rot=ctrl.rot)
        return State(
            data=d,
            ctrl=ctrl,
            obs=self.observe(d),
            t=jnp.int32(0),
            config=config,
            gripper=geometry,
            start=start,
            metrics=Metrics.initial(),
        )

    def observe(self, d: mjx.Data) -> jax.Array:
        """[Do] observation of ``d`` (layout in the module docstring)."""
        ids = self.ids
        pos, rot = flange_pose(self.idx, d)
        opening = d.qpos[ids.finger_qpos[0]] + d.qpos[ids.finger_qpos[1]]
        parts = [
            pos,
            rot6(rot),
            opening[None],
            d.xpos[ids.object_body],
            rot6(d.xmat[ids.object_body].reshape(3, 3)),
            self.target(),
        ]
        if self.has_cup:
            parts.append(self.cup())
        return jnp.concatenate(parts).astype(jnp.float32)

    @staticmethod
    def _between(g: jax.Array, a: np.ndarray, b: np.ndarray) -> jax.Array:
        g0, g1 = g[:, 0], g[:, 1]
        return (jnp.isin(g0, a) & jnp.isin(g1, b)) | (jnp.isin(g0, b) & jnp.isin(g1, a))

    def surface_force(self, d: mjx.Data) -> jax.Array:
        """Total normal force (N) of pads + palm on the table and platform."""
        geom, force = physics.contact_forces(d)
        mask = self._between(geom, self._surface_grip, self._surfaces)
        return jnp.sum(jnp.where(mask, force, 0.0))

    def pad_forces(self, d: mjx.Data) -> jax.Array:
        """[2] normal force (N) of the left and right pad on the object."""
        geom, f = physics.contact_forces(d)
        left = self._between(geom, self._grip[:1], self._object_geoms)
        right = self._between(geom, self._grip[1:2], self._object_geoms)
        return jnp.stack([jnp.sum(jnp.where(left, f, 0.0)), jnp.sum(jnp.where(right, f, 0.0))])

    def _healthy(self, d: mjx.Data) -> jax.Array:
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        finite &= jnp.all(jnp.isfinite(d.xpos))
        calm = jnp.max(jnp.abs(d.qvel)) < oc.DIVERGENCE_SPEED
        return finite & calm & ~physics.overflow(d)

    def substeps(self, state: State, action: jax.Array, probe=None) -> tuple:
        """The physics of one control step: the controller, then ``n_substeps`` physics steps.

        Returns (data after the last substep, the controller's next state, the largest
        gripper-vs-surface force and object speed over the substeps, and ``probe(d)`` of every
        substep's data stacked [n_substeps, ...], or None without ``probe``). `step` builds
        on it; measurement tools (`benchmarks.perf.contacts`) probe it.
        """
        m = self.physics_model_at(state.config)
        d = state.data
        ctrl, ctrl_state = control(
            m, d, self.idx, state.ctrl, action[:6], action[ACT_WIDTH], self.controller_config
        )

        dof = self.object_dof
        arm_act = self.ids.arm_act
        cubic = self.controller_config.servo == "cubic"
        if cubic:  # the joint reference along one segment, a control per substep
            q_ref, v_ref, v_end = servo_segment(
                state.ctrl.q_ref, state.ctrl.v_ref, ctrl[arm_act], self.dt, self.n_substeps
            )
            ctrls = jnp.broadcast_to(ctrl, (self.n_substeps, ctrl.shape[0]))
            ctrls = ctrls.at[:, arm_act].set(servo_ctrl(m, self.idx, q_ref, v_ref))
            ctrl_state = ctrl_state.replace(q_ref=ctrl[arm_act], v_ref=v_end)

        def substep(carry, ctrl_i):
            d, force, speed = carry
            if cubic:
                d = d.replace(ctrl=ctrl_i)
            d = mjx.step(m, d)
            force = jnp.maximum(force, self.surface_force(d))
            speed = jnp.maximum(speed, jnp.linalg.norm(d.qvel[dof : dof + 3]))
            return (d, force, speed), (None if probe is None else probe(d))

        zero = jnp.float32(0.0)
        (new_d, surface_force, object_speed), probed = jax.lax.scan(
            substep,
            (d.replace(ctrl=ctrl), zero, zero),
            ctrls if cubic else None,
            length=self.n_substeps,
        )
        return new_d, ctrl_state, surface_force, object_speed, probed

    def step(self, state: State, action: jax.Array, freeze: bool = True) -> State:
        """One control step (0.1 s) of one episode; decided episodes stay frozen.

        With ``freeze=False`` (a Python or a traced bool) a decided episode's physics runs
        on; its outcome and metrics stay latched (demonstrations that show what follows the
        deciding step).
        """
        d = state.data
        new_d, ctrl_state, surface_force, object_speed, _ = self.substeps(state, action)
        dof = self.object_dof
        healthy = self._healthy(new_d) & (object_speed < oc.MAX_OBJECT_SPEED)
        frozen = state.done
        keep_old = (frozen & freeze) | ~healthy
        new_d = new_d.where(keep_old, d)  # leaves MJX-Warp's shared contact pool alone
        ctrl_state = _select(keep_old, state.ctrl, ctrl_state)

        ids = self.ids
        sig = Signals(
            surface_force=jnp.where(healthy, surface_force, 0.0),
            pad_force=self.pad_forces(new_d),
            opening=new_d.qpos[ids.finger_qpos[0]] + new_d.qpos[ids.finger_qpos[1]],
            tcp=new_d.site_xpos[ids.tcp_site],
            object_pos=new_d.xpos[ids.object_body],
            object_rot=new_d.xmat[ids.object_body].reshape(3, 3),
            object_vel=new_d.qvel[dof : dof + 3],
        )
        events, updates = self.events(state, sig)
        events[oc.SIM_ERROR] = ~healthy
        events[oc.TIMEOUT] = state.t + 1 >= self.max_steps
        decided = oc.decide(events)
        metrics = state.metrics.replace(
            **updates,
            max_surface_force=jnp.maximum(state.metrics.max_surface_force, sig.surface_force),
            max_rise=jnp.maximum(
                state.metrics.max_rise, sig.object_pos[2] - state.start.object_pos[2]
            ),
        )
        metrics = metrics.replace(
            outcome=decided, done_step=jnp.where(decided >= 0, state.t, jnp.int32(-1))
        )
        metrics = _select(frozen, state.metrics, metrics)
        return state.replace(
            data=new_d,
            ctrl=ctrl_state,
            obs=self.observe(new_d),
            t=state.t + 1,
            metrics=metrics,
        )
