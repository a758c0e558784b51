"""What the commands and tools of `benchmarks` share: one-line errors on stderr and exit
code 2 for bad input, checks of output paths and scenes, and the commit a record came from.

Writing files atomically is `dpadapt_jax.files`; checking a number's range,
`envs.checks.check_range`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

EXIT_BAD_INPUT = 2
POLICY_ROOT = Path("results") / "policies"
# The shipped policy that each policy kind of a task runs when no flag names one
# (`shipped_policy`): those trained on demonstrations with today's task defaults (cubic
# servos; pour's pot sideways). The earlier ones stay beside them as the policies of the
# `hold`-servo records (pick_place/{diffusion,bc,dp3,ours}, pour/{diffusion,bc};
# results/README.md says which record ran which). Push's grasped-start policies were trained on
# `hold` demonstrations and are the default still: they push alike with cubic servos.
DEFAULT_POLICIES = {
    "pick_place": {
        "diffusion": "diffusion_cubic_tilt_noise",
        "bc": "bc_cubic",
        "dp3": "dp3_cubic",
        "ours": "ours_cubic",
    },
    "pour": {"diffusion": "diffusion_default_cubic", "bc": "bc_cubic"},
}
# Seeds are PRNGKey seeds: two seeds that agree mod 2^32 would give the same keys, so every
# command takes [0, MAX_SEED]; episode counts stay below MAX_EPISODES.
MAX_SEED = 2**31 - 1
MAX_EPISODES = 100_000


def fail(message: str, code: int = EXIT_BAD_INPUT):
    """Prints ``message`` as one line on stderr and exits with ``code``."""
    print(" ".join(str(message).split()), file=sys.stderr)
    raise SystemExit(code)


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line and exit with code 2."""

    def error(self, message: str):
        fail(f"{self.prog}: error: {message}")


def can_write_dir(directory: Path) -> bool:
    """Whether a file can be created in ``directory``: a probe that leaves no trace.

    ``os.access`` alone says yes to root on read-only or virtual file systems.
    """
    try:
        with tempfile.TemporaryFile(dir=directory):
            return True
    except OSError:
        return False


def nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists (what creating ``path`` writes into)."""
    while not path.exists():
        path = path.parent
    return path


def check_output_file(flag: str, path: Path) -> None:
    """ValueError (naming ``flag``) unless the file ``path`` can be written; creates nothing."""
    if path.exists() and (path.is_dir() or not os.access(path, os.W_OK)):
        raise ValueError(f"{flag} {str(path)!r} exists and is not a writable file")
    parent = nearest_existing(path.parent)
    if not parent.is_dir() or not can_write_dir(parent):
        raise ValueError(f"{flag} {str(path)!r} cannot be written: {str(parent)!r} is not writable")


def check_output_dir(flag: str, path: Path, empty: bool = False) -> None:
    """ValueError (naming ``flag``) unless ``path`` is a writable directory (an empty one with
    ``empty``) or can be created as one; creates nothing."""
    if path.exists():
        if not path.is_dir():
            raise ValueError(f"{flag} {str(path)!r} exists and is not a directory")
        if empty and any(path.iterdir()):
            raise ValueError(f"{flag} {str(path)!r} exists and is not empty")
        if not can_write_dir(path):
            raise ValueError(f"{flag} {str(path)!r} is not writable")
        return
    parent = nearest_existing(path.parent)
    if not parent.is_dir() or not can_write_dir(parent):
        raise ValueError(f"{flag} {str(path)!r} cannot be created: {str(parent)!r} is not writable")


def open_policy(
    flag: str,
    path: Path,
    task: str,
    *,
    kind: str = "diffusion",
    obs_dim: int | None = None,
    vision: bool | None = None,
    grasp_map: bool | None = None,
) -> tuple[dict, tuple]:
    """ValueError naming ``flag`` unless ``path`` is a policy checkpoint of ``task`` and of
    ``kind`` (with ``obs_dim`` observations, seeing point clouds or not, and reading the
    grasp map G*prob or not, where given);
    returns its meta and `dpadapt_jax.checkpoint.load_policy`'s (config, params, normalizer):
    every array read and checked, nothing compiled."""
    from dpadapt_jax import checkpoint

    name = f"{flag} {str(path)!r}"
    if not path.exists():
        raise ValueError(f"{name} does not exist")
    try:
        meta = checkpoint.read_meta(path)
    except Exception as err:  # orbax raises several types for a non-checkpoint
        raise ValueError(f"{name} is not a policy checkpoint ({err})") from None
    trained = (meta.get("dataset") or {}).get("task")
    if trained != task:
        raise ValueError(f"{name} was trained on task {trained!r}, not {task!r}")
    pc = meta["policy_config"]
    if pc.get("kind") != kind:
        raise ValueError(f"{name} is a {pc.get('kind')} policy, expected {kind}")
    if obs_dim is not None and pc.get("obs_dim") != obs_dim:
        raise ValueError(f"{name} takes observations of {pc.get('obs_dim')}, {task} has {obs_dim}")
    sees = pc.get("vision") is not None
    if vision is not None and sees != vision:
        what, other = ("point-cloud", "state") if sees else ("state", "point-cloud")
        raise ValueError(f"{name} is a {what} policy, expected a {other} one")
    has_map = sees and pc["vision"].get("grasp_map") is not None
    if grasp_map is not None and sees and has_map != grasp_map:
        what, other = ("with", "without") if has_map else ("without", "with")
        raise ValueError(
            f"{name} is a point-cloud policy {what} the grasp map G*prob, expected one {other} it"
        )
    try:
        return meta, checkpoint.load_policy(path)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None


def find_factory(flag: str, target: str):
    """The callable ``module:attribute`` that ``target`` names (a policy factory,
    `dpadapt_jax.interface`); ValueError naming ``flag`` when it cannot be imported or is not
    callable. Imports the module (which may import JAX) but starts no backend."""
    import importlib

    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise ValueError(
            f"{flag} {target!r}: expected MODULE:FACTORY, e.g. benchmarks.examples.linear:factory"
        )
    try:
        found = importlib.import_module(module)
    except Exception as err:  # ImportError, or whatever the module raised at import
        raise ValueError(
            f"{flag} {target!r}: module {module!r} cannot be imported ({type(err).__name__}: {err})"
        ) from None
    factory = found
    for part in attr.split("."):
        if not hasattr(factory, part):
            raise ValueError(f"{flag} {target!r}: module {module!r} has no {attr!r}")
        factory = getattr(factory, part)
    if not callable(factory):
        raise ValueError(
            f"{flag} {target!r}: {attr!r} is {type(factory).__name__}, not a callable factory"
        )
    return factory


def parse_policy_args(flag: str, items: list[str] | None) -> dict[str, str]:
    """``KEY=VALUE`` strings -> a dict (the factory's keyword arguments, as strings)."""
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE with KEY a Python identifier")
        if key in out:
            raise ValueError(f"{flag} gives {key!r} twice")
        out[key] = value
    return out


def open_external(flag: str, target: str, kwargs: dict[str, str], task: str, obs_dim: int):
    """A user's policy: ``factory(task, **kwargs)`` of ``target`` (`find_factory`), checked
    with `dpadapt_jax.constrained.check_bundle` (one prediction traced, nothing compiled);
    ValueError naming ``flag`` otherwise. Returns the `PolicyBundle`."""
    from dpadapt_jax import constrained

    factory = find_factory(flag, target)
    try:
        bundle = factory(task, **kwargs)
    except Exception as err:  # the user's code: one line naming what it raised
        text = " ".join(str(err).split())
        raise ValueError(
            f"{flag} {target!r}: the factory raised {type(err).__name__}: {text}"
        ) from None
    return constrained.check_bundle(bundle, obs_dim=obs_dim, what=f"{flag} {target!r}")


def policy_label(target: str, kwargs: dict[str, str], bundle) -> str:
    """The sweep's ``checkpoint`` column for a user's policy: what names it and its label."""
    args = ",".join(f"{k}={v}" for k, v in sorted(kwargs.items()))
    text = f"policy:{target}" + (f"({args})" if args else "")
    return text + (f"@{bundle.label}" if bundle.label else "")


def parse_task_options(flag: str, items: list[str] | None, flagged: tuple[str, ...] = ()) -> dict:
    """``KEY=VALUE`` strings -> task config overrides: each VALUE read as JSON where it is
    JSON (numbers, true/false, lists as tuples), else as the string itself. A key in
    ``flagged`` (a field the command has its own flag for) is refused, naming that flag."""
    options: dict = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} {item!r} must look like KEY=VALUE")
        if key in options:
            raise ValueError(f"{flag} gives {key!r} twice")
        if key in flagged:
            raise ValueError(f"{flag} {key}: give it as --{key.replace('_', '-')}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        options[key] = tuple(value) if isinstance(value, list) else value
    return options


def check_scene(task: str, robot: str, gripper: str) -> None:
    """ValueError naming --task, --robot or --gripper when it is unknown or they don't pair."""
    from envs import GRIPPERS, ROBOTS
    from envs.scene import check_pairing
    from envs.tasks import ALL_TASKS

    if task not in ALL_TASKS:
        raise ValueError(f"unknown --task {task!r}; known: {', '.join(sorted(ALL_TASKS))}")
    if robot not in ROBOTS:
        raise ValueError(f"unknown --robot {robot!r}; known: {', '.join(sorted(ROBOTS))}")
    if gripper not in GRIPPERS:
        raise ValueError(f"unknown --gripper {gripper!r}; known: {', '.join(sorted(GRIPPERS))}")
    check_pairing(ROBOTS[robot], GRIPPERS[gripper])


def git_sha() -> str | None:
    """``$DPADAPT_GIT_SHA`` if set (a copied tree whose .git may be stale), else HEAD's sha.

    None where neither says (no git, not a checkout).
    """
    if os.environ.get("DPADAPT_GIT_SHA"):
        return os.environ["DPADAPT_GIT_SHA"]
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def check_backend_flag(backend: str) -> None:
    """``--backend``: a known physics backend, and warp-lang importable for ``warp``
    (ValueError naming the flag, before anything compiles)."""
    from envs import physics

    if backend not in physics.BACKENDS:
        raise ValueError(f"--backend {backend!r} is unknown; known: {', '.join(physics.BACKENDS)}")
    if backend == "warp" and not physics.warp_available():
        raise ValueError(
            '--backend warp needs the warp-lang package: pip install -e ".[warp]" '
            "(warp-lang 1.18.0, the mujoco-mjx[warp] pin)"
        )


def shipped_policy(task: str, policy: str = "diffusion") -> Path:
    """The shipped checkpoint that policy kind ``policy`` ("diffusion", "bc", "dp3", "ours")
    of ``task`` runs by default: `DEFAULT_POLICIES`, else ``results/policies/TASK/POLICY``."""
    return POLICY_ROOT / task / DEFAULT_POLICIES.get(task, {}).get(policy, policy)
