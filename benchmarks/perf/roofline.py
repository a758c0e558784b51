"""Work per episode from XLA's cost analysis: denoiser FLOPs and MJX physics bytes.

    python -m benchmarks.perf.roofline [--task pick_place] [--policy DIR] [--batch 256]
        [--pad-contact box|edge] [--rate-size N] --out results/perf/roofline.json

Compiles (on the default device) one batched denoiser call of the shipped policy and one
batched `mjx.step` of the task scene (Franka + G0; ``--pad-contact`` as in
`benchmarks.perf.throughput`), reads XLA's ``cost_analysis`` (flops,
bytes accessed) and scales it to one episode: ``ceil(max_steps / Ta)`` chunks x K DDIM
steps of the denoiser, and chunks x Ta x N_SUBSTEPS physics steps. Dividing by a card's
peak FLOP rate and memory bandwidth gives each part's floor (``results/perf/README.md``).
XLA counts the bytes of every operation's operands, so on a backend that fuses more (GPU)
fewer bytes move: the physics floor from these bytes is conservative.

It also measures the device's own rates (``--rate-size N``, default 8192 on an accelerator
and 1024 on CPU; 0 skips them): a float32 N x N matmul at the default matmul precision
(TF32 on recent NVIDIA cards) and at ``highest``, and an elementwise ``y = 2x + 1`` over
N x N x 16 floats (read plus write, i.e. the memory bandwidth a streaming kernel gets),
each the best of 5 timed calls after a compiling one. From them: each part's floor per
episode (``*_floor_s_per_episode``) and the physics steps/s the bytes allow.

XLA's cost analysis counts the body of a loop once, whatever its trip count, and MJX's
constraint solver is two nested loops: up to ``opt.iterations`` Newton steps (a
``while_loop``), each with a line search of ``opt.ls_iterations`` steps (a ``scan`` whose
body is a ``cond``; under ``vmap`` both branches run, so a batch always pays all of them).
So the physics is counted twice: as compiled (``physics_*_per_step``: each loop body once,
a lower bound) and with the solver's loops written out for counting only
(``physics_*_per_step_all_iterations``, `solver_loops_unrolled`: every Newton step and every
line-search step, the cost of a batch in which some episode never converges early, which
is the upper bound).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from pathlib import Path

from benchmarks.common import OneLineParser, check_output_file, shipped_policy
from benchmarks.perf.timing import time_compiled
from dpadapt_jax.files import write_json


def _cost(compiled) -> dict:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return {"flops": float(cost.get("flops", 0.0)), "bytes": float(cost.get("bytes accessed", 0.0))}


def measure_rates(size: int) -> dict:
    """The default device's matmul FLOP/s (default and highest precision) and bytes/s."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (size, size), jnp.float32)
    rates = {"rate_size": size}
    for name, precision in (("default", None), ("highest", jax.lax.Precision.HIGHEST)):
        fn = jax.jit(lambda x, y, p=precision: jnp.matmul(x, y, precision=p))
        timing, _ = time_compiled(fn, (a, b), 5)  # the first call compiles
        rates[f"matmul_flops_per_s_{name}"] = 2.0 * size**3 / timing["steady_min_s"]
    # The stream writes into its donated input, so no call pays for a fresh allocation (and
    # each call takes the last one's output: `time_compiled` would reuse a donated buffer).
    step = jax.jit(lambda v: 2.0 * v + 1.0, donate_argnums=0)
    x = step(jnp.ones((16 * size, size), jnp.float32))  # compile
    nbytes = 2.0 * x.size * x.dtype.itemsize
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        x = jax.block_until_ready(step(x))
        best = min(best, time.perf_counter() - t0)
    rates["memory_bytes_per_s"] = nbytes / best
    return rates


