"""Farthest-point vs random sampling of depth-camera clouds: coverage and time per cloud.

    python -m benchmarks.perf.pointcloud_bench --out results/perf/pointcloud_cpu.json \
        [--height 84] [--width 84] [--n-points 512] [--batch 1 16] [--repeats 10] \
        [--scenes 8] [--seeds 4] [--methods fps random] [--seed 0] \
        [--box-lo X Y Z] [--box-hi X Y Z]

On a GPU at the planned size: ``--n-points 1024 --batch 1 16 256 4096``.

The clouds come from synthetic tabletop scenes (`tabletop_cloud`): a pinhole camera at the
far side of the table looks back at the robot and casts one ray per pixel against the table
top (a slab) and a few boxes lying on it, sizes and places drawn per scene; rays that miss
everything are invalid, as a depth camera's no-return pixels. Each cloud is cropped to the
`PointCloudSpec` box (``--box-lo`` / ``--box-hi``, default the spec's, which keeps the
table top) and sampled to ``--n-points``.

Coverage (metres), per scene and method: the mean, 95th percentile and maximum over the
cropped cloud's points of the distance to the nearest sampled point, and the number of samples
above the table top (on the boxes or the robot's base column); random sampling: averaged over
``--seeds`` keys. Time: the jitted, vmapped crop + sample for each batch size
(the scenes repeated to fill the batch), compile and steady state timed apart; per cloud is
the steady median over the batch.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from benchmarks.common import OneLineParser, git_sha
from benchmarks.perf.timing import compile_timed, time_compiled
from dpadapt_jax.files import write_json

EYE = (1.25, 0.0, 0.6)  # camera opposite the robot (the robot base is at the origin)
TARGET = (0.45, 0.0, 0.0)
FOVY_DEG = 55.0
ABOVE = 0.005  # m: a point higher than this above the table top is on a box or the column


def _ray_boxes(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Distance along each ray [R] to the first of the boxes [K, 3] it enters (slab test);
    inf where it misses all of them."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs[:, None, :]  # [R, 1, 3]
        t0 = (lo[None] - origin) * inv
        t1 = (hi[None] - origin) * inv
    near = np.nanmax(np.minimum(t0, t1), axis=-1)  # [R, K]
    far = np.nanmin(np.maximum(t0, t1), axis=-1)
    hit = (near <= far) & (far > 0)
    t = np.where(hit, np.maximum(near, 0.0), np.inf)
    return t.min(axis=-1)


def tabletop_cloud(
    rng: np.random.Generator, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(points [H*W, 3], valid [H*W])`` of one synthetic scene, world frame, metres.

    The table top is the slab 1.6 x 1.2 m, top at z = 0; on it 3 to 6 boxes of 3 to 12 cm a
    side at random places, and a box of 12 x 12 x 40 cm at the robot's base. A pixel that
    sees none of them is invalid (its point is NaN, as a renderer may leave it)."""
    k = int(rng.integers(3, 7))
    size = rng.uniform(0.03, 0.12, (k, 3))
    centre = np.column_stack(
        [rng.uniform(0.25, 0.75, k), rng.uniform(-0.3, 0.3, k), size[:, 2] / 2]
    )
    lo = np.vstack([[-0.35, -0.6, -0.05], [-0.06, -0.06, 0.0], centre - size / 2])
    hi = np.vstack([[1.25, 0.6, 0.0], [0.06, 0.06, 0.4], centre + size / 2])

    eye, target = np.asarray(EYE), np.asarray(TARGET)
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    f = 0.5 * height / np.tan(np.radians(FOVY_DEG) / 2)
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    dirs = (
        forward[None] * f
        + right[None] * (u.reshape(-1, 1) - width / 2)
        - up[None] * (v.reshape(-1, 1) - height / 2)
    )
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    t = _ray_boxes(eye, dirs, lo, hi)
    valid = np.isfinite(t)
    points = np.where(valid[:, None], eye + dirs * np.where(valid, t, 0.0)[:, None], np.nan)
    return points.astype(np.float32), valid


def coverage(points, valid, sampled, ok) -> dict:
    """Distances (metres) from each valid point to its nearest ok sampled point: mean, 95th
    percentile, max; and how many ok samples lie above the table top (z > 5 mm: the boxes and
    the robot's base column, what a manipulation policy looks at)."""
    import jax.numpy as jnp

    d = jnp.sum((points[:, None, :] - sampled[None, :, :]) ** 2, axis=-1)
    nearest = np.sqrt(np.asarray(jnp.min(jnp.where(ok[None, :], d, jnp.inf), axis=1)))
    nearest = nearest[np.asarray(valid)]
    return dict(
        mean_m=float(nearest.mean()),
        p95_m=float(np.percentile(nearest, 95)),
        max_m=float(nearest.max()),
        above_table=float(np.sum(np.asarray(ok) & (np.asarray(sampled)[:, 2] > ABOVE))),
    )


