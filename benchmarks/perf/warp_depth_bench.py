"""The JAX ray caster against MuJoCo Warp's renderer: depth frames per second on one device.

    python -m benchmarks.perf.warp_depth_bench --batch 1024,4096 --camera scene --repeats 3 \
        [--task pick_place] [--robot franka] [--gripper G0] [--spread 0.2] [--seed 0] \
        --out results/perf/warp_depth_H200.json

For each batch size B the scene's keyframe is perturbed into B slightly different states
(``--spread`` rad of uniform noise on every arm joint, the fingers closed by up to half;
state 0 is the keyframe), and their kinematics are computed beforehand, once per renderer:
`mjx.kinematics` on JAX data for the JAX ray caster, `envs.warp_depth.warp_states` for Warp.
Then, per camera of ``--camera`` (comma list), each renderer alone is one jitted program over
the batch: (a) `envs.cameras.render_depth` under ``vmap``, (b)
`envs.warp_depth.WarpDepthCamera.render_batch` (BVH refit and render). The record holds, per
camera, batch and renderer, the XLA compile time, the first call (Warp builds its kernels
there), the steady median and minimum of ``--repeats`` calls and the frames per second; for
Warp also the render context's creation; and between the two the depth difference on those
states (max, median, 99th and 99.9th percentiles, and the fraction of pixels off by more than
1 mm, the tolerance of ``tests/test_warp_depth.py``). The JSON is rewritten atomically after
each camera and batch (``complete`` false until the last). A failing Warp part is recorded as
an error, the run goes on, and the exit code is 1.

Bad input, or warp-lang missing, exits with code 2 and one line before anything compiles.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

from benchmarks.common import (
    MAX_SEED,
    OneLineParser,
    check_output_file,
    check_scene,
    fail,
    git_sha,
)

PROG = "benchmarks.perf.warp_depth_bench"
TOL_M = 1e-3  # the comparison's tolerance (tests/test_warp_depth.py)
MAX_BATCH = 1 << 16
MAX_SPREAD = 1.0  # rad


def _parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--batch", default="1024,4096", help="comma list of batch sizes")
    p.add_argument("--camera", default="scene", help="comma list of cameras (scene, hand)")
    p.add_argument("--repeats", type=int, default=3, help="steady calls timed")
    p.add_argument("--task", default="pick_place")
    p.add_argument("--robot", default="franka")
    p.add_argument("--gripper", default="G0")
    p.add_argument("--spread", type=float, default=0.2, help="rad of joint noise")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="JSON path")
    return p


def _int_list(flag: str, text: str, high: int) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1 or max(values) > high:
        raise ValueError(f"{flag}={text!r}: allowed a comma list of integers in [1, {high}]")
    return sorted(set(values))


def validate(args) -> dict:
    """The checked arguments (ValueError naming the flag); creates and compiles nothing."""
    from envs.cameras import DEFAULT_CAMERAS
    from envs.checks import check_range

    batches = _int_list("--batch", args.batch, MAX_BATCH)
    known = {c.name: c for c in DEFAULT_CAMERAS}
    names = [c.strip() for c in args.camera.split(",") if c.strip()]
    if not names:
        raise ValueError("--camera is empty")
    for name in names:
        if name not in known:
            raise ValueError(f"--camera {name!r} is unknown: allowed {', '.join(known)}")
    check_range("--repeats", args.repeats, 1, 100, integer=True)
    check_scene(args.task, args.robot, args.gripper)
    check_range("--spread", args.spread, 0.0, MAX_SPREAD)
    check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
    out = Path(args.out)
    if out.suffix != ".json":
        raise ValueError(f"--out {args.out!r}: expected a path ending in .json")
    check_output_file("--out", out)
    return {"batches": batches, "cameras": [known[n] for n in dict.fromkeys(names)], "out": out}


def _say(line: str) -> None:
    print(f"[warp_depth_bench {time.strftime('%H:%M:%S')}] {line}", flush=True)


def joint_states(mj_model, n: int, spread: float, seed: int):
    """(qpos [n, nq] (numpy), the keyframe's C data after `mj_forward`): row 0 the
    keyframe, then arm joints + U(-spread, spread) and the fingers' opening times U(0.5, 1)."""
    import mujoco
    import numpy as np

    from envs.scene import scene_ids

    d = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, d, 0)
    mujoco.mj_forward(mj_model, d)
    ids = scene_ids(mj_model)
    rng = np.random.default_rng(seed)
    qpos = np.tile(d.qpos, (n, 1))
    qpos[1:, ids.arm_qpos] += rng.uniform(-spread, spread, (n - 1, len(ids.arm_qpos)))
    qpos[1:, ids.finger_qpos] *= rng.uniform(0.5, 1.0, (n - 1, 1))
    return qpos, d


def _timed(name: str, fn, args, repeats: int) -> tuple[dict, object]:
    """Compile (timed), first call and ``repeats`` steady calls of ``jax.jit(fn)(*args)``."""
    import jax

    from benchmarks.perf.timing import compile_timed, time_compiled

    _say(f"{name}: compiling")
    compiled, compile_s = compile_timed(jax.jit(fn), args)
    _say(f"{name}: compiled in {compile_s:.1f} s")
    timing, out = time_compiled(compiled, args, repeats, lambda line: _say(f"{name}: {line}"))
    return {"compile_s": compile_s, **timing}, out


