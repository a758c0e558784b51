"""Scripted experts: waypoint paths through the Cartesian controller, from the true geometry.

Each expert is a pure JAX function of the episode state (the sampled object pose in
``state.start``, the controller target in ``state.ctrl``, the step ``state.t``) and of the
gripper geometry as traced arrays (``state.gripper``), so the same compiled program runs it
on any gripper of a batch: on the base gripper it makes the demonstrations, on another
gripper it is the ``oracle`` row. It returns the task's [7] action (flange displacement +
width target), like a policy.

A path is a list of segments of fixed step counts (10 Hz); within a segment the flange
target (and the width target) moves along a smoothstep profile, either in a straight line
(rotation interpolated about a fixed world axis) or rotating about a pivot point (the pour
tilts the pot about its centre). The action at step t moves the controller target onto the
path's pose at t + 1, so the target follows the path exactly and the arm tracks it within
the controller's lag. The pour expert adds a filtered correction for the pot's creep in the
jaws (`grip_correction`).

Grasp heights follow one rule, ``TCP z = object top - GRASP_DEPTH - pad_height / 2`` (the pad
top 1 cm below the top face), kept at least ``TABLE_CLEARANCE`` above the surface under the
pads. With it the G0 path replayed on G4 (TCP 3 cm higher) closes above the block, and on G1 /
G2 / G5 (TCP 4-11 cm lower) drives the fingertips into the table (tested).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from envs.controller import ControllerState
from envs.geometry import matrix_to_rotvec, rot6_to_matrix, rot_z, rotvec_to_matrix
from envs.tasks.base import (
    OBS_FLANGE_POS,
    OBS_FLANGE_ROT,
    OBS_OBJECT_POS,
    OBS_OBJECT_ROT,
    OBS_WIDTH,
)
from envs.tasks.state import GripperGeometry, State

GRASP_DEPTH = 0.01  # m, pad top below the object's top face
TABLE_CLEARANCE = 0.003  # m, least gap between the pad bottom and the surface below
APPROACH_HEIGHT = 0.08  # m, pre-grasp height of the TCP above the grasp
LIFT_CLEARANCE = 0.05  # m, object bottom above the platform top while carrying
PLACE_GAP = 0.005  # m, object bottom above the platform top at release
RETREAT_HEIGHT = 0.08  # m
CORRECTION_GAIN = 0.3  # per step; gain 1 fed the pads' compliance back and went unstable

# The teapot of `envs.props.teapot_mjcf`, in its body frame (m); tests check them against
# the compiled model.
TEAPOT_POST_X = -0.062  # grip post centre
TEAPOT_POST_TOP = 0.055  # grip post top face
TEAPOT_BODY_HALF_X = 0.05  # the pot's +-x faces
TEAPOT_BODY_GAP = 0.002  # m, least gap between a pad and the pot's -x face
TEAPOT_SPOUT_TIP = (0.11, 0.0, 0.06)  # site spout_tip


def _smooth(s: jax.Array) -> jax.Array:
    return s * s * (3.0 - 2.0 * s)


class Path:
    """A piecewise flange path, built segment by segment (static step counts).

    Args:
      pos: [3] start flange position; rot: [3, 3] start tool rotation; width: [] start width.
    """

    def __init__(self, pos: jax.Array, rot: jax.Array, width: jax.Array):
        self.start = (pos, rot)
        self.pos, self.rot, self.width = pos, rot, width
        self.segments: list[tuple] = []

    @property
    def steps(self) -> int:
        return sum(s[0] for s in self.segments)

    def move(self, steps: int, pos=None, rot=None, width=None) -> Path:
        """A straight segment to ``pos`` / ``rot`` / ``width`` (unchanged where None).

        The width target moves along the same smoothstep profile, so the jaws close on the
        object gently (an abrupt zero-width command lets the pads sink ~1 cm into the block
        for one step before the contact pushes them out).
        """
        pos = self.pos if pos is None else pos
        rot = self.rot if rot is None else rot
        width = self.width if width is None else width
        omega = matrix_to_rotvec(rot @ self.rot.T)
        shift = pos - self.pos
        self.segments.append((steps, self.pos, self.rot, omega, shift, None, self.width, width))
        self.pos, self.rot, self.width = pos, rot, width
        return self

    def pivot(self, steps: int, point: jax.Array, rotvec: jax.Array, width=None) -> Path:
        """Rotate the tool by ``rotvec`` (world frame) about ``point`` (and move the width)."""
        width = self.width if width is None else width
        r = rotvec_to_matrix(rotvec)
        self.segments.append((steps, self.pos, self.rot, rotvec, None, point, self.width, width))
        self.pos, self.rot, self.width = point + r @ (self.pos - point), r @ self.rot, width
        return self

    def pose(self, tau: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Flange position [3], rotation [3, 3] and width target at step ``tau``."""
        pos, rot = self.start
        width = self.segments[0][6]
        begin = 0
        for steps, p0, r0, omega, shift, point, w0, w1 in self.segments:
            s = _smooth(jnp.clip((tau - begin) / steps, 0.0, 1.0))
            r = rotvec_to_matrix(s * omega)
            p = p0 + s * shift if point is None else point + r @ (p0 - point)
            active = tau > begin
            pos = jnp.where(active, p, pos)
            rot = jnp.where(active, r @ r0, rot)
            width = jnp.where(active, w0 + s * (w1 - w0), width)
            begin += steps
        return pos, rot, width

    def action(
        self,
        ctrl: ControllerState,
        t: jax.Array,
        correct: Callable | None = None,
        weight: jax.Array | float = 0.0,
    ) -> jax.Array:
        """[7] action that moves the controller target onto the path at step t + 1.

        With ``correct(pos, rot) -> (pos, rot)``, the target keeps an offset from the path
        (its current offset is the controller target minus the path at t) that moves a
        fraction `CORRECTION_GAIN` x ``weight`` per step towards the offset ``correct``
        asks for at t + 1: a first-order filter whose memory is the controller's integrated
        target. With ``weight`` 0 the offset is held, so it neither appears nor vanishes
        abruptly.
        """
        pos, rot, width = self.pose(t + 1)
        if correct is not None:
            pos0, rot0, _ = self.pose(t)
            have_p, have_r = ctrl.pos - pos0, matrix_to_rotvec(ctrl.rot @ rot0.T)
            want_pos, want_rot = correct(pos, rot)
            want_p, want_r = want_pos - pos, matrix_to_rotvec(want_rot @ rot.T)
            k = CORRECTION_GAIN * weight
            pos = pos + have_p + k * (want_p - have_p)
            rot = rotvec_to_matrix(have_r + k * (want_r - have_r)) @ rot
        turn = matrix_to_rotvec(rot @ ctrl.rot.T)
        return jnp.concatenate([pos - ctrl.pos, turn, width[None]])


