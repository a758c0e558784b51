"""The methods of the results tables and the paper's constrained DDIM (Algorithm 1).

One compiled program serves every diffusion method that shares a network: the method is a
`MethodSwitch` of traced arrays (adaptation on/off, the DDIM steps that project, the steps
that take a guidance step), so ``jax.vmap`` over a batch in which each element carries its
own switch evaluates several methods side by side without retracing.

Pipeline of `constrained_predict` (one observation history -> one action chunk):

1. Adaptation (paper eq. 1, 2; `adapt_observation`): the measured observation of the robot
   with the new gripper is mapped into the base gripper's frame, row by row of the history:
   flange height ``z' = z + dd - h * grasped``, jaw opening ``g' = alpha g + offset``, and,
   where ``rotation_on``, the tool tilt (see "Rotation" below). A platform ``h`` higher than
   in training also lowers the task target's z by ``h`` and, once grasped, the object's z
   (it moves with the flange). With ``adapt = 0`` the parameters become the identity and
   every map is exactly the identity.
2. Constrained DDIM: K DDIM steps (`dpadapt_jax.policy.sample_normalized_chunk`) with one
   stateful hook. At steps where ``project_mask`` is on, the executed part of the chunk (the
   Ta steps from To - 1, as `dpadapt_jax.policy.executed_actions` picks them) is
   denormalized, projected by the cumulative QP (`dpadapt_jax.projection.project_chunk`,
   problem from `safety_problem`), and written back normalized; the other steps of the
   chunk and the width dimension are kept. At steps where ``guide_mask`` is on, the same
   executed part takes one gradient step on `dpadapt_jax.projection.constraint_penalty` of
   the same problem (`guidance_step`). Solver statistics accumulate in the hook's state.
3. The chunk is mapped back to the new robot (`unadapt_chunk`): widths by the inverse width
   map, tilt increments by the paper's 4-step procedure chained over the chunk, dx, dy, dz
   and the yaw increment unchanged (a constant height shift does not change displacements).

The safety QP (DESIGN.md section 8, cumulative form): the fingertip of the *new* gripper,
``z0 = flange z - fingertip_offset`` (the flange points down; when tilted the fingertips
are higher than that, so the bound is conservative), must stay above the surface under the
TCP plus ``eps_safe`` after every executed step: ``z0 + sum_{r<=j} (dz_r + nu_r) >=
surface_j + eps_safe``. Each step's displacement is boxed by the policy's action range
(the normalizer's limits, ``step_lo / step_hi``), so corrected actions stay inside the
range the network was trained on. dz is the same in the base and the new frame, so the QP
acts on the policy's own chunk.

Surface model (`Surface`, `surface_height`): a table top at ``table_z`` everywhere and an
axis-aligned platform box whose top ``platform_top`` covers ``|xy - platform_center| <=
platform_half + margin`` (``margin`` widens the footprint by the fingers' lateral reach).
Heights are evaluated inside the hook on the chunk's own xy path: flange xy now plus the
cumulative (box-clamped, i.e. as the QP will execute them) dx, dy; for step j the bound is
the higher surface of the segment's two ends, so a step that leaves the platform's edge
may not also drop below its top. The xy path is taken as fixed during the QP (the QP only
clamps dx, dy to the box), the TCP xy is taken as the flange xy (pointing down), and the
cup and the object are not obstacles.

Rotation (pour; ``rotation_on``): the tool's tilt is its *swing* away from pointing down,
the rotation vector ``w = (theta_x, theta_y, 0)`` of the shortest rotation that takes the
world's -z onto the tool's approach axis (``R[:, 2]``, the ``tcp`` frame's z); the rest of
the rotation (the yaw twist) is kept. Each tilt component is mapped as the paper states
"for theta_x; the same applies to theta_y": the observation by ``theta1 = arcsin(d2/d1 sin
theta2)`` (`dpadapt_jax.adaptation.observe_angle`; the tilt in the observation is replaced:
``R' = S(theta1) S(theta2)^T R``), and the actions' world-frame rotation-vector components
(droll, dpitch) by the procedure (1)-(3) of `dpadapt_jax.adaptation.rotation_command`,
chained over the chunk from the measured tilt (the angle reached after step j starts step
j + 1), so the new robot's cumulative tilt is the adapted angle ``arcsin(d1/d2 sin(theta1 +
sum dtheta1))``. Exact for tilts about one horizontal axis (the pour's); for an oblique or
changing axis the per-component map and the additivity of world-frame increments are
approximations. The arcsin clamps are counted in the stats.

Why the QP carries no rotation rows here: the paper's eq. (6) asks the cumulative rotation
to stay within ``eps_task`` of the adapted angle. Here the chunk stays in the policy's
(base) frame throughout DDIM and the adapted angle is produced *exactly* by the procedure
after sampling, so those rows would hold with zero correction. Writing the adapted angles
into the sample at each projected step instead (the literal reading) makes the next step's
targets the map of an already mapped chunk: over K_proj = 5 steps the tilt would shrink
(or grow) by the map's fifth power. `ProjectionProblem` keeps its rotation rows for callers
that constrain a task angle directly.

Registry (DESIGN.md section 9): `METHODS` names every row; the diffusion rows have a switch
(`method_switch`), ``bc`` (a different network, one forward pass) gets the switch of "no
adaptation, no steps", and ``oracle`` (the scripted expert) has none.

Shapes: B episodes, K DDIM steps, H horizon, To / Ta observation / executed steps, Do / Da
observation / action dims (Da = 7: dx, dy, dz, rotation vector, width).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dpadapt_jax import adaptation as ad
from dpadapt_jax import normalizer as nz
from dpadapt_jax import projection as proj
from dpadapt_jax.config import PolicyConfig
from dpadapt_jax.diffusion import DDIMStep
from dpadapt_jax.policy import executed_actions, sample_normalized_chunk

ACTION_DIM = 7
DISPLACEMENT_DIMS = proj.NUM_DIMS  # dx, dy, dz, rotation vector: actions[:6]
ACTION_WIDTH = 6
TILT_DIMS = (3, 4)  # the rotation-vector components about world x and y
DEFAULT_K_PROJ = 5
DEFAULT_GUIDE_SCALE = 1.0
# Below this horizontal length of the approach axis the tool points straight down (no tilt).
_TILT_EPS = 1e-9
# Guards the Gauss-Newton step of the guidance against a zero gradient.
_GRAD_EPS = 1e-20

KINDS = ("diffusion", "bc", "oracle")
_PROJECTION_MODES = ("none", "last", "final", "all")
_GUIDANCE_MODES = ("none", "last")


# --- layout -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ObsLayout:
    """Where the robot state sits in an observation vector (static; hashable).

    Mirrors ``envs.tasks.base`` (which ``dpadapt_jax`` need not import): [0:3] flange
    position, [3:9] tool rotation as the first two columns of world-from-tool R, [9] jaw
    opening, [10:13] object position, [19:22] task target (pour appends the cup, Do = 25).

    Attributes:
      obs_dim: Do.
      flange_pos: first index of the flange position [3] (its z is ``flange_z``).
      flange_rot6: first index of the tool rotation's 6-D representation [6].
      width: index of the measured jaw opening.
      object_pos: first index of the object position [3], or None if absent.
      target: first index of the task target [3], or None if absent.
    """

    obs_dim: int = 22
    flange_pos: int = 0
    flange_rot6: int = 3
    width: int = 9
    object_pos: int | None = 10
    target: int | None = 19

    def __post_init__(self):
        spans = {"flange_pos": 3, "flange_rot6": 6, "width": 1, "object_pos": 3, "target": 3}
        for name, size in spans.items():
            start = getattr(self, name)
            if start is None and name in ("object_pos", "target"):
                continue
            if not (isinstance(start, int) and 0 <= start and start + size <= self.obs_dim):
                raise ValueError(
                    f"{name}={start!r} is out of range: allowed integers [0, "
                    f"{self.obs_dim - size}] (obs_dim={self.obs_dim})"
                )

    @property
    def flange_z(self) -> int:
        return self.flange_pos + 2


def obs_layout(with_cup: bool = False) -> ObsLayout:
    """The tasks' layout: Do = 22, or 25 for pour (the cup appended)."""
    return ObsLayout(obs_dim=25 if with_cup else 22)