def _mean_rows(rows: list[dict]) -> dict:
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def run(args) -> dict:
    """Measures coverage and timing; returns the JSON-ready record."""
    from functools import partial
    from importlib.metadata import version

    import jax

    from dpadapt_jax import pointcloud as pc

    rng = np.random.default_rng(args.seed)
    scenes = [tabletop_cloud(rng, args.height, args.width) for _ in range(args.scenes)]
    points = np.stack([s[0] for s in scenes])
    valid = np.stack([s[1] for s in scenes])
    box = pc.PointCloudSpec(box_lo=args.box_lo, box_hi=args.box_hi)
    kept = np.asarray(
        jax.vmap(pc.crop, in_axes=(0, 0, None, None))(points, valid, box.box_lo, box.box_hi)
    )
    above = (kept & (np.nan_to_num(points)[..., 2] > ABOVE)).sum(1)
    print(
        f"{args.scenes} scenes {args.height}x{args.width}: {valid.sum(1).mean():.0f} valid "
        f"points, {kept.sum(1).mean():.0f} in the box, {above.mean():.0f} of them above the table",
        flush=True,
    )

    quality = {}
    key = jax.random.PRNGKey(args.seed)
    for method in args.methods:
        sample = jax.jit(partial(pc.sample_points, n=args.n_points, method=method))
        per_scene = []
        for i in range(args.scenes):
            seeds = range(args.seeds if method == "random" else 1)
            rows = []
            for s in seeds:
                _, sampled, ok = sample(points[i], kept[i], key=jax.random.fold_in(key, s))
                rows.append(coverage(np.nan_to_num(points[i]), kept[i], sampled, ok))
            per_scene.append(_mean_rows(rows))
        quality[method] = dict(
            _mean_rows(per_scene), worst_max_m=max(r["max_m"] for r in per_scene)
        )
        print(
            f"{method}: coverage mean {quality[method]['mean_m'] * 1e3:.1f} mm, p95 "
            f"{quality[method]['p95_m'] * 1e3:.1f} mm, max {quality[method]['max_m'] * 1e3:.1f}"
            f" mm; {quality[method]['above_table']:.0f} samples above the table",
            flush=True,
        )

    timing = []
    for method in args.methods:
        spec = pc.PointCloudSpec(args.n_points, method, box.box_lo, box.box_hi)
        fn = jax.vmap(partial(pc.process, spec))
        for batch in args.batch:
            reps = -(-batch // args.scenes)
            inputs = (
                jax.device_put(np.tile(points, (reps, 1, 1))[:batch]),
                jax.device_put(np.tile(valid, (reps, 1))[:batch]),
                jax.random.split(jax.random.fold_in(key, batch), batch),
            )
            compiled, compile_s = compile_timed(jax.jit(fn), inputs)
            t, _ = time_compiled(compiled, inputs, args.repeats)
            per_cloud = t["steady_median_s"] / batch
            timing.append(
                dict(
                    method=method,
                    batch=batch,
                    compile_s=compile_s,
                    **t,
                    per_cloud_ms=per_cloud * 1e3,
                    clouds_per_s=1.0 / per_cloud,
                )
            )
            print(
                f"{method} batch {batch}: {per_cloud * 1e3:.3f} ms a cloud "
                f"(compile {compile_s:.1f} s)",
                flush=True,
            )

    device = jax.devices()[0]
    return dict(
        benchmark="pointcloud_sampling",
        height=args.height,
        width=args.width,
        n_points=args.n_points,
        scenes=args.scenes,
        random_seeds=args.seeds,
        seed=args.seed,
        crop_box=dict(lo=box.box_lo, hi=box.box_hi),
        valid_points_mean=float(valid.sum(1).mean()),
        cropped_points_mean=float(kept.sum(1).mean()),
        cropped_above_table_mean=float(above.mean()),
        coverage=quality,
        timing=timing,
        device=f"{device.platform}:{device.device_kind}",
        device_count=jax.device_count(),
        cpu_count=os.cpu_count(),
        load_average_1min=os.getloadavg()[0],  # shared machines: other jobs slow the timings
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        jax_version=jax.__version__,
        jaxlib_version=version("jaxlib"),
        python=platform.python_version(),
        git_sha=git_sha(),
        time_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(
        prog="benchmarks.perf.pointcloud_bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", default="results/perf/pointcloud_cpu.json")
    parser.add_argument("--height", type=int, default=84)
    parser.add_argument("--width", type=int, default=84)
    parser.add_argument("--n-points", type=int, default=512)
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--methods", nargs="+", default=["fps", "random"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--box-lo", type=float, nargs=3, metavar=("X", "Y", "Z"))
    parser.add_argument("--box-hi", type=float, nargs=3, metavar=("X", "Y", "Z"))
    args = parser.parse_args(argv)
    from benchmarks.common import MAX_SEED
    from dpadapt_jax.pointcloud import MAX_POINTS, SAMPLERS, PointCloudSpec
    from envs.checks import check_range

    try:
        check_range("--height", args.height, 1, 4096, integer=True)
        check_range("--width", args.width, 1, 4096, integer=True)
        check_range("--n-points", args.n_points, 1, MAX_POINTS, integer=True)
        for value in args.batch:
            check_range("--batch", value, 1, 65536, integer=True)
        check_range("--repeats", args.repeats, 1, 10_000, integer=True)
        check_range("--scenes", args.scenes, 1, 1024, integer=True)
        check_range("--seeds", args.seeds, 1, 1024, integer=True)
        check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
        for method in args.methods:
            if method not in SAMPLERS:
                raise ValueError(f"--methods {method!r} is unknown: allowed {', '.join(SAMPLERS)}")
        default = PointCloudSpec()
        args.box_lo = tuple(args.box_lo or default.box_lo)
        args.box_hi = tuple(args.box_hi or default.box_hi)
        PointCloudSpec(box_lo=args.box_lo, box_hi=args.box_hi)
    except ValueError as err:
        parser.error(str(err).replace("box_", "--box-"))
    record = run(args)
    write_json(args.out, record)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