def grip_correction(
    obs: jax.Array, g: GripperGeometry, nominal_rot: jax.Array, nominal_pos: jax.Array
) -> Callable:
    """A flange-pose correction that keeps a held object on its planned pose.

    The object creeps in the jaws under gravity torque (MuJoCo's soft friction: the teapot
    droops ~10 degrees over a pour). ``nominal_rot`` [3, 3] / ``nominal_pos`` [3] are the
    object's pose in the tool frame (relative to the TCP) at the planned grasp; the current
    one comes from the observation. The returned function maps a planned flange pose to
    the one that puts the object, as it is held now, where the plan puts it.
    """
    down = jnp.array([0.0, 0.0, 1.0]) * g.tcp_offset
    tool = rot6_to_matrix(obs[OBS_FLANGE_ROT])
    tcp = obs[OBS_FLANGE_POS] + tool @ down
    held_rot = tool.T @ rot6_to_matrix(obs[OBS_OBJECT_ROT])
    held_pos = tool.T @ (obs[OBS_OBJECT_POS] - tcp)

    def correct(pos, rot):
        obj_rot = rot @ nominal_rot
        obj_pos = pos + rot @ down + rot @ nominal_pos
        new_rot = obj_rot @ held_rot.T
        return obj_pos - new_rot @ held_pos - new_rot @ down, new_rot

    return correct


def grasp_tcp_height(top: jax.Array, surface: jax.Array, g: GripperGeometry) -> jax.Array:
    """TCP height of the grasp: pad top `GRASP_DEPTH` below ``top``, pads clear of ``surface``."""
    return jnp.maximum(
        top - GRASP_DEPTH - g.pad_height / 2, surface + TABLE_CLEARANCE + g.pad_height / 2
    )


def fold_yaw(yaw: jax.Array, period: float) -> jax.Array:
    """The tool yaw that grasps an object symmetric under rotations by ``period``."""
    return jnp.mod(yaw + period / 2, period) - period / 2


def pick_place(
    state: State,
    object_height: float,
    symmetry: float,
    platform_xy: tuple[float, float],
    platform_h: float,
) -> jax.Array:
    """Pick the object from the table, place it on the platform top, release, retreat."""
    g, s = state.gripper, state.start
    yaw = fold_yaw(s.object_yaw, symmetry)
    rot = rot_z(yaw) @ s.flange_rot
    obj = s.object_pos
    tcp_z = grasp_tcp_height(jnp.float32(object_height), jnp.float32(0.0), g)
    grasp = jnp.array([obj[0], obj[1], tcp_z + g.tcp_offset])
    up = jnp.array([0.0, 0.0, 1.0])
    lift = grasp + (platform_h + LIFT_CLEARANCE) * up
    place = jnp.array([platform_xy[0], platform_xy[1], grasp[2] + platform_h + PLACE_GAP])
    open_w, closed = g.max_opening, jnp.float32(0.0)
    path = Path(s.flange_pos, s.flange_rot, open_w)
    path.move(16, grasp + APPROACH_HEIGHT * up, rot)
    path.move(8, grasp).move(2)
    path.move(5, width=closed)
    path.move(8, lift)
    path.move(12, place.at[2].set(lift[2]))
    path.move(8, place)
    path.move(4, width=open_w)
    path.move(6, place + RETREAT_HEIGHT * up)
    return path.action(state.ctrl, state.t)