# --- registry ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """One row of the results tables.

    Attributes:
      name: registry key.
      kind: "diffusion" (a `MethodSwitch` of the shared denoiser), "bc" (its own network, one
        forward pass) or "oracle" (the scripted expert with the true geometry).
      adapt: feed adapted observations and map the actions back.
      projection: DDIM steps that project: "none", "last" (the last k_proj), "final" (the
        final sample only) or "all".
      guidance: "none" or "last" (a constraint-gradient step in the last k_proj steps).
      description: one line for tables.
    """

    name: str
    kind: str
    adapt: bool
    projection: str = "none"
    guidance: str = "none"
    description: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind={self.kind!r} is unknown: allowed {KINDS}")
        if self.projection not in _PROJECTION_MODES:
            raise ValueError(f"projection={self.projection!r}: allowed {_PROJECTION_MODES}")
        if self.guidance not in _GUIDANCE_MODES:
            raise ValueError(f"guidance={self.guidance!r}: allowed {_GUIDANCE_MODES}")


METHODS: Mapping[str, MethodSpec] = MappingProxyType(
    {
        m.name: m
        for m in (
            MethodSpec("dp", "diffusion", False, description="diffusion policy as trained"),
            MethodSpec("dp_adapt", "diffusion", True, description="adaptation only"),
            MethodSpec(
                "dp_proj", "diffusion", False, "last", description="projection, no adaptation"
            ),
            MethodSpec(
                "dp_ap", "diffusion", True, "last", description="ours: adaptation + projection"
            ),
            MethodSpec(
                "dp_ap_posthoc",
                "diffusion",
                True,
                "final",
                description="adaptation + projection of the final sample only",
            ),
            MethodSpec(
                "dp_ap_all",
                "diffusion",
                True,
                "all",
                description="adaptation + projection at every DDIM step",
            ),
            MethodSpec(
                "dp_guided",
                "diffusion",
                True,
                guidance="last",
                description="adaptation + constraint-gradient guidance",
            ),
            MethodSpec("bc", "bc", False, description="deterministic MLP behaviour cloning"),
            MethodSpec("oracle", "oracle", False, description="scripted expert, true geometry"),
        )
    }
)
DIFFUSION_METHODS = tuple(name for name, m in METHODS.items() if m.kind == "diffusion")


def get_method(name: str) -> MethodSpec:
    """The registry entry of ``name``; unknown names list the known ones."""
    if name not in METHODS:
        raise ValueError(f"method={name!r} is unknown: known methods are {list(METHODS)}")
    return METHODS[name]


@struct.dataclass
class MethodSwitch:
    """A method as traced data (stack switches with a leading [B] to vmap over methods).

    Attributes:
      adapt: [] float32 0/1, adapted observations in and actions mapped back.
      project_mask: [K] bool, DDIM steps (0 = first, noisiest) after which the QP projects.
      guide_mask: [K] bool, DDIM steps after which a guidance step is taken.
      guide_scale: [] float32, the guidance step's scale (1 = a full Gauss-Newton step).
    """

    adapt: jax.Array
    project_mask: jax.Array
    guide_mask: jax.Array
    guide_scale: jax.Array


def _step_mask(mode: str, steps: int, k_proj: int) -> jax.Array:
    index = jnp.arange(steps)
    if mode == "none":
        return jnp.zeros((steps,), bool)
    if mode == "last":
        return index >= steps - k_proj
    if mode == "final":
        return index == steps - 1
    return jnp.ones((steps,), bool)


def method_switch(
    name: str,
    num_inference_steps: int = 10,
    *,
    k_proj: int = DEFAULT_K_PROJ,
    guide_scale: float = DEFAULT_GUIDE_SCALE,
) -> MethodSwitch:
    """The `MethodSwitch` of method ``name`` for K = ``num_inference_steps`` DDIM steps.

    ``bc`` gets "no adaptation, no steps" (its network has no denoising steps); ``oracle``
    is the scripted expert and has no switch (a ValueError).
    """
    spec = get_method(name)
    if spec.kind == "oracle":
        raise ValueError(
            "method 'oracle' is the scripted expert (run the task's expert with the true "
            "geometry): it has no policy switch"
        )
    if not (isinstance(num_inference_steps, int) and num_inference_steps >= 1):
        raise ValueError(f"num_inference_steps={num_inference_steps!r}: allowed integers >= 1")
    if not (isinstance(k_proj, int) and 0 <= k_proj <= num_inference_steps):
        raise ValueError(f"k_proj={k_proj!r} is out of range: allowed [0, {num_inference_steps}]")
    if not (0.0 <= guide_scale <= 10.0):
        raise ValueError(f"guide_scale={guide_scale!r} is out of range: allowed [0, 10]")
    return MethodSwitch(
        adapt=jnp.float32(1.0 if spec.adapt else 0.0),
        project_mask=_step_mask(spec.projection, num_inference_steps, k_proj),
        guide_mask=_step_mask(spec.guidance, num_inference_steps, k_proj),
        guide_scale=jnp.float32(guide_scale),
    )


def stack_switches(switches: Sequence[MethodSwitch]) -> MethodSwitch:
    """[B] switches (one per batch element) from a sequence."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *switches)


