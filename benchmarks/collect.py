"""Collect scripted-expert demonstrations into a dataset directory.

    python -m benchmarks.collect --task T --robot R --gripper G --episodes N --out DIR \
        [--seed S] [--keep-failures] [--tail N] [--batch-size B] [--option KEY=VALUE ...] \
        [--no-progress] [--format npz|zarr] [--backend jax|warp]

Runs N expert episodes as batches of one compiled program, keeps the successful ones (all
with --keep-failures), each up to its deciding step or, with ``--tail N``, N steps past it
(the physics runs on and the expert holds its last pose: demonstrations of what follows
success, such as the retreat after a release; at most ``max_steps``), and writes
``dataset.npz`` + ``states.npz`` (the MuJoCo state of every step, from which rendered
observations are made) + ``meta.json`` with `dpadapt_jax.data.save_dataset`. ``--option`` overrides
a field of the task's config (e.g. ``--option object=banana``, ``--option
platform_h=0.22``). Every argument is checked before anything is compiled or written; a
problem prints one line to stderr and exits with code 2. The last lines printed are
``success_rate=<float> episodes=<n>`` and one ``<outcome>=<count>`` per outcome.
``--format zarr`` writes a Diffusion Policy zarr replay buffer instead (``--out NAME.zarr``:
``data/obs``, ``data/action``, ``data/qpos``, ``data/qvel``, ``meta/episode_ends``, the meta as
attributes; `dpadapt_jax.data.save_zarr`), which Diffusion Policy's code and
``benchmarks.train --data`` both read. ``--backend warp`` steps the physics with MJX-Warp
(`envs.physics`; the meta records the backend).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from benchmarks.common import (
    MAX_EPISODES,
    MAX_SEED,
    OneLineParser,
    check_backend_flag,
    check_output_dir,
    check_scene,
    parse_task_options,
)
from benchmarks.common import fail as _fail

EXIT_NO_DATA = 1
# Episodes per compiled batch: on CPU small batches keep the progress bar moving at no cost
# in throughput; on GPU throughput grows with the batch (docs/design.md section 11).
CPU_BATCH = 16
GPU_BATCH = 512


def _parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="benchmarks.collect", description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, help="pick_place, push or pour")
    parser.add_argument("--robot", required=True, help="franka or kuka")
    parser.add_argument("--gripper", required=True, help="catalogue id G0..G6")
    parser.add_argument("--episodes", type=int, required=True, help="expert episodes to run")
    parser.add_argument("--out", required=True, help="dataset directory (must not hold files)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep-failures", action="store_true", help="keep failed episodes too")
    parser.add_argument("--tail", type=int, default=0, help="steps kept past the deciding step")
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help=f"episodes per compiled batch (default {CPU_BATCH} on CPU, {GPU_BATCH} on GPU)",
    )
    parser.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="task config field"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--backend", default="jax", help="physics: jax (default) or warp (MJX-Warp, warp extra)"
    )
    parser.add_argument(
        "--format",
        default="npz",
        help="npz (a dataset directory; default) or zarr (a Diffusion Policy replay buffer, "
        "--out ending in .zarr; needs the zarr extra)",
    )
    return parser


FORMATS = ("npz", "zarr")


def validate(args: argparse.Namespace):
    """Checks every argument without compiling anything; returns the task config."""
    from envs.checks import check_range
    from envs.tasks import make_config

    check_scene(args.task, args.robot, args.gripper)
    check_backend_flag(args.backend)
    check_range("--episodes", args.episodes, 1, MAX_EPISODES, integer=True)
    check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
    if args.batch_size is not None:
        check_range("--batch-size", args.batch_size, 1, MAX_EPISODES, integer=True)
    config = make_config(args.task, **parse_task_options("--option", args.option))
    check_range("--tail", args.tail, 0, config.max_steps, integer=True)
    if args.format not in FORMATS:
        raise ValueError(f"--format {args.format!r} is unknown; known: {', '.join(FORMATS)}")
    if args.format == "zarr":
        out = Path(args.out)
        if out.suffix != ".zarr":
            raise ValueError(f"--out {args.out!r}: a zarr replay buffer's name ends in .zarr")
        if out.exists():
            raise ValueError(f"--out {args.out!r} exists: a zarr dataset is written once")
        check_output_dir("--out", out)
        try:
            import zarr  # noqa: F401
        except ImportError:
            raise ValueError(
                '--format zarr needs the zarr package: pip install -e ".[zarr]"'
            ) from None
    else:
        check_output_dir("--out", Path(args.out), empty=True)
    return config


def code_version() -> str:
    """The git commit of this checkout (``-dirty`` if it has changes), else "unknown"."""
    repo = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{sha}-dirty" if dirty else sha


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        config = validate(args)
    except ValueError as err:
        _fail(f"benchmarks.collect: error: {err}")

    import dataclasses

    import jax

    from dpadapt_jax.data import save_dataset, save_zarr
    from envs import GRIPPERS, load
    from envs.demonstrations import collect_demonstrations
    from envs.tasks.base import CONTROL_HZ
    from envs.tasks.outcomes import OUTCOMES

    version = code_version()  # of the code that runs, before anything can change the checkout
    env = load(
        args.task, robot=args.robot, gripper=args.gripper, config=config, backend=args.backend
    )
    device = jax.devices()[0].platform
    batch_size = args.batch_size or (CPU_BATCH if device == "cpu" else GPU_BATCH)
    result = collect_demonstrations(
        env,
        args.episodes,
        seed=args.seed,
        batch_size=batch_size,
        keep_failures=args.keep_failures,
        progress=not args.no_progress,
        tail=args.tail,
    )
    kept = int(result.kept.sum())
    if result.obs.shape[0] > 0:
        meta = {
            "task": args.task,
            "robot": args.robot,
            "gripper": args.gripper,
            "seed": args.seed,
            "control_hz": CONTROL_HZ,
            "code_version": version,
            "episodes_run": args.episodes,
            "episodes_kept": kept,
            "keep_failures": bool(args.keep_failures),
            "tail": args.tail,
            "success_rate": result.success_rate,
            "outcomes": result.counts,
            "kept_outcomes": [OUTCOMES[int(c)] for c in result.outcomes[result.kept]],
            "config": dataclasses.asdict(config),
            "gripper_spec": dataclasses.asdict(GRIPPERS[args.gripper]),
            "obs_layout": env.obs_layout.to_json(),
            "action_layout": {"translation": [0, 3], "rotation": [3, 6], "width": [6, 7]},
            "n_substeps": env.n_substeps,
            "max_steps": env.max_steps,
            "compile_s": round(result.compile_s, 2),
            "run_s": round(result.run_s, 2),
            "jax_version": jax.__version__,
            "device": device,
            "batch_size": batch_size,
            "backend": args.backend,
        }
        write = save_zarr if args.format == "zarr" else save_dataset
        write(
            args.out,
            result.obs,
            result.action,
            result.episode_ends,
            meta,
            qpos=result.qpos,
            qvel=result.qvel,
        )
        print(f"wrote {kept} episodes ({result.obs.shape[0]} steps) to {args.out}")
    print(f"success_rate={result.success_rate:.4f} episodes={args.episodes}")
    for name in OUTCOMES:
        print(f"{name}={result.counts[name]}")
    if result.obs.shape[0] == 0:
        _fail("benchmarks.collect: error: no episode to keep; nothing written", EXIT_NO_DATA)
    return 0


if __name__ == "__main__":
    sys.exit(main())