def push(state: State, distance: float) -> jax.Array:
    """Hold the grasp, slide the object ``distance`` along +x at constant height, hold."""
    s = state.start
    path = Path(s.flange_pos, s.flange_rot, jnp.float32(0.0))
    path.move(3)
    path.move(15, s.flange_pos + jnp.array([distance, 0.0, 0.0]))
    path.move(5)
    return path.action(state.ctrl, state.t)


PUSH_FROM_ABOVE_STEPS = 16 + 8 + 2 + 5 + 15 + 5  # the segments of `push_from_above`


def push_from_above(
    state: State, object_height: float, symmetry: float, distance: float
) -> jax.Array:
    """From above the table, jaws open: descend to the pick_place grasp, close, slide the
    object ``distance`` along +x at the grasp height, hold (`PUSH_FROM_ABOVE_STEPS`)."""
    g, s = state.gripper, state.start
    rot = rot_z(fold_yaw(s.object_yaw, symmetry)) @ s.flange_rot
    tcp_z = grasp_tcp_height(jnp.float32(object_height), jnp.float32(0.0), g)
    grasp = jnp.array([s.object_pos[0], s.object_pos[1], tcp_z + g.tcp_offset])
    up = jnp.array([0.0, 0.0, 1.0])
    path = Path(s.flange_pos, s.flange_rot, g.max_opening)
    path.move(16, grasp + APPROACH_HEIGHT * up, rot)
    path.move(8, grasp).move(2)
    path.move(5, width=jnp.float32(0.0))
    path.move(15, grasp + jnp.array([distance, 0.0, 0.0]))
    path.move(5)
    return path.action(state.ctrl, state.t)


def teapot_grasp_point(g: GripperGeometry) -> jax.Array:
    """[3] TCP at the grasp in the teapot's frame: pads on the post, clear of the body."""
    x = jnp.minimum(TEAPOT_POST_X, -TEAPOT_BODY_HALF_X - TEAPOT_BODY_GAP - g.pad_width / 2)
    return jnp.array([x, 0.0, TEAPOT_POST_TOP - GRASP_DEPTH - g.pad_height / 2])


def pour(
    state: State,
    cup_mouth: tuple[float, float, float],
    tilt: float,
    reach: float,
    pour_height: float,
    carry_height: float,
    post_width: float,
    return_height: float | None = None,
) -> jax.Array:
    """Grasp the post, carry the pot beside the cup, tilt it over the cup, put it back.

    The pot tilts about its own centre (held ``pour_height`` above the rim, ``reach`` behind
    the cup centre along the spout), which swings the spout tip down into the cup's opening
    while the body stays above the rim; tilting about the tip instead would hold the body
    below the rim, 1 cm from the cup wall.
    """
    g, s = state.gripper, state.start
    r_obj = rot_z(s.object_yaw)
    rot = r_obj @ s.flange_rot
    tcp = s.object_pos + r_obj @ teapot_grasp_point(g)
    grasp = tcp + jnp.array([0.0, 0.0, g.tcp_offset])
    pot_from_flange = s.object_pos - grasp
    up = jnp.array([0.0, 0.0, 1.0])
    forward = r_obj @ jnp.array([1.0, 0.0, 0.0])  # along the spout
    pot_target = jnp.asarray(cup_mouth) - reach * forward + pour_height * up
    over_cup = pot_target - pot_from_flange
    carry = grasp + carry_height * up
    # the way back at its own height (default the way out's): the state then tells the two
    # carries apart, which a policy that sees two frames cannot do from the pose alone
    back = grasp + (carry_height if return_height is None else return_height) * up
    axis = r_obj @ jnp.array([0.0, 1.0, 0.0])  # tilting about +y lowers the +x spout
    open_w, closed = g.max_opening, jnp.float32(0.0)
    path = Path(s.flange_pos, s.flange_rot, open_w)
    path.move(16, grasp + APPROACH_HEIGHT * up, rot)
    path.move(8, grasp).move(2)
    path.move(5, width=closed)
    path.move(6, carry)
    path.move(14, over_cup.at[2].set(carry[2]))
    path.move(4, over_cup)
    path.pivot(12, pot_target, tilt * axis)
    path.move(3)
    path.pivot(12, pot_target, -tilt * axis)
    path.move(4, over_cup.at[2].set(back[2]))
    path.move(14, back)
    path.move(6, grasp + PLACE_GAP * up)
    path.move(4, width=open_w)
    path.move(5, grasp + RETREAT_HEIGHT * up)
    # Hold the pot on its plan while it is in the jaws (opening at most the post's width);
    # after the release the offset stays, so the open jaws do not swing.
    held = jnp.clip((post_width + 0.004 - state.obs[OBS_WIDTH]) / 0.004, 0.0, 1.0)
    correct = grip_correction(state.obs, g, rot.T @ r_obj, rot.T @ (s.object_pos - tcp))
    return path.action(state.ctrl, state.t, correct, held)