# --- context ----------------------------------------------------------------------------------


@struct.dataclass
class Surface:
    """The surfaces under the gripper: a table and one axis-aligned platform (all traced).

    Attributes:
      table_z: [] table top height (m).
      platform_top: [] platform top height (m); set it to ``table_z`` for no platform.
      platform_center: [2] platform centre xy (m).
      platform_half: [2] half extents of the platform top (m).
      margin: [] widening of the footprint on every side (m): the fingers' lateral reach.
    """

    table_z: jax.Array
    platform_top: jax.Array
    platform_center: jax.Array
    platform_half: jax.Array
    margin: jax.Array


def make_surface(
    *,
    table_z: float = 0.0,
    platform_top: float | None = None,
    platform_center: Sequence[float] = (0.0, 0.0),
    platform_half: Sequence[float] = (0.0, 0.0),
    margin: float = 0.0,
) -> Surface:
    """A `Surface`; without ``platform_top`` only the table."""
    f32 = jnp.float32
    return Surface(
        table_z=jnp.asarray(table_z, f32),
        platform_top=jnp.asarray(table_z if platform_top is None else platform_top, f32),
        platform_center=jnp.asarray(platform_center, f32),
        platform_half=jnp.asarray(platform_half, f32),
        margin=jnp.asarray(margin, f32),
    )


