"""Work per episode from XLA's cost analysis: denoiser FLOPs and MJX physics bytes.

    python -m benchmarks.roofline [--task pick_place] [--policy DIR] [--batch 256]
        --out results/perf/roofline.json

Compiles (on the default device) one batched denoiser call of the shipped policy and one
batched `mjx.step` of the task scene (Franka + G0), reads XLA's ``cost_analysis`` (flops,
bytes accessed) and scales it to one episode: ``ceil(max_steps / Ta)`` chunks x K DDIM
steps of the denoiser, and chunks x Ta x N_SUBSTEPS physics steps. Dividing by a card's
peak FLOP rate and memory bandwidth gives each part's floor (``results/perf/README.md``).
XLA counts the bytes of every operation's operands, so on a backend that fuses more (GPU)
fewer bytes move: the physics floor from these bytes is conservative.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from benchmarks import report
from benchmarks._cli import OneLineParser, check_output_file


def _cost(compiled) -> dict:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return {"flops": float(cost.get("flops", 0.0)), "bytes": float(cost.get("bytes accessed", 0.0))}


def measure(task: str, policy: Path, batch: int) -> dict:
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from dpadapt_jax import checkpoint
    from dpadapt_jax.policy import make_model
    from envs.scene import scene_mjcf
    from envs.tasks import default_config
    from envs.tasks.base import N_SUBSTEPS

    config, params, _ = checkpoint.load_policy(policy)
    model = make_model(config)
    x = jnp.zeros((batch, config.horizon, config.action_dim))
    t = jnp.zeros((batch,), jnp.int32)
    c = jnp.zeros((batch, config.obs_cond_dim))
    denoiser = _cost(jax.jit(model.apply).lower(params, x, t, c).compile())

    mj = mujoco.MjModel.from_xml_string(scene_mjcf("franka", "G0", task))
    data = mujoco.MjData(mj)
    mujoco.mj_resetDataKeyframe(mj, data, 0)
    mujoco.mj_forward(mj, data)
    d0 = mjx.put_data(mj, data)
    ds = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch, *a.shape)), d0)
    m = mjx.put_model(mj)
    physics = _cost(jax.jit(jax.vmap(lambda d: mjx.step(m, d))).lower(ds).compile())

    chunks = math.ceil(default_config(task).max_steps / config.n_action_steps)
    calls = chunks * config.num_inference_steps
    steps = chunks * config.n_action_steps * N_SUBSTEPS
    return {
        "task": task,
        "policy": str(policy),
        "batch": batch,
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "denoiser_params": int(sum(v.size for v in jax.tree_util.tree_leaves(params))),
        "denoiser_flops_per_call": denoiser["flops"] / batch,
        "denoiser_bytes_per_call": denoiser["bytes"] / batch,
        "physics_flops_per_step": physics["flops"] / batch,
        "physics_bytes_per_step": physics["bytes"] / batch,
        "mjx_data_bytes": int(
            sum(a.size * a.dtype.itemsize for a in jax.tree_util.tree_leaves(d0))
        ),
        "chunks_per_episode": chunks,
        "denoiser_calls_per_episode": calls,
        "physics_steps_per_episode": steps,
        "denoiser_flops_per_episode": denoiser["flops"] / batch * calls,
        "physics_flops_per_episode": physics["flops"] / batch * steps,
        "physics_bytes_per_episode": physics["bytes"] / batch * steps,
    }


def main(argv: list[str] | None = None) -> int:
    from envs import TASKS

    p = OneLineParser(prog="benchmarks.roofline", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pick_place", help=", ".join(TASKS))
    p.add_argument("--policy", default=None, help="default results/policies/TASK/diffusion")
    p.add_argument("--batch", type=int, default=256, help="batch of the compiled calls")
    p.add_argument("--out", required=True, help="JSON to write")
    args = p.parse_args(argv)
    if args.task not in TASKS:
        p.error(f"unknown --task {args.task!r}; known: {TASKS}")
    if not 1 <= args.batch <= 65_536:
        p.error(f"--batch={args.batch}: allowed [1, 65536]")
    policy = Path(args.policy or f"results/policies/{args.task}/diffusion")
    if not policy.is_dir():
        p.error(f"--policy {str(policy)!r} does not exist")
    out = Path(args.out)
    try:
        check_output_file("--out", out)
    except ValueError as err:
        p.error(str(err))
    record = measure(args.task, policy, args.batch)
    report.write_atomic(out, json.dumps(record, indent=1) + "\n")
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