def floors(record: dict) -> dict:
    """Each part's time floor per episode from the measured rates."""
    bw, mm = record["memory_bytes_per_s"], record["matmul_flops_per_s_default"]
    return {
        "denoiser_floor_s_per_episode": record["denoiser_flops_per_episode"] / mm,
        "physics_floor_s_per_episode": record["physics_bytes_per_episode"] / bw,
        "physics_floor_steps_per_s": bw / record["physics_bytes_per_step"],
        "physics_floor_steps_per_s_all_iterations": bw
        / record["physics_bytes_per_step_all_iterations"],
    }


@contextlib.contextmanager
def solver_loops_unrolled(iterations: int):
    """Within this block MJX's constraint solver is traced with its loops written out, for
    counting only: the Newton ``while_loop`` as ``iterations`` masked steps (a step runs
    where the loop's condition still holds, else the state passes through) and the line
    search's ``scan`` of ``cond`` as its ``ls_iterations`` steps, each masked the same way.
    The arithmetic is that of the loops run to their limits, so the result equals
    `mjx.step` up to rounding, and XLA's cost analysis then counts every iteration.

    It swaps two names in ``mujoco.mjx._src.solver`` (``jax``, ``_while_loop_scan``) and
    restores them on exit; the pinned mujoco-mjx 3.17.0 has both. Not thread-safe."""
    import types

    import jax
    import jax.numpy as jnp
    from mujoco.mjx._src import solver

    if not (hasattr(solver, "_while_loop_scan") and getattr(solver, "jax", None) is jax):
        raise RuntimeError(
            "mujoco.mjx._src.solver has no _while_loop_scan / jax: this mujoco-mjx is not "
            "the 3.17.0 that solver_loops_unrolled was written for"
        )

    def select(keep_new, new, old):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(keep_new, a, b), new, old)

    def while_loop(cond, body, x):
        for _ in range(iterations):
            x = select(cond(x), body(x), x)
        return x

    def while_loop_scan(cond, body, x, max_iter):
        live = cond(x)
        for _ in range(max_iter):
            new = body(x)
            x, live = select(live, new, x), live & cond(new)
        return x

    lax = types.SimpleNamespace(**{k: getattr(jax.lax, k) for k in dir(jax.lax) if k[0] != "_"})
    lax.while_loop = while_loop
    proxy = types.SimpleNamespace(**{k: getattr(jax, k) for k in dir(jax) if k[0] != "_"})
    proxy.lax = lax
    saved = solver.jax, solver._while_loop_scan
    solver.jax, solver._while_loop_scan = proxy, while_loop_scan
    try:
        yield
    finally:
        solver.jax, solver._while_loop_scan = saved