def surface_height(surface: Surface, xy: jax.Array) -> jax.Array:
    """Surface height (m) under the points xy [..., 2]."""
    reach = surface.platform_half + surface.margin
    inside = jnp.all(jnp.abs(xy - surface.platform_center) <= reach, axis=-1)
    return jnp.where(inside, jnp.maximum(surface.platform_top, surface.table_z), surface.table_z)


@struct.dataclass
class InferenceContext:
    """What `constrained_predict` knows of the episode besides the observations (traced).

    Attributes:
      adaptation: `AdaptationParams` of (base, new) gripper: the offline calibration.
      fingertip_offset: [] flange -> fingertip distance of the new gripper (m), its true
        geometry (used by the projection whether or not the method adapts).
      surface: `Surface`.
      grasped: [] 0/1, after the grasp (the platform shift applies; the caller decides).
      safety_on: [] 0/1, enforce the safety rows.
      rotation_on: [] 0/1, map the tool tilt (pour).
      eps_safe: [] safety margin above the surface (m).
      command_dz: [] the controller's target flange height minus the measured one (m): the
        actions are increments of the target, so the QP's paths start there (0 when the
        caller does not know the target; the rollout sets it every chunk).
    """

    adaptation: ad.AdaptationParams
    fingertip_offset: jax.Array
    surface: Surface
    grasped: jax.Array
    safety_on: jax.Array
    rotation_on: jax.Array
    eps_safe: jax.Array
    command_dz: jax.Array


def make_context(
    adaptation: ad.AdaptationParams,
    *,
    fingertip_offset: float | jax.Array,
    surface: Surface,
    grasped: float | jax.Array = 0.0,
    safety_on: float | jax.Array = 1.0,
    rotation_on: float | jax.Array = 0.0,
    eps_safe: float | jax.Array = proj.ProjectionSettings.eps_safe,
    command_dz: float | jax.Array = 0.0,
) -> InferenceContext:
    """An `InferenceContext` with float32 leaves."""

    def f32(x):
        return jnp.asarray(x, jnp.float32)

    return InferenceContext(
        adaptation=adaptation,
        fingertip_offset=f32(fingertip_offset),
        surface=surface,
        grasped=f32(grasped),
        safety_on=f32(safety_on),
        rotation_on=f32(rotation_on),
        eps_safe=f32(eps_safe),
        command_dz=f32(command_dz),
    )


def effective_params(params: ad.AdaptationParams, adapt: jax.Array) -> ad.AdaptationParams:
    """``params`` where ``adapt`` is on, else the exact identity (dd = 0, alpha = 1, d2 = d1)."""
    on = jnp.asarray(adapt) > 0.5
    return ad.AdaptationParams(
        dd=jnp.where(on, params.dd, 0.0),
        alpha=jnp.where(on, params.alpha, 1.0),
        width_offset=jnp.where(on, params.width_offset, 0.0),
        g0_max=jnp.where(on, params.g0_max, params.gi_max),
        gi_max=params.gi_max,
        d1=params.d1,
        d2=jnp.where(on, params.d2, params.d1),
        platform_shift=jnp.where(on, params.platform_shift, 0.0),
    )


# --- rotation helpers -------------------------------------------------------------------------


def rot6_to_matrix(v: jax.Array) -> jax.Array:
    """[3, 3] rotation from its first two columns [6] (Gram-Schmidt)."""
    a = v[:3] / jnp.linalg.norm(v[:3])
    b = v[3:] - jnp.dot(a, v[3:]) * a
    b = b / jnp.linalg.norm(b)
    return jnp.stack([a, b, jnp.cross(a, b)], axis=1)


