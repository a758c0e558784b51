"""Simulation building blocks shared by tasks, experts and tests.

`initial_data` makes the starting `mjx.Data` of each configuration from C MuJoCo (keyframe
``home`` + `mj_forward`), stacked to match a `batch_models` batch; `substeps` advances one
control period; `cartesian_rollout` executes a sequence of flange displacements and width
targets open loop through the Cartesian controller (used by the grasp tests and to replay
demonstrations on other grippers).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

from envs.controller import ArmIndex, ControllerConfig, control, flange_pose, init_controller


def initial_data(models: Sequence[mujoco.MjModel], key: int | str = "home") -> mjx.Data:
    """Per-model data at keyframe ``key`` after `mj_forward`, stacked on axis 0 [G, ...]."""
    ds = []
    for m in models:
        d = mujoco.MjData(m)
        k = key if isinstance(key, int) else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, key)
        mujoco.mj_resetDataKeyframe(m, d, k)
        mujoco.mj_forward(m, d)
        ds.append(mjx.put_data(m, d))
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ds)


def substeps(m: mjx.Model, d: mjx.Data, n: int) -> mjx.Data:
    """``n`` physics steps with the current controls (a scan, no Python loop)."""
    return jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=n)[0]


@struct.dataclass
class Trace:
    """Per-control-step samples of an open-loop rollout, each of shape [T, ...].

    flange: [T, 3] measured flange position; tcp: [T, 3] TCP position; object: [T, 3] object
    body position (zeros if the scene has none); width: [T] jaw opening (m); target: [T, 3]
    the controller's target flange position.
    """

    flange: jax.Array
    tcp: jax.Array
    object: jax.Array
    width: jax.Array
    target: jax.Array


def cartesian_rollout(
    m: mjx.Model,
    idx: ArmIndex,
    d: mjx.Data,
    deltas: jax.Array,
    widths: jax.Array,
    n_substeps: int,
    config: ControllerConfig | None = None,
) -> tuple[mjx.Data, Trace]:
    """Executes ``deltas`` [T, 6] and ``widths`` [T] through the controller, open loop.

    Each control step computes the controls once and holds them for ``n_substeps``
    physics steps. Returns the final data and a `Trace` sampled after each control step.
    """
    ids = idx.ids
    config = config or ControllerConfig()

    def step(carry, inp):
        d, cs = carry
        delta, width = inp
        ctrl, cs = control(m, d, idx, cs, delta, width, config)
        d = substeps(m, d.replace(ctrl=ctrl), n_substeps)
        flange, _ = flange_pose(idx, d)
        obj = d.xpos[ids.object_body] if ids.object_body >= 0 else jnp.zeros(3)
        opening = d.qpos[ids.finger_qpos[0]] + d.qpos[ids.finger_qpos[1]]
        sample = Trace(flange, d.site_xpos[ids.tcp_site], obj, opening, cs.pos)
        return (d, cs), sample

    (d, _), trace = jax.lax.scan(step, (d, init_controller(idx, d)), (deltas, widths))
    return d, trace