def depth_difference(a, b) -> dict:
    """|a - b| over all pixels (m): max, median, 99th / 99.9th percentiles, fraction > 1 mm."""
    import numpy as np

    err = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).ravel()
    return {
        "max_m": float(err.max()),
        "median_m": float(np.median(err)),
        "p99_m": float(np.percentile(err, 99)),
        "p999_m": float(np.percentile(err, 99.9)),
        "fraction_over_1mm": float((err > TOL_M).mean()),
    }


def run_case(mj_model, spec, qpos, template, repeats: int) -> dict:
    """One camera at one batch size: both renderers timed on the same states, compared."""
    import jax
    from mujoco import mjx

    from envs import warp_depth
    from envs.cameras import render_depth

    batch = len(qpos)
    where = f"{spec.name} {spec.width}x{spec.height} batch {batch}"
    row = {"camera": spec.name, "width": spec.width, "height": spec.height, "batch": batch}

    _say(f"{where}: JAX ray caster, kinematics of the states")
    mj = mjx.put_model(mj_model)
    states = jax.jit(jax.vmap(lambda q: mjx.kinematics(mj, template.replace(qpos=q))))(qpos)
    timing, jax_depth = _timed(
        f"{where} jax", jax.vmap(lambda d: render_depth(spec, mj, d)), (states,), repeats
    )
    row["jax"] = {**timing, "frames_per_s": batch / timing["steady_median_s"]}
    _say(f"{where} jax: {row['jax']['frames_per_s']:.0f} frames/s")
    del states

    _say(f"{where}: Warp renderer, render context and kinematics of the states")
    try:
        t0 = time.perf_counter()
        cam = warp_depth.WarpDepthCamera(mj_model, spec, batch)
        context_s = time.perf_counter() - t0
        mw = mjx.put_model(mj_model, impl="warp")
        states = jax.jit(lambda q: warp_depth.warp_states(mj_model, mw, template, q))(qpos)
        timing, warp_depth_out = _timed(
            f"{where} warp", lambda d: cam.render_batch(mw, d)[0], (states,), repeats
        )
    except Exception as err:  # recorded: the JAX part's numbers stay useful
        row["warp"] = {"error": f"{type(err).__name__}: {err}"}
        _say(f"{where} warp failed: {row['warp']['error']}")
        return row
    row["warp"] = {
        "context_s": context_s,
        **timing,
        "frames_per_s": batch / timing["steady_median_s"],
    }
    row["warp_over_jax"] = row["warp"]["frames_per_s"] / row["jax"]["frames_per_s"]
    row["depth_difference"] = depth_difference(warp_depth_out, jax_depth)
    _say(
        f"{where} warp: {row['warp']['frames_per_s']:.0f} frames/s "
        f"({row['warp_over_jax']:.2f}x JAX); max |diff| {row['depth_difference']['max_m']:.3g}"
        f" m, {row['depth_difference']['fraction_over_1mm']:.2%} of pixels over 1 mm"
    )
    return row


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        plan = validate(args)
    except ValueError as err:
        fail(f"{PROG}: error: {err}")
    from envs import physics

    try:
        physics.require_warp()
    except RuntimeError as err:
        fail(f"{PROG}: error: {err}")

    from importlib.metadata import version

    import jax
    import mujoco
    import warp
    from mujoco import mjx

    from dpadapt_jax.files import write_json
    from envs.scene import make_model

    device = jax.devices()[0]
    record = {
        "benchmark": "warp_depth",
        "task": args.task,
        "robot": args.robot,
        "gripper": args.gripper,
        "spread_rad": args.spread,
        "seed": args.seed,
        "repeats": args.repeats,
        "batches": plan["batches"],
        "cameras": [c.name for c in plan["cameras"]],
        "tolerance_m": TOL_M,
        "rows": [],
        "complete": False,
        "device": f"{device.platform}:{device.device_kind}",
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax_version": jax.__version__,
        "jaxlib_version": version("jaxlib"),
        "mujoco_version": mujoco.__version__,
        "mujoco_mjx_version": version("mujoco-mjx"),
        "warp_version": warp.__version__,
        "python": platform.python_version(),
        "git_sha": git_sha(),
    }
    mj_model = make_model(args.robot, args.gripper, args.task)
    qpos_all, home = joint_states(mj_model, max(plan["batches"]), args.spread, args.seed)
    template = mjx.put_data(mj_model, home)  # JAX implementation: the states' other fields
    failed = False
    for spec in plan["cameras"]:
        for batch in plan["batches"]:
            row = run_case(mj_model, spec, qpos_all[:batch], template, args.repeats)
            failed = failed or "error" in row["warp"]
            record["rows"].append(row)
            record["time_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            write_json(plan["out"], record, indent=1)
    record["complete"] = True
    write_json(plan["out"], record, indent=1)
    print(f"wrote {plan['out']}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