def rotvec_to_matrix(w: jax.Array) -> jax.Array:
    """Rodrigues' formula for a rotation vector [3] (series near zero)."""
    theta2 = jnp.dot(w, w)
    small = theta2 < 1e-12
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    k = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def tool_tilt(rot: jax.Array) -> jax.Array:
    """The swing (theta_x, theta_y) [2] (rad) of a world-from-tool rotation [3, 3].

    The rotation vector (theta_x, theta_y, 0) of the shortest rotation taking world -z onto
    the tool's approach axis ``rot[:, 2]``.
    """
    a = rot[:, 2]
    horizontal = jnp.sqrt(a[0] ** 2 + a[1] ** 2)
    angle = jnp.arctan2(horizontal, -a[2])
    scale = jnp.where(horizontal > _TILT_EPS, angle / jnp.maximum(horizontal, _TILT_EPS), 1.0)
    return scale * jnp.stack([a[1], -a[0]])


def _swing(theta: jax.Array) -> jax.Array:
    return rotvec_to_matrix(jnp.concatenate([theta, jnp.zeros((1,), theta.dtype)]))


def retilt(rot: jax.Array, theta_from: jax.Array, theta_to: jax.Array) -> jax.Array:
    """``rot`` [3, 3] with its swing ``theta_from`` [2] replaced by ``theta_to`` [2]."""
    return _swing(theta_to) @ _swing(theta_from).T @ rot


def _tilt_changes(params: ad.AdaptationParams, rotation_on: jax.Array) -> jax.Array:
    return (jnp.asarray(rotation_on) > 0.5) & (params.d1 != params.d2)


# --- observations -----------------------------------------------------------------------------


def _map_observation(obs, params, grasped, rotation_on, layout: ObsLayout, forward: bool):
    obs = jnp.asarray(obs)
    if obs.shape != (layout.obs_dim,):
        raise ValueError(f"obs has shape {obs.shape}, expected ({layout.obs_dim},)")
    grasped = jnp.asarray(grasped, obs.dtype)
    sign = 1.0 if forward else -1.0
    out = obs
    z = obs[layout.flange_z]
    if forward:
        new_z, new_w = ad.adapt_z(z, params, grasped), ad.adapt_width(obs[layout.width], params)
    else:
        new_z, new_w = ad.unadapt_z(z, params, grasped), ad.unadapt_width(obs[layout.width], params)
    out = out.at[layout.flange_z].set(new_z).at[layout.width].set(new_w)
    shift = params.platform_shift
    if layout.object_pos is not None:
        out = out.at[layout.object_pos + 2].add(-sign * shift * grasped)
    if layout.target is not None:
        out = out.at[layout.target + 2].add(-sign * shift)

    r6 = slice(layout.flange_rot6, layout.flange_rot6 + 6)
    rot = rot6_to_matrix(obs[r6])
    theta = tool_tilt(rot)
    mapped, clamps = (ad.observe_angle if forward else ad.adapt_angle)(theta, params)
    rot_new = retilt(rot, theta, mapped)
    changes = _tilt_changes(params, rotation_on)
    rot6 = jnp.concatenate([rot_new[:, 0], rot_new[:, 1]]).astype(obs.dtype)
    out = out.at[r6].set(jnp.where(changes, rot6, obs[r6]))
    return out, jnp.where(changes, clamps, 0).astype(jnp.int32)


def adapt_observation(
    obs: jax.Array,
    params: ad.AdaptationParams,
    grasped: jax.Array | float,
    rotation_on: jax.Array | float = 0.0,
    layout: ObsLayout = ObsLayout(),  # noqa: B008 (frozen, hashable)
) -> tuple[jax.Array, jax.Array]:
    """A measured observation [Do] of the new robot -> the base gripper's frame.

    Flange z by `adapt_z` (``dd``, and ``-h`` once ``grasped``), the opening by `adapt_width`,
    the object z (once grasped) and the target z lowered by the platform shift ``h``, and where
    ``rotation_on`` the tool tilt by `observe_angle` (module docstring). Other entries are
    unchanged. Pure jnp: vmap over rows / episodes.

    Returns:
      (obs' [Do], clamps [] int32: arcsin clamps of the tilt map).
    """
    return _map_observation(obs, params, grasped, rotation_on, layout, forward=True)


def unadapt_observation(
    obs_adapted: jax.Array,
    params: ad.AdaptationParams,
    grasped: jax.Array | float,
    rotation_on: jax.Array | float = 0.0,
    layout: ObsLayout = ObsLayout(),  # noqa: B008
) -> tuple[jax.Array, jax.Array]:
    """Inverse of `adapt_observation` (exact where no arcsin clamped).

    Returns:
      (obs [Do], clamps [] int32).
    """
    return _map_observation(obs_adapted, params, grasped, rotation_on, layout, forward=False)


