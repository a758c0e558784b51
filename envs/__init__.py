"""MJX scenes: robots, parametric grippers, props, batched models and the Cartesian controller.

`envs` knows nothing of policies. Public entry points: `GRIPPERS`, `GripperSpec`, `ROBOTS`,
`make_model`, `batch_models`, `batched`, the controller in `envs.controller`, and the tasks:
`load(task, robot=..., gripper=..., **options)` (`envs.tasks`: outcomes, scripted experts,
compiled scripted rollouts and demonstration collection).

Importing `envs` adds ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` unless the
user set that flag: with XLA's CPU fusion emitters on, any loop around `mjx.step` (a scan
over control steps, `lax.map` over envs) ran 30-60x slower on CPU here, growing with the
depth of the kinematic chain (measured in `results/physics_cpu.json`). The flag has to be in
place before JAX creates its CPU backend; it has no effect on GPU. jaxlib 0.11 no longer
knows the flag (an unknown XLA flag aborts the process), so it is only added for jaxlib < 0.11.
"""

import os as _os

# jaxlib 0.10.x has the flag; 0.11.2 (the GPU hosts') aborts the process on an unknown XLA
# flag ("Unknown flag in XLA_FLAGS"), so it is added only where it exists.
from jaxlib.version import __version__ as _jaxlib_version

if "xla_cpu_use_fusion_emitters" not in _os.environ.get("XLA_FLAGS", "") and tuple(
    int(p) for p in _jaxlib_version.split(".")[:2]
) < (0, 11):
    _os.environ["XLA_FLAGS"] = (
        _os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
    ).strip()

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" to stdout when warp-lang, which only the optional
# Warp backend needs (`envs.physics`), is absent; keep that out of the entry points' output.
with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401

from envs.grippers import BASE_GRIPPER, GRIPPERS, GripperSpec, get_gripper
from envs.robots import ROBOTS, RobotSpec, dh_flange_pose, get_robot
from envs.scene import OBJECTS, TASKS, SceneOptions, make_model, scene_ids
from envs.tasks import ALL_TASKS, OUTCOMES, load

# The compiler options (``jax.jit(..., compiler_options=...)``) of programs without physics
# that are mostly random-number generation, such as a network's parameter initialization:
# the fusion emitters back on for them alone. The small policy's initialization compiles in
# 7.6 s with them against 15 s without (2-core CPU, jaxlib 0.10.2), to the same bits; a
# training step compiles alike and runs 15% slower, so it keeps the process's setting.
INIT_COMPILER_OPTIONS = (
    {"xla_cpu_use_fusion_emitters": True}
    if tuple(int(p) for p in _jaxlib_version.split(".")[:2]) < (0, 11)
    else None
)

__all__ = [
    "INIT_COMPILER_OPTIONS",
    "ALL_TASKS",
    "BASE_GRIPPER",
    "GRIPPERS",
    "GripperSpec",
    "OBJECTS",
    "OUTCOMES",
    "ROBOTS",
    "RobotSpec",
    "SceneOptions",
    "TASKS",
    "dh_flange_pose",
    "get_gripper",
    "get_robot",
    "load",
    "make_model",
    "scene_ids",
]
