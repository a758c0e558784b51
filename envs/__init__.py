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

import contextlib as _contextlib
import io as _io

# First: it sets XLA_FLAGS, which must be in place before JAX creates its CPU backend.
from envs.xla_flags import INIT_COMPILER_OPTIONS  # isort: skip

# mujoco.mjx prints "Failed to import warp" to stdout when warp-lang, which only the optional
# Warp backend needs (`envs.physics`), is absent; keep that out of the entry points' output.
with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401

from envs.grippers import BASE_GRIPPER, GRIPPERS, GripperSpec, get_gripper
from envs.robots import ROBOTS, RobotSpec, dh_flange_pose, get_robot
from envs.scene import OBJECTS, TASKS, SceneOptions, make_model, scene_ids
from envs.tasks import ALL_TASKS, OUTCOMES, load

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
