"""Tasks with outcomes, their scripted experts, and the registry behind `envs.load`.

    env = envs.load("pick_place", robot="franka", gripper="G0", platform_h=0.22)
    state = env.reset(jax.random.PRNGKey(0))            # one episode (batch with `batched`)
    state = env.step(state, env.expert(state))          # [7] action: flange delta + width
    envs.tasks.outcomes.classify(state.metrics.outcome)

``gripper`` may also be a sequence (one batched model; ``reset(rng, config=i)`` picks one).
Keyword options override fields of the task's `default_config()`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from types import ModuleType

from envs.grippers import GripperSpec
from envs.robots import RobotSpec
from envs.tasks import outcomes, pick_place, pour, push
from envs.tasks.base import Task
from envs.tasks.outcomes import OUTCOMES

ALL_TASKS: dict[str, tuple[ModuleType, type[Task]]] = {
    "pick_place": (pick_place, pick_place.PickPlace),
    "push": (push, push.Push),
    "pour": (pour, pour.Pour),
}


def _module(task: str) -> ModuleType:
    if task not in ALL_TASKS:
        raise ValueError(f"task={task!r} is unknown: known tasks are {sorted(ALL_TASKS)}")
    return ALL_TASKS[task][0]


def task_class(task: str) -> type[Task]:
    """The `Task` subclass of ``task``: its class facts (objects, ...) without a build."""
    _module(task)
    return ALL_TASKS[task][1]


def config_fields(task: str) -> frozenset[str]:
    """The option names that ``task``'s config accepts."""
    return frozenset(type(default_config(task)).__dataclass_fields__)


def default_config(task: str):
    """A fresh default config of ``task``."""
    return _module(task).default_config()


def make_config(task: str, config=None, **overrides):
    """``config`` (or the default) with ``overrides`` applied; unknown fields are an error."""
    config = config if config is not None else default_config(task)
    fields = set(type(config).__dataclass_fields__)
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown {task} option(s) {unknown}: known are {sorted(fields)}")
    return config.replace(**overrides) if overrides else config


# Fields whose default changed: a record written before the field existed (so without it)
# was made with the value here, not today's default. The joint servos were ``hold`` and
# pour's spout pointed along +x (``object_yaw`` 0) until ``cubic`` and the sideways pot
# became the defaults; every record since names both.
FORMER_DEFAULTS = {"servo": "hold", "object_yaw": 0.0}


def recorded_fields(task: str, fields: dict) -> dict:
    """``fields`` of a JSON record of ``task``'s config with the fields it lacks filled in:
    `FORMER_DEFAULTS` where they name the field, else today's default (a field added later
    held its default then). Unknown fields are left for `make_config` to refuse."""
    default = dataclasses.asdict(default_config(task))
    missing = set(default) - set(fields)
    filled = {f: FORMER_DEFAULTS.get(f, default[f]) for f in missing}
    return {**filled, **fields}


def config_from_json(task: str, fields: dict):
    """The config of ``task`` that a JSON record holds (``dataclasses.asdict`` of one, as a
    dataset's ``meta.json`` keeps it: lists become tuples; missing fields as
    `recorded_fields`); bad fields are a ValueError."""
    fields = recorded_fields(task, fields)
    return make_config(
        task, **{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    )


def load(
    task: str,
    robot: str | RobotSpec = "franka",
    gripper: str | GripperSpec | Sequence[str | GripperSpec] = "G0",
    config=None,
    *,
    backend: str = "jax",
    **options,
) -> Task:
    """Builds the environment of ``task`` for ``robot`` and one or several grippers, stepped
    by physics ``backend`` (`envs.physics.BACKENDS`)."""
    _module(task)
    return ALL_TASKS[task][1](robot, gripper, make_config(task, config, **options), backend=backend)


__all__ = [
    "ALL_TASKS",
    "FORMER_DEFAULTS",
    "OUTCOMES",
    "Task",
    "config_fields",
    "default_config",
    "load",
    "make_config",
    "outcomes",
    "recorded_fields",
    "task_class",
]
