"""Success-rate sweeps: methods x grippers of one scene -> CSV, Markdown table and PNG.

    python -m benchmarks.sweep                      # the small default sweep (shipped policies)
    python -m benchmarks.sweep --task pick_place --robot franka --object block \\
        --platform-h 0.09 --grippers G0,G1,G2,G3,G4,G5 --methods all --episodes 100 \\
        --out results/sweeps/case1.csv
    python -m benchmarks.sweep --grid tcp_offset=0.06:0.24:10,max_opening=0.06:0.12:4 \\
        --methods dp,dp_adapt,dp_proj,dp_ap --episodes 100 --out results/sweeps/heatmap.csv
    python -m benchmarks.sweep --config smoke       # the CI configuration
    python -m benchmarks.sweep --task pour --robot kuka --grippers G5,G6 --methods oracle \\
        --option servo=cubic --option object_yaw=1.5708   # any other task config field

Every episode of every cell runs inside one compiled program (`dpadapt_jax.rollout.
make_rollout`): the diffusion methods are traced switches, ``bc`` runs its network in
the same loop and ``oracle`` the task's scripted expert with the true geometry, each episode
keeping its own source's actions; a sweep compiles once. Episode
e of every cell uses the same key (``episode_keys(seed, e)``): the same initial state and
noise for every method and gripper (common random numbers), and a cell's result does not
depend on which other cells share its batch. Batches have a fixed size per program, so a
resumed sweep computes exactly what an uninterrupted one does.

After every batch the CSV (schema: `benchmarks.report`), the Markdown table and the PNG are
rewritten atomically, and the task config beside them (``.json``: start pose, episode length
and the rest). Rerunning with the same ``--out`` skips the finished cells; a cell of the same
key with other settings (episodes, seed, policy, task config) is an error. Everything is checked
before anything is compiled or written: bad input prints one line and exits with code 2. The
arguments that need no JAX backend (all but the policies' checkpoints, whose reader starts one,
and the device count) are checked before a multi-host run joins its coordinator; the policies'
weights are read and checked in full (`dpadapt_jax.checkpoint.load_policy`) and kept for the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

from benchmarks import report
from benchmarks.common import (
    MAX_EPISODES,
    MAX_SEED,
    OneLineParser,
    check_backend_flag,
    check_output_file,
    fail,
    find_factory,
    git_sha,
    open_external,
    open_policy,
    parse_policy_args,
    parse_task_options,
    policy_label,
    shipped_policy,
)
from dpadapt_jax.files import write_json

DEFAULT_OUT = Path("out") / "sweep.csv"
DEFAULTS = dict(  # the no-argument sweep: <= 5 minutes on 2 CPU cores
    task="pick_place",
    robot="franka",
    object=None,
    platform_h=None,
    start_pose=None,
    pad_contact=None,
    grippers="G0,G1,G4",
    grid=None,
    methods="dp,dp_ap,oracle",
    episodes=8,
    seed=0,
    max_steps=None,
    batch=None,
)
CONFIGS = {  # --config presets; explicit arguments override them
    "default": {},
    "smoke": dict(grippers="G0,G1", methods="dp,dp_ap,bc,oracle", episodes=3, max_steps=16),
}
DEFAULT_BATCH = {"cpu": 64, "gpu": 4096}
# jaxlib's LAPACK kernels split a batch of more than about 180 of the scenes' factorizations
# over XLA's CPU thread pool from inside that pool; a 2-core host hung at 300 and 400
MAX_CPU_BATCH = 160
MAX_GRID_GRIPPERS = 10_000  # the heatmap has 40; each gripper is a C-compiled model
PROGRAMS = ("one", "per-kind")
MAX_BATCH = 1_000_000
MAX_PROCESSES = 65_536  # multi-host: processes of one run
GRID_LENGTHS = ("tcp_offset", "max_opening")  # grid fields the CSV keys hold (report.length)


OPTION_FIELDS = ("platform_h", "start_pose", "pad_contact", "max_steps")  # None: task default


def task_options(task: str, obj: str, **given) -> dict:
    """The task config overrides of a sweep: its object (not pour's) and each given field
    of `OPTION_FIELDS` that is not None."""
    from envs.tasks import config_fields

    opts = {"object": obj} if "object" in config_fields(task) else {}
    opts.update({name: value for name, value in given.items() if value is not None})
    return opts


@dataclasses.dataclass(frozen=True)
class Cell:
    gripper: int  # index into the sweep's grippers
    method: str


@dataclasses.dataclass(frozen=True)
class Spec:
    """A validated sweep."""

    task: str
    robot: str
    object: str
    platform_h: float | None
    start_pose: str | None  # pick_place and pour; None: the task's default
    pad_contact: str | None  # None: the task's default ("box")
    grippers: tuple  # GripperSpec
    methods: tuple[str, ...]
    episodes: int
    seed: int
    max_steps: int | None
    batch: int
    # (policy, checkpoint) of each trained policy the methods run (`methods.POLICIES`)
    checkpoints: tuple[tuple[str, Path], ...]
    out: Path
    devices: int = 1
    programs: str = "one"  # one compiled program for every method, or one per kind
    # (policy, (config, params, normalizer)) as validation read them (the runner reuses them)
    loaded: tuple = dataclasses.field(default=(), compare=False, repr=False)
    # --policy: the checkpoint column of the user's policy that runs the state diffusion rows
    # (`benchmarks.common.policy_label`); its bundle is in ``loaded``
    external: str = ""
    # --option: the other task config fields given, as sorted (field, value) pairs
    extra_options: tuple = ()
    backend: str = "jax"  # the physics backend (`envs.physics.BACKENDS`)

    def options(self) -> dict:
        """Task config overrides."""
        given = {name: getattr(self, name) for name in OPTION_FIELDS}
        return {**task_options(self.task, self.object, **given), **dict(self.extra_options)}

    def settings(self) -> dict:
        """The full task config the cells are run with (kept beside the CSV: `settings_path`)."""
        from envs.tasks import make_config

        config = dataclasses.asdict(make_config(self.task, **self.options()))
        out = {"task": self.task, "robot": self.robot, "task_config": config}
        if self.backend != "jax":  # earlier records, all of the JAX backend, lack the key
            out["backend"] = self.backend
        return out


def settings_path(csv_path: Path) -> Path:
    """The JSON beside a sweep CSV recording its task config (checked when resuming)."""
    return Path(csv_path).with_suffix(".json")


def _parser() -> argparse.ArgumentParser:
    from dpadapt_jax.methods import METHODS
    from envs import GRIPPERS, ROBOTS, TASKS
    from envs.grippers import GRID_FIELDS

    p = OneLineParser(
        prog="benchmarks.sweep",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[1:12]),
    )
    p.add_argument("--config", default="default", help=f"preset: {', '.join(CONFIGS)}")
    p.add_argument("--task", help=f"one of {', '.join(TASKS)} (default pick_place)")
    p.add_argument("--robot", help=f"one of {', '.join(ROBOTS)} (default franka)")
    p.add_argument("--object", help="pick_place/push: block or banana; pour: teapot")
    p.add_argument("--platform-h", type=float, help="platform height (m), pick_place and pour")
    p.add_argument(
        "--start-pose",
        help="pick_place and pour: tcp (every TCP starts at G0's start; default) or joint "
        "(the robot's home joints)",
    )
    p.add_argument(
        "--pad-contact",
        help="box (the pads meet the table and platform; default) or edge (a capsule along "
        "each pad's lower edge does: fewer contacts)",
    )
    p.add_argument(
        "--option",
        action="append",
        metavar="KEY=VALUE",
        help="any other field of the task's config (VALUE as JSON where it is), e.g. "
        "servo=cubic or, for pour, object_yaw=1.5708; repeat for more",
    )
    p.add_argument(
        "--backend",
        default="jax",
        help="physics: jax (MJX's JAX implementation; default) or warp (MJX-Warp; needs the "
        "warp extra, one device)",
    )
    p.add_argument("--grippers", help=f"comma list of catalogue ids ({', '.join(GRIPPERS)})")
    p.add_argument(
        "--grid",
        help="gripper grid from G0, per field a value or start:stop:count, e.g. "
        "tcp_offset=0.06:0.24:10,max_opening=0.06:0.12:4; fields: " + ", ".join(GRID_FIELDS),
    )
    p.add_argument(
        "--methods",
        help=f"comma list or 'all' (the point-cloud rows where their policy exists): "
        f"{', '.join(METHODS)}",
    )
    p.add_argument("--episodes", type=int, help="episodes per cell")
    p.add_argument("--seed", type=int, help="episode keys (default 0)")
    p.add_argument("--max-steps", type=int, help="episode length limit (default: the task's)")
    p.add_argument(
        "--batch",
        type=int,
        help="episodes per compiled call (default 64 CPU, 4096 GPU; on CPU keep it under about "
        "180: the README's performance notes say why)",
    )
    shipped = "default: the task's shipped one, benchmarks.common.DEFAULT_POLICIES"
    p.add_argument("--checkpoint", help=f"diffusion policy ({shipped})")
    p.add_argument("--bc-checkpoint", help=f"BC policy ({shipped})")
    p.add_argument("--dp3-checkpoint", help=f"point-cloud diffusion policy ({shipped})")
    p.add_argument(
        "--ours-checkpoint", help=f"point-cloud policy with the grasp map G*prob ({shipped})"
    )
    p.add_argument(
        "--policy",
        help="MODULE:FACTORY: your own policy runs the state diffusion rows (dp, dp_ap, ...) "
        "instead of --checkpoint; FACTORY(task, **policy_args) returns a "
        "dpadapt_jax.interface.PolicyBundle (README: bring your own policy)",
    )
    p.add_argument(
        "--policy-arg",
        action="append",
        metavar="KEY=VALUE",
        help="a keyword argument (a string) for --policy's factory; repeat for more",
    )
    p.add_argument(
        "--devices", type=int, help="devices to shard each batch over (default: all local)"
    )
    p.add_argument("--coordinator", help="multi-host: jax.distributed coordinator host:port")
    p.add_argument("--num-processes", type=int, help="multi-host: number of processes")
    p.add_argument("--process-id", type=int, help="multi-host: this process's id")
    p.add_argument(
        "--programs",
        default="one",
        help="one (every method in one compiled program: one compile; default) or per-kind "
        "(diffusion, bc and oracle each their own: three compiles, but on CPU the oracle and "
        "bc episodes skip the denoiser)",
    )
    p.add_argument("--out", default=str(DEFAULT_OUT), help="CSV path (.md and .png beside it)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def parse_grid(text: str) -> list[dict[str, float]]:
    """``field=v|start:stop:count,...`` -> the product of the values, as dicts."""
    import itertools

    import numpy as np

    from envs.grippers import GRID_FIELDS

    axes: dict[str, list[float]] = {}
    texts: dict[str, str] = {}  # each field's values as given
    for part in text.split(","):
        name, sep, values = part.partition("=")
        name = name.strip()
        if not sep or not values:
            raise ValueError(
                f"--grid entry {part!r}: expected field=value or field=start:stop:count"
            )
        if name not in GRID_FIELDS:
            raise ValueError(f"--grid field {name!r} is unknown: known {', '.join(GRID_FIELDS)}")
        if name in axes:
            raise ValueError(f"--grid field {name!r} is given twice")
        bits = values.split(":")
        try:
            if len(bits) == 1:
                axes[name] = [float(bits[0])]
            elif len(bits) == 3:
                start, stop, count = float(bits[0]), float(bits[1]), int(bits[2])
                if not 1 <= count <= 1000:
                    raise ValueError
                axes[name] = [float(round(v, 6)) for v in np.linspace(start, stop, count)]
            else:
                raise ValueError
        except ValueError:
            raise ValueError(
                f"--grid {name}={values!r}: expected a number or start:stop:count "
                "(count an integer in [1, 1000])"
            ) from None
        texts[name] = values
    count = math.prod(len(values) for values in axes.values())
    if count > MAX_GRID_GRIPPERS:
        raise ValueError(
            f"--grid gives {count} grippers: allowed at most {MAX_GRID_GRIPPERS} (each is a "
            "model compiled by C MuJoCo and a column of the batched model)"
        )
    for name, values in axes.items():
        _check_distinct(name, texts[name], values)
    return [dict(zip(axes, combo, strict=True)) for combo in itertools.product(*axes.values())]


def _check_distinct(name: str, text: str, values: list[float]) -> None:
    """ValueError naming two points of a grid axis that would be one gripper: equal once
    rounded to 6 decimals, or (lengths) equal at the CSV's 4 decimals (`report.length`)."""
    seen: dict[str, float] = {}
    for value in values:
        key = report.length(value) if name in GRID_LENGTHS else repr(value)
        if key in seen:
            if seen[key] == value:
                raise ValueError(
                    f"--grid {name}={text!r} gives {value!r} twice (grid values are rounded to "
                    "6 decimals): use fewer points or a wider range"
                )
            raise ValueError(
                f"--grid {name}={text!r}: the points {seen[key]!r} and {value!r} are both {key} "
                "in the CSV (lengths to 0.1 mm), so they would be one gripper: use fewer points "
                "or a wider range"
            )
        seen[key] = value


def _split(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def _check_writable(path: Path) -> None:
    if path.exists() and path.is_dir():
        raise ValueError(f"--out {str(path)!r} is a directory: give a .csv path")
    if path.suffix != ".csv":
        raise ValueError(f"--out {str(path)!r}: expected a path ending in .csv")
    for p in (path, *report.side_paths(path), settings_path(path)):
        check_output_file("--out", p)


def _checkpoint_path(args: argparse.Namespace, task: str, policy: str) -> Path:
    """The checkpoint of trained policy ``policy``: its flag's value or the default path."""
    from dpadapt_jax import methods as me

    flag = me.POLICIES[policy].flag
    return Path(getattr(args, flag.lstrip("-").replace("-", "_")) or shipped_policy(task, policy))


def _all_methods(args: argparse.Namespace, task: str) -> list[str]:
    """``--methods all``: every row of the state policy, BC and the oracle, and the rows of the
    point-cloud policies whose checkpoint is given or shipped for the task."""
    from dpadapt_jax import methods as me

    keep = []
    for name, spec in me.METHODS.items():
        source = me.POLICIES[spec.policy]
        if not source.vision or _checkpoint_path(args, task, spec.policy).exists():
            keep.append(name)
    return keep


def _check_policy(path: Path, task: str, policy: str, obs_dim: int) -> tuple:
    """ValueError naming the policy's flag unless ``path`` is a usable policy of ``task``
    (`benchmarks.common.open_policy`); returns its (config, params, normalizer)."""
    from dpadapt_jax import methods as me

    source = me.POLICIES[policy]
    _, loaded = open_policy(
        source.flag,
        path,
        task,
        kind=source.kind,
        obs_dim=obs_dim,
        vision=source.vision,
        grasp_map=source.grasp_map if source.vision else None,
    )
    return loaded


def check_multihost(args: argparse.Namespace) -> None:
    """ValueError unless --coordinator HOST:PORT, --num-processes and --process-id are all
    given (and valid) or none is."""
    from envs.checks import check_range

    flags = {"--coordinator": args.coordinator, "--num-processes": args.num_processes}
    flags["--process-id"] = args.process_id
    given = [flag for flag, value in flags.items() if value is not None]
    if not given:
        return
    if len(given) < len(flags):
        missing = ", ".join(flag for flag in flags if flag not in given)
        raise ValueError(
            f"multi-host runs take --coordinator, --num-processes and --process-id together: "
            f"{', '.join(given)} given without {missing}"
        )
    host, sep, port = args.coordinator.rpartition(":")
    if not (sep and host.strip() and port.isascii() and port.isdigit()):
        raise ValueError(
            f"--coordinator {args.coordinator!r}: expected HOST:PORT, e.g. 10.0.0.1:8476"
        )
    check_range("--coordinator port", int(port), 1, 65535, integer=True)
    check_range("--num-processes", args.num_processes, 1, MAX_PROCESSES, integer=True)
    check_range(
        "--process-id", args.process_id, 0, args.num_processes - 1, integer=True,
        rule="below --num-processes",
    )  # fmt: skip


def build_spec(args: argparse.Namespace) -> Spec:
    """Validate the arguments (no compiling, nothing written); ValueError on bad input."""
    return complete_spec(args, check_arguments(args))


def check_arguments(args: argparse.Namespace) -> dict:
    """The checks of `build_spec` that need no JAX backend (all but the policies' weights and
    the device count: `complete_spec`), multi-host flags included; returns what they found.

    Nothing here starts a backend, so a multi-host run checks these before it joins its
    coordinator (``jax.distributed.initialize`` must come before any backend).
    """
    from dpadapt_jax import methods as me
    from envs import GRIPPERS, ROBOTS, TASKS, get_gripper
    from envs.checks import check_range
    from envs.grippers import grid_decimals, grid_gripper
    from envs.scene import PAD_CONTACTS, check_pairing

    if args.config not in CONFIGS:
        raise ValueError(f"unknown --config {args.config!r}; known: {', '.join(CONFIGS)}")
    given = {k: getattr(args, k) for k in DEFAULTS}
    preset = {**DEFAULTS, **CONFIGS[args.config]}
    if given["grid"] is not None and given["grippers"] is None:
        preset["grippers"] = None  # a grid alone replaces the default grippers
    v = {k: given[k] if given[k] is not None else preset[k] for k in DEFAULTS}

    if v["task"] not in TASKS:
        raise ValueError(f"unknown --task {v['task']!r}; known: {', '.join(TASKS)}")
    if v["robot"] not in ROBOTS:
        raise ValueError(f"unknown --robot {v['robot']!r}; known: {', '.join(ROBOTS)}")
    from envs.tasks import config_fields, task_class

    fields = config_fields(v["task"])
    objects = task_class(v["task"]).objects
    obj = v["object"] or objects[0]
    if obj not in objects:
        raise ValueError(f"--object {obj!r} is not one of {v['task']}'s: {', '.join(objects)}")
    if v["platform_h"] is not None and "platform_h" not in fields:
        raise ValueError(f"--platform-h: {v['task']} has no platform (no platform_h option)")
    if v["start_pose"] is not None:
        known = task_class(v["task"]).start_poses
        if "start_pose" not in fields:
            raise ValueError(f"--start-pose: {v['task']} has no start_pose option")
        if v["start_pose"] not in known:
            raise ValueError(
                f"--start-pose {v['start_pose']!r} is unknown; known: {', '.join(known)}"
            )

    check_backend_flag(args.backend)
    if v["pad_contact"] is not None and v["pad_contact"] not in PAD_CONTACTS:
        raise ValueError(
            f"--pad-contact {v['pad_contact']!r} is unknown; known: {', '.join(PAD_CONTACTS)}"
        )

    grippers, given_as = [], {}  # gripper name -> how the arguments gave it
    for name in _split(v["grippers"] or ""):
        if name not in GRIPPERS:
            raise ValueError(
                f"unknown gripper {name!r} in --grippers; known: {', '.join(GRIPPERS)}"
            )
        if name in given_as:
            raise ValueError(f"--grippers names {name} twice")
        grippers.append(get_gripper(name))
        given_as[name] = f"--grippers {name}"
    points = parse_grid(v["grid"]) if v["grid"] else []
    # each field's names as precise as its values need (1-mm grids: 3 decimals, as ever)
    decimals = {k: grid_decimals([p[k] for p in points]) for k in (points[0] if points else ())}
    for values in points:
        g = grid_gripper(decimals=decimals, **values)
        source = "--grid " + ",".join(f"{k}={x!r}" for k, x in values.items())
        if g.name in given_as:  # parse_grid refuses equal points; a safety net
            raise ValueError(f"{given_as[g.name]} and {source} are both gripper {g.name}")
        grippers.append(g)
        given_as[g.name] = source
    if not grippers:
        raise ValueError("no grippers: give --grippers and/or --grid")
    for g in grippers:
        check_pairing(ROBOTS[v["robot"]], g)

    if v["methods"] == "all":
        methods = _all_methods(args, v["task"])
    else:
        methods = _split(v["methods"] or "")
    if not methods:
        raise ValueError("--methods is empty")
    for m in methods:
        me.get_method(m)  # unknown names list the known ones
    if len(set(methods)) != len(methods):
        raise ValueError(f"--methods names a method twice: {methods}")
    for name, low, high in (("episodes", 1, MAX_EPISODES), ("batch", 1, MAX_BATCH)):
        if v[name] is not None:
            check_range(f"--{name}", v[name], low, high, integer=True)
    if args.programs not in PROGRAMS:
        raise ValueError(f"--programs {args.programs!r} is unknown; known: {', '.join(PROGRAMS)}")
    check_range("--seed", v["seed"], 0, MAX_SEED, integer=True)
    if v["max_steps"] is not None:
        check_range("--max-steps", v["max_steps"], 1, 10_000, integer=True)

    from envs.tasks import make_config
    from envs.tasks.layout import ObsLayout

    overrides = task_options(v["task"], obj, **{name: v[name] for name in OPTION_FIELDS})
    extra = parse_task_options("--option", args.option, flagged=(*OPTION_FIELDS, "object"))
    make_config(v["task"], **overrides, **extra)  # validates platform_h and the rest
    obs_dim = ObsLayout.for_task(task_class(v["task"]).has_cup).obs_dim

    policy_kwargs = parse_policy_args("--policy-arg", args.policy_arg)
    if args.policy_arg and not args.policy:
        raise ValueError("--policy-arg is given without --policy")
    if args.policy:
        if args.checkpoint:
            raise ValueError(
                "--policy and --checkpoint both name the policy of the state diffusion rows: "
                "give one"
            )
        find_factory("--policy", args.policy)  # imports it; the factory runs in complete_spec
        if "diffusion" not in {me.get_method(m).policy for m in methods}:
            raise ValueError(
                f"--policy runs the rows {', '.join(me.DIFFUSION_METHODS)}: --methods names none"
            )
    checkpoints = []
    for policy in dict.fromkeys(me.get_method(m).policy for m in methods):
        if policy == "oracle" or (policy == "diffusion" and args.policy):
            continue
        flag = me.POLICIES[policy].flag
        path = _checkpoint_path(args, v["task"], policy)
        if not path.exists():
            raise ValueError(f"{flag} {str(path)!r} does not exist")
        checkpoints.append((policy, path))
    out = Path(args.out)
    _check_writable(out)
    if args.devices is not None:  # the upper bound needs the backend: complete_spec
        check_range("--devices", args.devices, 1, None, integer=True)
    check_multihost(args)
    return {
        "values": v,
        "object": obj,
        "grippers": tuple(grippers),
        "methods": tuple(methods),
        "obs_dim": obs_dim,
        "checkpoints": tuple(checkpoints),
        "out": out,
        "policy_kwargs": policy_kwargs,
        "methods_all": v["methods"] == "all",
        "extra_options": tuple(sorted(extra.items())),
    }


def complete_spec(args: argparse.Namespace, found: dict) -> Spec:
    """The rest of `build_spec` after `check_arguments` (and a multi-host run's
    ``jax.distributed.initialize``): every policy's meta and weights, the devices, an existing
    output. ValueError on bad input; compiles nothing and writes nothing."""
    import jax

    from envs.checks import check_range

    v = found["values"]
    available = jax.device_count()
    devices = available if args.devices is None else args.devices
    if args.backend == "warp":  # MJX-Warp's calls are not partitioned across devices
        devices = 1 if args.devices is None else devices
        check_range("--devices (with --backend warp)", devices, 1, 1, integer=True)
    check_range("--devices", devices, 1, available, integer=True)
    loaded = tuple(
        (policy, _check_policy(path, v["task"], policy, found["obs_dim"]))
        for policy, path in found["checkpoints"]
    )
    methods, external = found["methods"], ""
    if args.policy:
        kwargs = found["policy_kwargs"]
        bundle = open_external("--policy", args.policy, kwargs, v["task"], found["obs_dim"])
        loaded = (("diffusion", (bundle.policy, bundle.params, bundle.normalizer)), *loaded)
        external = policy_label(args.policy, kwargs, bundle)
        methods = _rows_for_level(methods, bundle.policy, found["methods_all"], args.policy)
    batch = v["batch"]
    on_cpu = jax.default_backend() == "cpu"
    if batch is None:
        batch = DEFAULT_BATCH["cpu" if on_cpu else "gpu"]
    elif on_cpu and batch > MAX_CPU_BATCH:
        raise ValueError(
            f"--batch={batch}: on CPU allowed 1 to {MAX_CPU_BATCH}; larger batches of MJX's "
            "factorizations can hang jaxlib's CPU thread pool (README, performance notes)"
        )
    obj, grippers, checkpoints, out = (
        found[k] for k in ("object", "grippers", "checkpoints", "out")
    )
    spec = Spec(
        task=v["task"],
        robot=v["robot"],
        object=obj,
        platform_h=v["platform_h"],
        start_pose=v["start_pose"],
        pad_contact=v["pad_contact"],
        grippers=tuple(grippers),
        methods=tuple(methods),
        episodes=v["episodes"],
        seed=v["seed"],
        max_steps=v["max_steps"],
        batch=batch,
        checkpoints=tuple(checkpoints),
        out=out,
        devices=devices,
        programs=args.programs,
        loaded=loaded,
        external=external,
        extra_options=found["extra_options"],
        backend=args.backend,
    )
    _check_existing(spec)
    return spec


def _rows_for_level(methods: tuple, policy, from_all: bool, target: str) -> tuple:
    """The rows a user's policy can run: a level-1 policy (an actor) has no denoising
    steps, so the rows that project or guide inside them are refused (``--methods all``
    drops them)."""
    from dpadapt_jax import methods as me

    if policy.level != "act":
        return methods
    inside = [
        m
        for m in methods
        if me.get_method(m).policy == "diffusion"
        and (me.get_method(m).projection in ("last", "all") or me.get_method(m).guidance != "none")
    ]
    if from_all:
        return tuple(m for m in methods if m not in inside)
    if inside:
        allowed = [
            m
            for m in me.DIFFUSION_METHODS
            if m not in inside
            and me.get_method(m).projection in ("none", "final")
            and me.get_method(m).guidance == "none"
        ]
        raise ValueError(
            f"--methods {','.join(inside)}: --policy {target!r} is a level-1 policy (an actor: "
            f"no denoising steps to project or guide in); its rows are {', '.join(allowed)}"
        )
    return methods


def _scene_platform(spec: Spec) -> float | None:
    """The platform height actually simulated (the task default where not given)."""
    if spec.platform_h is not None:
        return spec.platform_h
    from envs.tasks import default_config

    return getattr(default_config(spec.task), "platform_h", None)


def checkpoint_labels(spec: Spec) -> dict[str, str]:
    """The ``checkpoint`` column per trained policy: path@step of each, ``expert``."""
    from dpadapt_jax import checkpoint

    labels = {"oracle": "expert"}
    for policy, path in spec.checkpoints:
        labels[policy] = f"{path.as_posix()}@{checkpoint.latest_step(path)}"
    if spec.external:
        labels["diffusion"] = spec.external
    return labels


def cell_key(spec: Spec, cell: Cell) -> tuple[str, ...]:
    g = spec.grippers[cell.gripper]
    return (
        spec.task,
        spec.robot,
        spec.object,
        report.length(_scene_platform(spec)),
        g.name,
        report.length(g.tcp_offset),
        report.length(g.max_opening),
        cell.method,
    )


def _check_existing(spec: Spec) -> None:
    rows = report.read_rows(spec.out)  # ValueError for a foreign or corrupt CSV
    if not rows:
        return
    path = settings_path(spec.out)
    if path.exists():
        try:
            held = json.loads(path.read_text())["task_config"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(
                f"{path} is not a sweep settings file ({err}): use another --out"
            ) from err
        from envs.tasks import recorded_fields

        held_backend = json.loads(path.read_text()).get("backend", "jax")
        if held_backend != spec.backend:
            raise ValueError(
                f"--out {str(spec.out)!r} holds cells run with --backend {held_backend}, "
                f"not {spec.backend}: use another --out"
            )
        want = json.loads(json.dumps(spec.settings()["task_config"]))
        # A field added after the file was written held its default then for those cells.
        held = json.loads(json.dumps(recorded_fields(spec.task, held)))
        for field in sorted(set(held) | set(want)):
            if held.get(field) != want.get(field):
                raise ValueError(
                    f"--out {str(spec.out)!r} holds cells run with {field}="
                    f"{held.get(field)!r}, not {want.get(field)!r}: use another --out"
                )
    from dpadapt_jax import methods as me

    by_key = {report.row_key(r): r for r in rows}
    labels = checkpoint_labels(spec)
    for cell in cells_of(spec):
        row = by_key.get(cell_key(spec, cell))
        if row is None:
            continue
        want = {
            "episodes": str(spec.episodes),
            "seed": str(spec.seed),
            "checkpoint": labels[me.get_method(cell.method).policy],
        }
        for field, value in want.items():
            if row[field] != value:
                raise ValueError(
                    f"--out {str(spec.out)!r} already holds {cell.method} on "
                    f"{spec.grippers[cell.gripper].name} with {field}={row[field]!r}, "
                    f"not {value!r}: use another --out"
                )


def cells_of(spec: Spec) -> list[Cell]:
    """The sweep's cells, in table order (method-major, as the paper's rows)."""
    return [Cell(g, m) for m in spec.methods for g in range(len(spec.grippers))]


# --------------------------------------------------------------------------- running


def _device_name() -> str:
    import jax

    d = jax.devices()[0]
    return "cpu" if d.platform == "cpu" else d.device_kind


class _Runner:
    """The compiled programs of one sweep and how to run a batch of (cell, episode) pairs.

    With ``programs="one"`` the diffusion policy (all its methods), the BC policy and the
    oracle share one program (`dpadapt_jax.rollout.make_rollout`): a sweep compiles once.
    Policies that disagree on `rollout.MATCHED_FIELDS` (chunk shapes, DDIM steps) get a
    program each, the oracle joining the first. With ``"per-kind"`` each policy has its own
    program and the oracle one of its own, as in a sweep of the oracle alone.
    """

    def __init__(self, spec: Spec):
        import envs
        from dpadapt_jax import checkpoint, sharding
        from dpadapt_jax import rollout as ro

        self.spec = spec
        self.mesh = sharding.batch_mesh(spec.devices) if spec.devices > 1 else None
        self.env = envs.load(
            spec.task, spec.robot, list(spec.grippers), backend=spec.backend, **spec.options()
        )
        read = dict(spec.loaded)  # what validation read, else read now
        paths = dict(spec.checkpoints)
        loaded = {}  # policy -> (config or interface.Policy, params, normalizer)
        for policy in dict.fromkeys(self.kind(m) for m in spec.methods):
            if policy == "oracle":
                continue
            config, params, normalizer = read.get(policy) or checkpoint.load_policy(paths[policy])
            loaded[policy] = (config, sharding.replicate(params, self.mesh), normalizer)
        with_oracle = "oracle" in {self.kind(m) for m in spec.methods}
        configs = [config for config, _, _ in loaded.values()]
        matched = all(
            getattr(c, f) == getattr(configs[0], f) for c in configs for f in ro.MATCHED_FIELDS
        )
        one = spec.programs == "one" and matched and bool(loaded)  # no policy: no group
        members = [list(loaded)] if one else [[kind] for kind in loaded]
        self.groups = {}  # name -> (program, its policies' kinds, their params, DDIM steps)
        self.group_of = {}  # kind -> group name
        for i, kinds in enumerate(members):
            oracle = with_oracle and i == 0 and spec.programs == "one"
            name = "+".join(kinds + ["oracle"] * oracle)
            first = loaded[kinds[0]][0]
            program = ro.make_rollout(
                self.env,
                [(loaded[k][0], loaded[k][2]) for k in kinds],
                oracle=oracle,
                record=(),
            )
            params = tuple(loaded[k][1] for k in kinds)
            self.groups[name] = (program, kinds, params, first.num_inference_steps)
            for kind in kinds + ["oracle"] * oracle:
                self.group_of[kind] = name
        if with_oracle and "oracle" not in self.group_of:  # the expert's own program
            program = ro.make_rollout(self.env, [], oracle=True, record=())
            self.groups["oracle"] = (program, [], (), None)
            self.group_of["oracle"] = "oracle"

    def kind(self, method: str) -> str:
        """The trained policy that runs ``method`` (`methods.POLICIES`; "oracle")."""
        from dpadapt_jax import methods as me

        return me.get_method(method).policy

    def group(self, method: str) -> str:
        """The program (group name) that runs ``method``'s episodes."""
        return self.group_of[self.kind(method)]

    def _inputs(self, group: str, cells: list[Cell], episodes: list[int], batch: int):
        """(program, its arguments) for a batch of (cell, episode) pairs padded to ``batch``."""
        import numpy as np

        from dpadapt_jax import methods as me
        from dpadapt_jax import sharding
        from envs.unroll import episode_keys

        pad = batch - len(cells)
        cells = cells + [cells[0]] * pad
        episodes = episodes + [episodes[0]] * pad
        keys = np.asarray(episode_keys(self.spec.seed, 0, max(episodes) + 1))[episodes]
        configs = np.asarray([c.gripper for c in cells], np.int32)
        keys, configs = sharding.shard_batch((np.asarray(keys), configs), self.mesh)
        program, kinds, params, ddim_steps = self.groups[group]
        cell_kinds = [self.kind(c.method) for c in cells]
        # bc and the oracle get "no adaptation, no steps" (the oracle's chunks go unused)
        names = [c.method if me.get_method(c.method).kind == "diffusion" else "bc" for c in cells]
        if ddim_steps is None:  # the oracle's own program: no policy reads the switches
            switches = me.mixed_batch(names, 1, k_proj=0)
        else:
            k_proj = min(me.DEFAULT_K_PROJ, ddim_steps)  # a policy of fewer DDIM steps
            switches = me.mixed_batch(names, ddim_steps, k_proj=k_proj)
        switches = sharding.shard_batch(switches, self.mesh)
        sources = None
        if program.selecting:
            index = {k: i for i, k in enumerate(kinds)} | {"oracle": program.oracle_source}
            sources = np.asarray([index[k] for k in cell_kinds], np.int32)
            sources = sharding.shard_batch(sources, self.mesh)
        return program, (params, keys, configs, switches, sources)

    def run(self, group: str, cells: list[Cell], episodes: list[int], batch: int):
        """Outcomes [n] and QP violations [n] (nan: no QP) of the (cell, episode) pairs."""
        import numpy as np

        from dpadapt_jax import sharding

        n = len(cells)
        program, args = self._inputs(group, cells, episodes, batch)
        out = program(*args)
        outcome, projections, violation = sharding.gather(
            (out.outcome, out.stats.num_projections, out.stats.qp_max_violation)
        )
        outcome, projected = outcome[:n], projections[:n] > 0
        violation = np.where(projected, violation[:n], np.nan)
        return outcome, violation


def _row(
    spec: Spec, cell: Cell, outcomes, violations, wall_s: float, meta: dict, checkpoint: str
) -> dict:
    import numpy as np

    from envs.tasks import outcomes as oc

    counts = {name: int(np.sum(outcomes == i)) for i, name in enumerate(oc.OUTCOMES)}
    n = len(outcomes)
    low, high = report.wilson(counts["success"], n)
    key = dict(zip(report.KEY_FIELDS, cell_key(spec, cell), strict=True))
    finite = violations[np.isfinite(violations)]
    row = {
        **key,
        "episodes": n,
        "successes": counts["success"],
        "success_rate": f"{counts['success'] / n:.4f}",
        "ci_low": f"{low:.4f}",
        "ci_high": f"{high:.4f}",
        **{f: counts[f] for f in report.OUTCOME_FIELDS},
        "qp_max_violation": f"{float(finite.max()):.3e}" if finite.size else "",
        "seed": spec.seed,
        "checkpoint": checkpoint,
        **meta,
        "wall_s": f"{wall_s:.2f}",
    }
    return {f: str(row[f]) for f in report.FIELDS}


def batch_size(total: int, limit: int, devices: int = 1) -> int:
    """Episodes per call for a program that runs ``total`` episodes in calls of <= ``limit``.

    A function of the whole sweep, not of what is left: a resumed run compiles the same
    shapes and computes the same numbers. The calls split ``total`` evenly (4200 episodes
    at limit 4096 run as 2 x 2100, not 4096 + 104 padded to 4096), rounded up to a multiple
    of ``devices`` (the padding is masked out).
    """
    calls = math.ceil(total / limit)
    return math.ceil(math.ceil(total / calls) / devices) * devices


def _tree_dirty() -> bool:
    """Whether tracked files differ from the commit (the sha alone would not say so).

    False where ``$DPADAPT_GIT_SHA`` names the commit: the caller vouches for the tree.
    """
    import os
    import subprocess

    if os.environ.get("DPADAPT_GIT_SHA"):
        return False

    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return bool(out.stdout.strip())


def run_sweep(spec: Spec, log=print) -> list[dict]:
    """Run the unfinished cells of ``spec`` (writing after every batch); returns all rows."""
    import jax
    import numpy as np

    rows = report.read_rows(spec.out)
    done = {report.row_key(r) for r in rows}
    all_cells = cells_of(spec)
    todo = [c for c in all_cells if cell_key(spec, c) not in done]
    order = {cell_key(spec, c): i for i, c in enumerate(all_cells)}

    def ordered(rs):  # the spec's cells in table order, then any other rows of the file
        return sorted(rs, key=lambda r: order.get(report.row_key(r), len(order)))

    if not todo:
        log(f"all {len(all_cells)} cells are in {spec.out}")
        return ordered(rows)
    sha = git_sha()
    meta = {
        "git_sha": (sha[:12] + ("-dirty" if _tree_dirty() else "")) if sha else "unknown",
        "jax_version": jax.__version__,
        "device": _device_name(),
    }
    labels = checkpoint_labels(spec)
    write_json(settings_path(spec.out), spec.settings(), indent=1)
    t_build = time.perf_counter()
    runner = _Runner(spec)
    log(
        f"{len(todo)} of {len(all_cells)} cells to run, {spec.episodes} episodes each, on "
        f"{meta['device']} ({time.perf_counter() - t_build:.1f} s to build the scene)"
    )
    for group in runner.groups:
        group_cells = [c for c in all_cells if runner.group(c.method) == group]
        pairs = [
            (c, e) for c in todo if runner.group(c.method) == group for e in range(spec.episodes)
        ]
        if not pairs:
            continue
        batch = batch_size(len(group_cells) * spec.episodes, spec.batch, spec.devices)
        outcomes: dict[Cell, list] = {}
        violations: dict[Cell, list] = {}
        walls: dict[Cell, float] = {}
        for start in range(0, len(pairs), batch):
            chunk = pairs[start : start + batch]
            t0 = time.perf_counter()
            out, viol = runner.run(group, [c for c, _ in chunk], [e for _, e in chunk], batch)
            wall = time.perf_counter() - t0
            for i, (c, _) in enumerate(chunk):
                outcomes.setdefault(c, []).append(out[i])
                violations.setdefault(c, []).append(viol[i])
                walls[c] = walls.get(c, 0.0) + wall / batch
            finished = [c for c in outcomes if len(outcomes[c]) == spec.episodes]
            for c in finished:
                rows.append(
                    _row(
                        spec,
                        c,
                        np.array(outcomes.pop(c)),
                        np.array(violations.pop(c)),
                        walls.pop(c),
                        meta,
                        labels[runner.kind(c.method)],
                    )
                )
            if finished:
                report.write_all(spec.out, ordered(rows))
            log(
                f"{group}: episodes {start + len(chunk)}/{len(pairs)} in {wall:.1f} s "
                f"(batch {batch}); {len(rows)} cells written to {spec.out}"
            )
    return ordered(rows)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        found = check_arguments(args)  # before a multi-host run waits for its coordinator
        from dpadapt_jax import sharding

        sharding.initialize(args.coordinator, args.num_processes, args.process_id)
        spec = complete_spec(args, found)
    except ValueError as err:
        fail(f"benchmarks.sweep: error: {err}")
    log = (lambda *a, **k: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    t0 = time.perf_counter()
    try:
        rows = run_sweep(spec, log)
    except KeyboardInterrupt:
        done = len(report.read_rows(spec.out))
        print(
            f"benchmarks.sweep: interrupted; {done} finished cells are in {spec.out}; "
            "rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    print(
        report.markdown(
            [r for r in rows if r["task"] == spec.task], report.changed_options(spec.out)
        )
    )
    md, png = report.side_paths(spec.out)
    print(f"wrote {spec.out}, {md}, {png} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