def compiled_steps(mj, batch: int):
    """One batched `mjx.step` of ``mj`` from its first keyframe, compiled as is and with the
    solver's loops unrolled (`solver_loops_unrolled`): (as_is, unrolled, batched data)."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    data = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, data, 0)
    mujoco.mj_forward(mj, data)
    d0 = mjx.put_data(mj, data)
    ds = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch, *a.shape)), d0)
    m = mjx.put_model(mj)

    def compiled():
        return jax.jit(jax.vmap(lambda d: mjx.step(m, d))).lower(ds).compile()

    as_is = compiled()
    with solver_loops_unrolled(mj.opt.iterations):
        unrolled = compiled()
    return as_is, unrolled, ds


def physics_costs(mj, batch: int) -> tuple[dict, dict]:
    """XLA's per-env cost (flops, bytes) of one batched `mjx.step` of ``mj`` from its first
    keyframe: as compiled (loop bodies once; with the one env's ``data_bytes``) and with the
    solver's loops unrolled (every iteration)."""
    import jax

    as_is, unrolled, ds = compiled_steps(mj, batch)
    counted = {k: v / batch for k, v in _cost(as_is).items()}
    counted["data_bytes"] = int(
        sum(a[0].size * a.dtype.itemsize for a in jax.tree_util.tree_leaves(ds))
    )
    return counted, {k: v / batch for k, v in _cost(unrolled).items()}


def measure(task: str, policy: Path, batch: int, pad_contact: str = "box") -> dict:
    import jax
    import jax.numpy as jnp
    import mujoco

    from dpadapt_jax import checkpoint
    from dpadapt_jax.policy import make_model
    from envs.scene import SceneOptions, scene_mjcf
    from envs.tasks import default_config
    from envs.tasks.base import N_SUBSTEPS

    config, params, _ = checkpoint.load_policy(policy)
    model = make_model(config)
    x = jnp.zeros((batch, config.horizon, config.action_dim))
    t = jnp.zeros((batch,), jnp.int32)
    c = jnp.zeros((batch, config.obs_cond_dim))
    denoiser = _cost(jax.jit(model.apply).lower(params, x, t, c).compile())

    options = SceneOptions(pad_contact=pad_contact)
    mj = mujoco.MjModel.from_xml_string(scene_mjcf("franka", "G0", task, options))
    physics, unrolled = physics_costs(mj, batch)

    chunks = math.ceil(default_config(task).max_steps / config.n_action_steps)
    calls = chunks * config.num_inference_steps
    steps = chunks * config.n_action_steps * N_SUBSTEPS
    return {
        "task": task,
        "pad_contact": pad_contact,
        "policy": str(policy),
        "batch": batch,
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "denoiser_params": int(sum(v.size for v in jax.tree_util.tree_leaves(params))),
        "denoiser_flops_per_call": denoiser["flops"] / batch,
        "denoiser_bytes_per_call": denoiser["bytes"] / batch,
        "physics_flops_per_step": physics["flops"],
        "physics_bytes_per_step": physics["bytes"],
        "physics_flops_per_step_all_iterations": unrolled["flops"],
        "physics_bytes_per_step_all_iterations": unrolled["bytes"],
        "solver_iterations": int(mj.opt.iterations),
        "solver_ls_iterations": int(mj.opt.ls_iterations),
        "mjx_data_bytes": physics["data_bytes"],
        "chunks_per_episode": chunks,
        "denoiser_calls_per_episode": calls,
        "physics_steps_per_episode": steps,
        "denoiser_flops_per_episode": denoiser["flops"] / batch * calls,
        "physics_flops_per_episode": physics["flops"] * steps,
        "physics_bytes_per_episode": physics["bytes"] * steps,
        "physics_bytes_per_episode_all_iterations": unrolled["bytes"] * steps,
    }


def main(argv: list[str] | None = None) -> int:
    from envs import TASKS
    from envs.checks import check_range
    from envs.scene import PAD_CONTACTS

    p = OneLineParser(prog="benchmarks.perf.roofline", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pick_place", help=", ".join(TASKS))
    p.add_argument("--policy", default=None, help="default: the task's shipped one")
    p.add_argument("--batch", type=int, default=256, help="batch of the compiled calls")
    p.add_argument("--pad-contact", default="box", help=", ".join(PAD_CONTACTS))
    p.add_argument(
        "--rate-size", type=int, default=None, help="matmul side for the rates (0: skip them)"
    )
    p.add_argument("--out", required=True, help="JSON to write")
    args = p.parse_args(argv)
    if args.task not in TASKS:
        p.error(f"unknown --task {args.task!r}; known: {TASKS}")
    if args.pad_contact not in PAD_CONTACTS:
        p.error(f"unknown --pad-contact {args.pad_contact!r}; known: {', '.join(PAD_CONTACTS)}")
    try:
        check_range("--batch", args.batch, 1, 65_536, integer=True)
        if args.rate_size is not None:
            check_range("--rate-size", args.rate_size, 0, 32_768, integer=True)
    except ValueError as err:
        p.error(str(err))
    policy = Path(args.policy or shipped_policy(args.task))
    if not policy.is_dir():
        p.error(f"--policy {str(policy)!r} does not exist")
    out = Path(args.out)
    try:
        check_output_file("--out", out)
    except ValueError as err:
        p.error(str(err))
    record = measure(args.task, policy, args.batch, args.pad_contact)
    size = args.rate_size
    if size is None:
        import jax

        size = 1024 if jax.default_backend() == "cpu" else 8192
    if size:
        record.update(measure_rates(size))
        record.update(floors(record))
    write_json(out, record, indent=1)
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
