"""The point-cloud loop against the state loop at one batch size, and depth frames per second.

    python -m benchmarks.perf.vision_throughput --task pick_place --state-checkpoint S \
        --vision-checkpoint V [--batch 4096] [--chunks 2] [--repeats 2] --out results/perf/X.json

Each policy runs alone in its own `dpadapt_jax.rollout.make_rollout` program (method
``dp_ap`` for the state policy, ``dp3_ap`` for the point-cloud one; the same episode keys on
G0) for ``--chunks`` decisions; the record holds the first call (compile included) and the
steady-state time of each, their episodes and control steps per second, and their ratio
(the issue's goal: the point-cloud loop at >= 50% of the state loop's episodes/s). Then the
vision policy's camera alone: depth images of ``--batch`` states rendered by one program
(`envs.cameras.render_depth`), frames per second, and the same with the cloud made from
them (back-projection, crop, sampling). The JSON is written after each part (atomically),
so a killed run keeps what it measured.
"""

from __future__ import annotations

import sys

from benchmarks.common import OneLineParser, check_output_file, check_scene, fail, open_policy


def _parser() -> OneLineParser:
    p = OneLineParser(prog="benchmarks.perf.vision_throughput", description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--robot", default="franka")
    p.add_argument("--state-checkpoint", required=True)
    p.add_argument("--vision-checkpoint", required=True)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--chunks", type=int, default=2, help="decisions per episode timed")
    p.add_argument("--repeats", type=int, default=2, help="steady-state calls timed")
    p.add_argument("--out", required=True, help="JSON record")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from pathlib import Path

    from envs.checks import check_range

    try:
        check_scene(args.task, args.robot, "G0")
        check_range("--batch", args.batch, 1, 1 << 20, integer=True)
        check_range("--chunks", args.chunks, 1, 100, integer=True)
        check_range("--repeats", args.repeats, 1, 100, integer=True)
        check_output_file("--out", Path(args.out))
        loaded = {
            flag: open_policy(flag, Path(path), args.task, vision=vision)[1]
            for flag, path, vision in (
                ("--state-checkpoint", args.state_checkpoint, False),
                ("--vision-checkpoint", args.vision_checkpoint, True),
            )
        }
    except ValueError as err:
        fail(f"benchmarks.perf.vision_throughput: error: {err}")

    import jax
    import jax.numpy as jnp

    import envs
    from benchmarks.perf.timing import time_compiled
    from dpadapt_jax import methods as me
    from dpadapt_jax import pointcloud as pc
    from dpadapt_jax import rollout as ro
    from dpadapt_jax.files import portable_path, write_json
    from envs.cameras import camera_pose, depth_to_points, render_depth

    device = jax.devices()[0]
    record = {
        "task": args.task,
        "robot": args.robot,
        "batch": args.batch,
        "chunks": args.chunks,
        "device": "cpu" if device.platform == "cpu" else device.device_kind,
        "jax_version": jax.__version__,
    }
    env = envs.load(args.task, robot=args.robot, gripper="G0")
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    configs = jnp.zeros((args.batch,), jnp.int32)
    vision_config = None
    for name, flag, path, method in (
        ("state", "--state-checkpoint", args.state_checkpoint, "dp_ap"),
        ("vision", "--vision-checkpoint", args.vision_checkpoint, "dp3_ap"),
    ):
        config, params, normalizer = loaded[flag]
        vision_config = config.vision or vision_config
        run = ro.make_rollout(env, [(config, normalizer)], n_chunks=args.chunks, record=())
        switches = me.mixed_batch([method] * args.batch, config.num_inference_steps)
        print(f"{name}: compiling, then {args.repeats} timed calls", flush=True)
        timing, _ = time_compiled(
            lambda p=params, r=run, s=switches: r((p,), keys, configs, s), (), args.repeats
        )
        steps = args.batch * args.chunks * config.n_action_steps
        timing["episodes_per_s"] = args.batch / timing["steady_median_s"]
        timing["steps_per_s"] = steps / timing["steady_median_s"]
        record[name] = {"checkpoint": portable_path(path), "method": method, **timing}
        print(f"{name}: {timing['steps_per_s']:.0f} control steps/s", flush=True)
        write_json(args.out, record, indent=1)
    record["vision_over_state"] = (
        record["vision"]["episodes_per_s"] / record["state"]["episodes_per_s"]
    )

    camera = vision_config.camera
    state = env.reset_batch(jax.random.split(jax.random.PRNGKey(1), args.batch), configs)
    m = env.model_at(0)

    def depth_only(data):
        return jax.vmap(lambda d: render_depth(camera, m, d))(data)

    def clouds(data, key):
        def one(d, k):
            pos, xmat = camera_pose(camera, m, d)
            points, valid = depth_to_points(camera, render_depth(camera, m, d), pos, xmat)
            return pc.process(vision_config.cloud, points, valid, k)

        return jax.vmap(one)(data, jax.random.split(key, args.batch))

    for name, fn, fargs in (
        ("depth", jax.jit(depth_only), (state.data,)),
        ("cloud", jax.jit(clouds), (state.data, jax.random.PRNGKey(2))),
    ):
        print(f"render {name}: compiling, then {args.repeats} timed calls", flush=True)
        timing, _ = time_compiled(fn, fargs, args.repeats)
        timing["frames_per_s"] = args.batch / timing["steady_median_s"]
        record[f"render_{name}"] = {
            "camera": f"{camera.name} {camera.width}x{camera.height}",
            "points": vision_config.cloud.n_points,
            **timing,
        }
        print(f"render {name}: {timing['frames_per_s']:.0f} frames/s", flush=True)
        write_json(args.out, record, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