def observation_tilt(obs: jax.Array, layout: ObsLayout = ObsLayout()) -> jax.Array:  # noqa: B008
    """The tool's swing (theta_x, theta_y) [2] (rad) of an observation [Do]."""
    return tool_tilt(rot6_to_matrix(obs[layout.flange_rot6 : layout.flange_rot6 + 6]))


# --- actions ----------------------------------------------------------------------------------


def unadapt_actions(
    actions: jax.Array,
    theta_now: jax.Array,
    params: ad.AdaptationParams,
    rotation_on: jax.Array | float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """Consecutive policy actions [N, Da] (base frame) -> commands for the new robot.

    Width by `unadapt_width`; where ``rotation_on``, the tilt increments (droll, dpitch) by
    `rotation_command`, chained: step j starts from the new robot's tilt after step j - 1,
    the first from ``theta_now`` [2] (the measured tilt). dx, dy, dz and dyaw unchanged.
    For one control step with a measured tilt call it with N = 1.

    Returns:
      (actions [N, Da], clamps [] int32).
    """
    actions = jnp.asarray(actions)
    out = actions.at[:, ACTION_WIDTH].set(ad.unadapt_width(actions[:, ACTION_WIDTH], params))
    tilt = jnp.asarray(TILT_DIMS)

    def body(theta, dtheta_base):
        dtheta, clamps = ad.rotation_command(theta, dtheta_base, params)
        return theta + dtheta, (dtheta, clamps)

    _, (dtheta, clamps) = jax.lax.scan(body, theta_now.astype(actions.dtype), actions[:, tilt])
    changes = _tilt_changes(params, rotation_on)
    out = out.at[:, tilt].set(jnp.where(changes, dtheta, actions[:, tilt]))
    return out, jnp.where(changes, jnp.sum(clamps), 0).astype(jnp.int32)


def unadapt_chunk(
    config: PolicyConfig,
    chunk: jax.Array,
    theta_now: jax.Array,
    params: ad.AdaptationParams,
    rotation_on: jax.Array | float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """A whole chunk [H, Da] -> the new robot, by `unadapt_actions`.

    The tilt chain starts at step To - 1 (aligned with the latest observation, whose tilt is
    ``theta_now``) and runs to the chunk's end; the earlier, never executed steps are mapped
    as single steps from ``theta_now``.

    Returns:
      (chunk [H, Da], clamps [] int32 over the executed steps and beyond).
    """
    start = config.n_obs_steps - 1
    ahead, clamps = unadapt_actions(chunk[start:], theta_now, params, rotation_on)
    if start == 0:
        return ahead, clamps
    past = jax.vmap(lambda a: unadapt_actions(a[None], theta_now, params, rotation_on)[0][0])(
        chunk[:start]
    )
    return jnp.concatenate([past, ahead]), clamps


# --- projection and guidance ------------------------------------------------------------------


def safety_problem(
    executed: jax.Array,
    obs_now: jax.Array,
    context: InferenceContext,
    normalizer: nz.PolicyNormalizer,
    layout: ObsLayout = ObsLayout(),  # noqa: B008
) -> proj.ProjectionProblem:
    """The QP of the executed chunk (module docstring): safety rows and the action box.

    Args:
      executed: [Ta, Da] executed actions in data units (base frame; dz as the new robot's).
      obs_now: [Do] the latest *measured* observation of the new robot.
      context: `InferenceContext`.
      normalizer: the policy's; its action range [:6] is the step box.
    """
    delta = executed[:, :DISPLACEMENT_DIMS]
    step_lo = normalizer.action.low[:DISPLACEMENT_DIMS].astype(delta.dtype)
    step_hi = normalizer.action.high[:DISPLACEMENT_DIMS].astype(delta.dtype)
    xy_now = obs_now[layout.flange_pos : layout.flange_pos + 2]
    path = xy_now + jnp.cumsum(jnp.clip(delta[:, :2], step_lo[:2], step_hi[:2]), axis=0)
    ends = surface_height(context.surface, jnp.concatenate([xy_now[None], path]))
    surface_z = jnp.maximum(ends[:-1], ends[1:])
    return proj.make_problem(
        delta,
        z0=obs_now[layout.flange_z] + context.command_dz - context.fingertip_offset,
        surface_z=jax.lax.stop_gradient(surface_z),
        eps_safe=context.eps_safe,
        safety_on=context.safety_on,
        step_lo=step_lo,
        step_hi=step_hi,
    )


def guidance_step(problem: proj.ProjectionProblem, delta: jax.Array, scale: jax.Array):
    """One gradient step on `constraint_penalty` at ``delta`` [Ta, 6] (data units).

    ``delta - scale * (2 P / |grad P|^2) grad P``: the gradient direction with the
    Gauss-Newton length of the squared hinge (``scale = 1`` removes the violation exactly when
    one constraint is violated; with several it is a first-order step, no projection).

    Returns:
      (delta [Ta, 6], penalty before the step []).
    """
    penalty, grad = jax.value_and_grad(lambda d: proj.constraint_penalty(problem, d))(delta)
    norm2 = jnp.sum(grad**2)
    length = jnp.where(norm2 > _GRAD_EPS, 2.0 * penalty / jnp.maximum(norm2, _GRAD_EPS), 0.0)
    return delta - scale * length * grad, penalty


@struct.dataclass
class InferenceStats:
    """Diagnostics of one `constrained_predict` call (all [] arrays; [B] under vmap).

    Attributes:
      obs_clamps: arcsin clamps of the observation tilt map, over the history (int32).
      action_clamps: arcsin clamps of the action tilt procedure (int32).
      num_projections: DDIM steps that projected (int32).
      qp_iterations: OSQP iterations summed over them (int32).
      qp_max_violation: largest `ProjectionStats.max_violation` of them (m / rad).
      qp_infeasible: projections whose problem was infeasible (int32).
      qp_fallbacks: projections that used the documented fallback (int32).
      qp_not_converged: projections where OSQP stopped at ``maxiter`` (int32).
      num_guidance_steps: DDIM steps that took a guidance step (int32).
      final_violation: largest constraint violation (safety rows and action box) of the
        returned chunk's executed steps, measured for every method (m / rad).
      final_safety_violation: the safety rows' share of it (m).
      final_penalty: `constraint_penalty` of the returned executed steps.
    """

    obs_clamps: jax.Array
    action_clamps: jax.Array
    num_projections: jax.Array
    qp_iterations: jax.Array
    qp_max_violation: jax.Array
    qp_infeasible: jax.Array
    qp_fallbacks: jax.Array
    qp_not_converged: jax.Array
    num_guidance_steps: jax.Array
    final_violation: jax.Array
    final_safety_violation: jax.Array
    final_penalty: jax.Array


@struct.dataclass
class _HookState:
    num_projections: jax.Array
    qp_iterations: jax.Array
    qp_max_violation: jax.Array
    qp_infeasible: jax.Array
    qp_fallbacks: jax.Array
    qp_not_converged: jax.Array
    num_guidance_steps: jax.Array

    @classmethod
    def zeros(cls) -> _HookState:
        i, f = jnp.int32(0), jnp.float32(0.0)
        return cls(i, i, f, i, i, i, i)

    def add_projection(self, s: proj.ProjectionStats) -> _HookState:
        def count(flag):
            return flag.astype(jnp.int32)

        return _HookState(
            num_projections=self.num_projections + 1,
            qp_iterations=self.qp_iterations + s.iterations,
            qp_max_violation=jnp.maximum(self.qp_max_violation, s.max_violation),
            qp_infeasible=self.qp_infeasible + count(s.infeasible),
            qp_fallbacks=self.qp_fallbacks + count(s.fallback_used),
            qp_not_converged=self.qp_not_converged + count(~s.converged),
            num_guidance_steps=self.num_guidance_steps,
        )


def _write_executed(config: PolicyConfig, x: jax.Array, executed_norm: jax.Array) -> jax.Array:
    """x [H, Da] with the displacement dims of its executed steps replaced."""
    start = config.n_obs_steps - 1
    rows = slice(start, start + config.n_action_steps)
    return x.at[rows, :DISPLACEMENT_DIMS].set(executed_norm[:, :DISPLACEMENT_DIMS])


def _constraint_hook(config, normalizer, obs_now, context, switch, layout, settings):
    """The stateful DDIM hook: projection and/or guidance of the executed steps."""

    def problem_at(x):
        executed = executed_actions(config, nz.unnormalize(normalizer.action, x))
        return executed, safety_problem(executed, obs_now, context, normalizer, layout)

    def project(operand):
        x, state = operand
        executed, problem = problem_at(x)
        result = proj.project_chunk(problem, settings)
        executed = executed.at[:, :DISPLACEMENT_DIMS].set(result.actions)
        x = _write_executed(config, x, nz.normalize(normalizer.action, executed))
        return x, state.add_projection(result.stats)

    def guide(operand):
        x, state = operand
        executed, problem = problem_at(x)
        delta, _ = guidance_step(problem, executed[:, :DISPLACEMENT_DIMS], switch.guide_scale)
        executed = executed.at[:, :DISPLACEMENT_DIMS].set(delta)
        x = _write_executed(config, x, nz.normalize(normalizer.action, executed))
        return x, state.replace(num_guidance_steps=state.num_guidance_steps + 1)

    def hook(i, x, _context, _step: DDIMStep, state):
        def keep(operand):
            return operand

        operand = jax.lax.cond(switch.project_mask[i], project, keep, (x, state))
        return jax.lax.cond(switch.guide_mask[i], guide, keep, operand)

    return hook


def constrained_predict(
    config: PolicyConfig,
    params: Any,
    normalizer: nz.PolicyNormalizer,
    obs_history: jax.Array,
    key: jax.Array,
    switch: MethodSwitch,
    context: InferenceContext,
    *,
    layout: ObsLayout = ObsLayout(),  # noqa: B008 (frozen, hashable)
    settings: proj.ProjectionSettings = proj.ProjectionSettings(),  # noqa: B008
) -> tuple[jax.Array, InferenceStats]:
    """Algorithm 1: adapted observations -> constrained DDIM -> actions for the new robot.

    Pure and traceable; jit with ``config``, ``layout`` and ``settings`` static, e.g.
    ``jax.jit(constrained_predict, static_argnums=0, static_argnames=("layout",
    "settings"))``; vmap over (obs_history, key, switch, context) with ``in_axes=(None, None,
    None, 0, 0, 0, 0)``. A batched switch lets every element run its own method in one
    program; then, as ``lax.cond`` under vmap becomes a select, the QP and the guidance are
    evaluated at every step for every element (the cost of ``dp_ap_all``) and kept where
    masked. An unbatched switch (``in_axes`` None) skips them at unmasked steps, and another
    switch value still reuses the compiled program.

    Args:
      config: the policy's config (``kind`` "diffusion" or "bc"; BC ignores the masks).
      params: the network's parameters; normalizer: the policy's.
      obs_history: [To, Do] *measured* observations of the new robot, oldest first.
      key: PRNG key of the DDIM noise.
      switch: `MethodSwitch` [K masks].
      context: `InferenceContext`.
      layout: `ObsLayout` of the observations; settings: `ProjectionSettings`.

    Returns:
      (actions [H, Da] in data units for the new robot, `InferenceStats`).
    """
    expected = (config.n_obs_steps, config.obs_dim)
    if obs_history.shape != expected:
        raise ValueError(f"obs_history has shape {obs_history.shape}, expected {expected}")
    if layout.obs_dim != config.obs_dim:
        raise ValueError(f"layout.obs_dim={layout.obs_dim} but config.obs_dim={config.obs_dim}")
    if config.action_dim != ACTION_DIM:
        raise ValueError(f"config.action_dim={config.action_dim}: expected {ACTION_DIM}")
    steps = config.num_inference_steps
    for name in ("project_mask", "guide_mask"):
        shape = getattr(switch, name).shape
        if shape != (steps,):
            raise ValueError(f"switch.{name} has shape {shape}, expected ({steps},)")

    params_eff = effective_params(context.adaptation, switch.adapt)
    obs_in, obs_clamps = jax.vmap(adapt_observation, in_axes=(0, None, None, None, None))(
        obs_history, params_eff, context.grasped, context.rotation_on, layout
    )
    obs_cond = nz.normalize(normalizer.obs, obs_in).reshape(-1)
    obs_now = obs_history[-1]

    if config.kind == "bc":
        chunk_n, state = sample_normalized_chunk(config, params, obs_cond, key), _HookState.zeros()
    else:
        hook = _constraint_hook(config, normalizer, obs_now, context, switch, layout, settings)
        chunk_n, state = sample_normalized_chunk(
            config,
            params,
            obs_cond,
            key,
            hook=hook,
            hook_mask=switch.project_mask | switch.guide_mask,
            hook_state=_HookState.zeros(),
        )
    chunk = nz.unnormalize(normalizer.action, chunk_n)

    executed = executed_actions(config, chunk)[:, :DISPLACEMENT_DIMS]
    final = safety_problem(executed_actions(config, chunk), obs_now, context, normalizer, layout)
    slacks = proj.constraint_slacks(final, executed)

    actions, action_clamps = unadapt_chunk(
        config, chunk, observation_tilt(obs_now, layout), params_eff, context.rotation_on
    )
    stats = InferenceStats(
        obs_clamps=jnp.sum(obs_clamps).astype(jnp.int32),
        action_clamps=action_clamps,
        num_projections=state.num_projections,
        qp_iterations=state.qp_iterations,
        qp_max_violation=state.qp_max_violation,
        qp_infeasible=state.qp_infeasible,
        qp_fallbacks=state.qp_fallbacks,
        qp_not_converged=state.qp_not_converged,
        num_guidance_steps=state.num_guidance_steps,
        final_violation=slacks.max_violation(),
        final_safety_violation=jnp.max(
            jnp.where(slacks.safety_on, jax.nn.relu(-slacks.safety), 0.0), initial=0.0
        ),
        final_penalty=slacks.penalty(),
    )
    return actions, stats
