"""Give an existing dataset its MuJoCo states, after proving the collection reproduces it.

    python -m benchmarks.tools.attach_states --data results/datasets/pick_place_g0 \
        [--no-progress]

Datasets collected before ``states.npz`` existed hold observations and actions only, which
are enough for state policies but not for rendered observations (point clouds), which are
made from the MuJoCo state of every step when a policy trains. This reruns the collection
that ``meta.json`` records (task, robot, gripper, task config, seed, episodes, batch size,
tail, whether failures were kept) and requires the rerun's observations, actions and episode
ends to equal the stored ones exactly; only then does it write ``states.npz`` and its
sha256 into ``meta.json`` (`dpadapt_jax.data.attach_states`). ``dataset.npz`` is not
rewritten, so its fingerprint, which trained policies record, stays the same. A rerun that
differs changes nothing and exits with code 1, naming the first array that differs. Bad input
(no dataset, a ``meta.json`` that does not record its collection, a folder that cannot be
written) prints one line and exits with code 2 before anything is compiled or written.
"""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.common import MAX_EPISODES, MAX_SEED, OneLineParser, can_write_dir, fail

EXIT_DIFFERENT = 1


def _parser() -> OneLineParser:
    parser = OneLineParser(
        prog="benchmarks.tools.attach_states", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--data", required=True, help="dataset directory to complete")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def _recorded_run(meta: dict) -> dict:
    """The collection's arguments as ``meta.json`` records them."""
    keys = ("task", "robot", "gripper", "seed", "episodes_run", "batch_size", "config")
    missing = [k for k in keys if k not in meta]
    if missing:
        raise ValueError(f"meta.json lacks {missing}: it does not record its collection")
    from envs.checks import check_range

    for key, low, high in (
        ("seed", 0, MAX_SEED),
        ("episodes_run", 1, MAX_EPISODES),
        ("batch_size", 1, MAX_EPISODES),
        ("tail", 0, None),
    ):
        check_range(f"meta.json {key}", meta.get(key, 0), low, high, integer=True)
    return {
        "task": meta["task"],
        "robot": meta["robot"],
        "gripper": meta["gripper"],
        "seed": int(meta["seed"]),
        "episodes": int(meta["episodes_run"]),
        "batch_size": int(meta["batch_size"]),
        "tail": int(meta.get("tail", 0)),
        "keep_failures": bool(meta.get("keep_failures", False)),
        "config": dict(meta["config"]),
    }


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from dpadapt_jax.data import load_dataset

    try:
        dataset = load_dataset(args.data)
        run = _recorded_run(dict(dataset.meta))
        from envs.tasks import config_from_json

        config = config_from_json(run["task"], run["config"])
        if not can_write_dir(Path(args.data)):  # states.npz and meta.json are written there
            raise ValueError(f"--data {args.data!r} is not writable")
    except ValueError as err:
        fail(f"benchmarks.tools.attach_states: error: {err}")

    import numpy as np

    from dpadapt_jax.data import attach_states
    from envs import load
    from envs.demonstrations import collect_demonstrations

    env = load(run["task"], robot=run["robot"], gripper=run["gripper"], config=config)
    result = collect_demonstrations(
        env,
        run["episodes"],
        seed=run["seed"],
        batch_size=run["batch_size"],
        keep_failures=run["keep_failures"],
        progress=not args.no_progress,
        tail=run["tail"],
    )
    pairs = (
        ("episode_ends", result.episode_ends, dataset.episode_ends),
        ("obs", result.obs, dataset.obs),
        ("action", result.action, dataset.action),
    )
    for name, new, old in pairs:
        if new.shape != old.shape or not np.array_equal(new, old):
            detail = f"shape {new.shape} vs {old.shape}"
            if new.shape == old.shape:
                detail = f"max difference {float(np.max(np.abs(new - old))):.3g}"
            print(
                f"benchmarks.tools.attach_states: the rerun's {name} differs from the "
                f"dataset's ({detail}); nothing written",
                file=sys.stderr,
            )
            return EXIT_DIFFERENT
    attach_states(args.data, result.qpos, result.qvel)
    print(f"wrote states of {result.obs.shape[0]} steps to {args.data}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
