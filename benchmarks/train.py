"""Train a diffusion (or BC) policy on a demonstration dataset, resuming if --out has checkpoints.

    python -m benchmarks.train --task pick_place --data DATA_DIR --out RUN_DIR \
        [--config tiny|small|default] [--policy diffusion|bc] [--steps N] [--seed S] \
        [--export POLICY_DIR] [--observation state|pointcloud] [--camera scene|hand] \
        [--camera-size WxH] [--points N] [--sampler fps|random] [--grasp-map GGCNN_DIR] \
        [--mask-arm]

Everything (arguments, dataset, configs, an existing run in --out, where --out and --export
can be written) is checked before anything is compiled or written; a problem prints one line
to stderr and exits with code 2. ``--out`` is a directory or can be created as one; ``--export``
must not exist and can be created.
``--steps`` sets the schedule length ``total_steps`` (warm-up capped at steps - 1).
``--export`` then writes the EMA weights, normalizer and configs alone (what
``python -m benchmarks.sweep --checkpoint`` reads; about a third of a full checkpoint).

``--observation pointcloud`` trains a point-cloud policy (DP3's encoder beside the network,
`dpadapt_jax.vision`): its clouds are rendered from the dataset's states (``states.npz``)
with the named camera (`envs.cameras`), at its own resolution unless ``--camera-size`` gives
one, down-sampled to ``--points`` (default 512) by ``--sampler``. A camera that sees none of
the workspace in the dataset's first step, or more points than pixels, is refused up front.
Such a policy is what ``python -m benchmarks.sweep --dp3-checkpoint`` reads. With
``--grasp-map DIR`` (a GG-CNN that ``benchmarks.train_ggcnn`` trained) each point also carries
the hand-eye grasp map G*prob (`dpadapt_jax.ggcnn`); the GG-CNN's weights become part of the
policy and stay frozen: what ``--ours-checkpoint`` reads. ``--mask-arm`` takes the arm's
links out of the clouds (``VisionConfig.mask_arm``): the policy sees the scene and the gripper.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.common import (
    MAX_SEED,
    OneLineParser,
    can_write_dir,
    check_output_dir,
    nearest_existing,
)
from benchmarks.common import fail as _fail
from dpadapt_jax import config as cfg
from dpadapt_jax.data import load_dataset
from envs.checks import check_range


def _parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="benchmarks.train", description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, help="task name; must match the dataset's")
    parser.add_argument(
        "--data",
        required=True,
        help="dataset directory (dataset.npz, meta.json) or a Diffusion Policy zarr replay "
        "buffer (NAME.zarr: data/obs, data/action, meta/episode_ends)",
    )
    parser.add_argument("--out", required=True, help="run directory: checkpoints/ and log.jsonl")
    presets, kinds = ", ".join(cfg.PRESET_NAMES), ", ".join(cfg.POLICY_KINDS)
    parser.add_argument("--config", default="default", help=f"preset: {presets}")
    parser.add_argument("--policy", default="diffusion", help=f"one of {kinds}")
    parser.add_argument("--steps", type=int, default=None, help="training steps (total_steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--export", default=None, help="also write an inference-only policy here")
    parser.add_argument("--batch-size", type=int, help="override the preset's batch size")
    parser.add_argument("--learning-rate", type=float, help="override the preset's peak lr")
    parser.add_argument("--checkpoint-every", type=int, help="override the checkpoint interval")
    parser.add_argument(
        "--tilt-noise-deg",
        type=float,
        help="std (deg, 0-5) of random noise on the observed tool tilt, one draw per sample "
        "(default 0: off; TrainConfig.tilt_noise_deg)",
    )
    parser.add_argument("--devices", type=int, default=1, help="split each batch over N devices")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--observation", default="state", help="state or pointcloud")
    parser.add_argument("--camera", default="scene", help="pointcloud: scene or hand")
    parser.add_argument("--camera-size", help="pointcloud: WxH pixels (default the camera's)")
    parser.add_argument("--points", type=int, default=512, help="pointcloud: points per cloud")
    parser.add_argument("--sampler", default="fps", help="pointcloud: fps or random")
    parser.add_argument(
        "--grasp-map",
        help="pointcloud: a GG-CNN directory (benchmarks.train_ggcnn --out): the points get "
        "the grasp map G*prob as a fourth channel",
    )
    parser.add_argument(
        "--mask-arm",
        action="store_true",
        help="pointcloud: leave the arm's links out of the clouds (the scene and the gripper stay)",
    )
    return parser


OBSERVATIONS = ("state", "pointcloud")
MAX_STEPS = 2**31 - 1  # the step counter is int32
MAX_BATCH_SIZE = 1 << 20


def _check_export(export: Path, out: Path) -> None:
    """ValueError unless --export does not exist, is not --out and can be created."""
    if export.exists():
        raise ValueError(f"--export {str(export)!r} already exists")
    if export.absolute() == out.absolute():
        raise ValueError(f"--export {str(export)!r} is --out: give the policy its own directory")
    parent = nearest_existing(export.parent)
    if not parent.is_dir() or not can_write_dir(parent):
        raise ValueError(
            f"--export {str(export)!r} cannot be created: {str(parent)!r} is not writable"
        )


def _vision(args: argparse.Namespace, dataset):
    """The `VisionConfig` of ``--observation pointcloud`` (None for state), checked against
    the dataset: states present, and the camera sees the workspace in its first step."""
    if args.observation not in OBSERVATIONS:
        raise ValueError(
            f"unknown --observation {args.observation!r}; known: {', '.join(OBSERVATIONS)}"
        )
    if args.observation == "state":
        if args.grasp_map is not None:
            raise ValueError("--grasp-map goes with --observation pointcloud")
        if args.mask_arm:
            raise ValueError("--mask-arm goes with --observation pointcloud")
        return None
    from dpadapt_jax import pointcloud as pc
    from dpadapt_jax import vision as vz
    from envs import cameras

    known = {c.name: c for c in cameras.DEFAULT_CAMERAS}
    if args.camera not in known:
        raise ValueError(f"unknown --camera {args.camera!r}; known: {', '.join(known)}")
    camera = known[args.camera]
    if args.camera_size is not None:
        width, sep, height = args.camera_size.partition("x")
        if not (sep and width.isdigit() and height.isdigit()):
            raise ValueError(f"--camera-size {args.camera_size!r} must look like WxH, e.g. 84x84")
        camera = camera.replace(width=int(width), height=int(height))
    check_range("--points", args.points, 1, camera.width * camera.height, integer=True)
    cloud = pc.PointCloudSpec(
        n_points=args.points, sampler=args.sampler, box_lo=vz.WORKSPACE_LO, box_hi=vz.WORKSPACE_HI
    )
    if not dataset.has_states:
        raise ValueError(
            f"--data {args.data!r} has no states.npz: a point-cloud policy renders its clouds "
            "from the states (collect it again with benchmarks.collect, which records them)"
        )
    vz.check_dataset_view(camera, dataset)
    grasp_map = None
    if args.grasp_map is not None:
        from dpadapt_jax import ggcnn

        grasp_map, weights, _ = ggcnn.load(args.grasp_map)
        args.grasp_weights = weights
    return vz.VisionConfig(camera=camera, cloud=cloud, grasp_map=grasp_map, mask_arm=args.mask_arm)


def _configs(args: argparse.Namespace, obs_dim: int, action_dim: int, vision=None):
    policy_config = cfg.policy_config(
        args.config, obs_dim=obs_dim, action_dim=action_dim, kind=args.policy, vision=vision
    )
    check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
    overrides = {"seed": args.seed}
    for field, low, high, integer in (  # each flag sets the TrainConfig field of its name
        ("batch_size", 1, MAX_BATCH_SIZE, True),
        ("learning_rate", 0.0, 1.0, False),
        ("checkpoint_every", 1, MAX_STEPS, True),
    ):
        value = getattr(args, field)
        if value is not None:
            flag = "--" + field.replace("_", "-")
            check_range(flag, value, low, high, integer=integer, low_open=not integer)
            overrides[field] = value
    if args.tilt_noise_deg is not None:
        check_range("--tilt-noise-deg", args.tilt_noise_deg, 0.0, 5.0)
        overrides["tilt_noise_deg"] = args.tilt_noise_deg
    if args.steps is not None:
        check_range("--steps", args.steps, 1, MAX_STEPS, integer=True)
        warmup = cfg.train_config(args.config).warmup_steps
        overrides.update(total_steps=args.steps, warmup_steps=min(warmup, args.steps - 1))
    return policy_config, cfg.train_config(args.config, **overrides)


def zarr_defaults(task: str) -> dict:
    """What a zarr replay buffer written elsewhere (no meta attributes) is taken to be: the
    base configuration's demonstrations of ``task`` (said on stderr when used)."""
    from envs.tasks.base import CONTROL_HZ

    return {
        "task": task,
        "robot": "franka",
        "gripper": "G0",
        "seed": 0,
        "control_hz": CONTROL_HZ,
        "code_version": "unknown (zarr replay buffer)",
    }


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.config not in cfg.PRESET_NAMES:
            raise ValueError(
                f"unknown --config {args.config!r}; known: {', '.join(cfg.PRESET_NAMES)}"
            )
        if args.policy not in cfg.POLICY_KINDS:
            raise ValueError(
                f"unknown --policy {args.policy!r}; known: {', '.join(cfg.POLICY_KINDS)}"
            )
        dataset = load_dataset(args.data, meta_defaults=zarr_defaults(args.task))
        if dataset.assumed:
            print(
                f"benchmarks.train: {args.data} has no {', '.join(dataset.assumed)}: taking "
                + ", ".join(f"{k}={dataset.meta[k]!r}" for k in dataset.assumed),
                file=sys.stderr,
            )
        if dataset.meta["task"] != args.task:
            raise ValueError(f"--task {args.task!r} but the dataset is of {dataset.meta['task']!r}")
        vision = _vision(args, dataset)
        policy_config, train_config = _configs(args, dataset.obs_dim, dataset.action_dim, vision)
        check_output_dir("--out", Path(args.out))
        if args.export is not None:
            _check_export(Path(args.export), Path(args.out))
        import jax  # the device count starts the backend; it compiles nothing

        check_range("--devices", args.devices, 1, jax.device_count(), integer=True)
    except ValueError as err:
        _fail(f"benchmarks.train: error: {err}")

    from dpadapt_jax.train import read_log, train  # jax and flax load only for valid input

    try:
        state = train(
            policy_config,
            train_config,
            args.data,
            args.out,
            progress=not args.no_progress,
            devices=args.devices,
            grasp=getattr(args, "grasp_weights", None),
            meta_defaults=zarr_defaults(args.task),
        )
    except ValueError as err:  # an existing run in --out that does not match or is damaged
        _fail(f"benchmarks.train: error: --out {args.out!r}: {err}")
    log = read_log(args.out)
    loss = f"{log[-1]['loss']:.4g}" if log else "n/a"
    print(f"trained {policy_config.kind} to step {int(state.step)}, loss {loss}, in {args.out}")
    if args.export is not None:
        from dpadapt_jax.checkpoint import export_policy

        step = export_policy(args.out, args.export)
        print(f"exported the EMA policy of step {step} to {args.export}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
