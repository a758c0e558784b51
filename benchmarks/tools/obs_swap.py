"""Which part of the observation decides a policy's chunk: swaps between two recorded episodes.

    python -m benchmarks.tools.obs_swap --task push --robot kuka --gripper G5 \
        --policy results/policies/push/above --a KUKA.npz --b FRANKA.npz --step 16 \
        [--episode 0] [--adapt on|off] [--samples 32] [--seed 0] [--tilt-y 0.1,0.2] \
        [--option KEY=VALUE ...] [--out JSON]

``--a`` and ``--b`` are traces of `benchmarks.tools.diagnose` (``--npz``; their ``obs`` [N, T+1,
Do]), for example the same cell on two robots. At step ``--step`` the policy's observation
window (the To steps up to and including it) of episode ``--episode`` of A is mapped into the
base gripper's frame as the adapting methods map it (``--adapt on``, the default: flange
height, jaw opening, and the tool's tilt where the task maps it; ``off``: as measured, as
``dp`` sees it), and ``--samples`` chunks are drawn with fixed keys, the same for every
variant:

- A and B as recorded;
- A with one part of the observation (each part of the task's layout in turn) taken from B;
- with ``--tilt-y``: A with its tool turned about world y by each angle (degrees).

Per variant: the executed steps' summed dz (mean, min, max over the samples; m) and the
fraction of chunks whose executed jaw command falls below the task's grasp width ("closes").
The variant whose numbers move from A's to B's names the part that decides. Writes the JSON
(``--out``; default ``out/obs_swap_{task}_{robot}_{gripper}.json``) with the settings and the
rows. Every argument is checked before anything is compiled; a problem prints one line to
stderr and exits with code 2, writing nothing. Policy inference only, no physics: seconds
on a CPU.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from benchmarks.common import (
    MAX_SEED,
    OneLineParser,
    check_output_file,
    check_scene,
    fail,
    git_sha,
    parse_task_options,
)

DEFAULT_OUT = "out/obs_swap_{task}_{robot}_{gripper}.json"
PARTS = ("flange_pos", "flange_rot6", "width", "object_pos", "object_rot6", "target", "cup")


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="benchmarks.tools.obs_swap", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push", help="pick_place, push or pour")
    p.add_argument("--robot", default="franka", help="A's robot: franka or kuka")
    p.add_argument("--gripper", default="G0", help="A's gripper, catalogue id G0..G6")
    p.add_argument("--policy", required=True, help="exported diffusion policy directory")
    p.add_argument("--a", required=True, help="diagnose --npz trace whose window is varied")
    p.add_argument("--b", required=True, help="diagnose --npz trace the parts come from")
    p.add_argument("--step", type=int, required=True, help="the window's last step")
    p.add_argument("--episode", type=int, default=0, help="episode index in both traces")
    p.add_argument("--adapt", default="on", help="on (the adapting methods' view) or off (dp's)")
    p.add_argument("--samples", type=int, default=32, help="chunks drawn per variant")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tilt-y", default="", help="comma list of extra tool tilts about y (deg)")
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="task config field"
    )
    p.add_argument("--out", default=None, help=f"JSON path (default {DEFAULT_OUT})")
    return p


def _trace(flag: str, path: str, obs_dim: int):
    import numpy as np

    try:
        with np.load(path) as z:
            obs = np.asarray(z["obs"], np.float32)
    except (OSError, KeyError, ValueError) as err:
        raise ValueError(f"{flag} {path!r} is not a diagnose trace with obs ({err})") from None
    if obs.ndim != 3 or obs.shape[2] != obs_dim:
        raise ValueError(f"{flag}: obs has shape {obs.shape}, expected [N, T+1, {obs_dim}]")
    return obs


def validate(args: argparse.Namespace) -> dict:
    """Checks every argument without compiling or writing anything; returns the plan."""
    from benchmarks.tools.plot_trajectory import check_policy
    from envs.checks import check_range
    from envs.tasks import ALL_TASKS, make_config

    check_scene(args.task, args.robot, args.gripper)
    if args.adapt not in ("on", "off"):
        raise ValueError(f"--adapt {args.adapt!r}: allowed on, off")
    check_range("--samples", args.samples, 1, 4096, integer=True)
    check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
    try:
        tilts = [float(v) for v in args.tilt_y.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--tilt-y {args.tilt_y!r}: a comma list of degrees") from None
    for t in tilts:
        check_range("--tilt-y", t, -90.0, 90.0)
    try:
        config = make_config(args.task, **parse_task_options("--option", args.option))
    except ValueError as err:
        raise ValueError(f"--option: {err}") from None
    meta, loaded = check_policy(Path(args.policy), args.task, ALL_TASKS[args.task][1].has_cup)
    policy_config = loaded[0]
    a = _trace("--a", args.a, policy_config.obs_dim)
    b = _trace("--b", args.b, policy_config.obs_dim)
    episodes, steps = min(a.shape[0], b.shape[0]), min(a.shape[1], b.shape[1]) - 1
    check_range("--episode", args.episode, 0, episodes - 1, integer=True)
    to = policy_config.n_obs_steps
    check_range("--step", args.step, to - 1, steps, integer=True)
    out = Path(
        args.out or DEFAULT_OUT.format(task=args.task, robot=args.robot, gripper=args.gripper)
    )
    if out.suffix.lower() != ".json":
        raise ValueError(f"--out {str(out)!r} must end with .json")
    check_output_file("--out", out)
    window = slice(args.step - to + 1, args.step + 1)
    return {
        "config": config,
        "loaded": loaded,
        "meta": meta,
        "a": a[args.episode, window],
        "b": b[args.episode, window],
        "tilts": tilts,
        "out": out,
    }


def _turn_y(obs, degrees: float, layout):
    """``obs`` [To, Do] with the tool turned about world y by ``degrees``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs.geometry import rot6, rot6_to_matrix, rotvec_to_matrix

    turn = rotvec_to_matrix(jnp.array([0.0, math.radians(degrees), 0.0], jnp.float32))
    part = layout.span("flange_rot6")
    out = obs.copy()
    out[:, part] = np.asarray(jax.vmap(lambda v: rot6(turn @ rot6_to_matrix(v)))(obs[:, part]))
    return out


def variants(plan: dict, layout) -> list[tuple[str, object]]:
    """(name, window [To, Do]) of every variant, in the order of the report."""
    a, b = plan["a"], plan["b"]
    rows = [("A", a), ("B", b)]
    for name in PARTS:
        part = layout.span(name)
        if part is None:
            continue
        x = a.copy()
        x[:, part] = b[:, part]
        rows.append((f"A with B's {name}", x))
    rows += [(f"A tilted {t:+g} deg about y", _turn_y(a, t, layout)) for t in plan["tilts"]]
    return rows


def measure(args: argparse.Namespace, plan: dict) -> list[dict]:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import envs
    from dpadapt_jax import adaptation as ad
    from dpadapt_jax import policy as pol
    from envs.grippers import BASE_GRIPPER, get_gripper
    from envs.tasks.base import ACT_TRANSLATION, ACT_WIDTH

    config, params, normalizer = plan["loaded"]
    env = envs.load(args.task, robot=args.robot, gripper=[args.gripper], config=plan["config"])
    layout, width = env.obs_layout, env.grasp_width
    new = get_gripper(args.gripper)
    if args.adapt == "on":
        p = ad.adaptation_params(
            get_gripper(BASE_GRIPPER), new, grasp_width_base=width, grasp_width_new=width
        )
    else:
        p = ad.identity_params(new, grasp_width=width)
    rotation = float(env.adapts_rotation and args.adapt == "on")
    keys = jax.random.split(jax.random.key(args.seed), args.samples)
    first = config.n_obs_steps - 1
    executed = slice(first, first + config.n_action_steps)

    @jax.jit
    def chunks(window):
        seen = jax.vmap(lambda o: ad.adapt_observation(o, p, 0.0, rotation, layout)[0])(window)
        chunk = jax.vmap(lambda k: pol.predict_action(config, params, normalizer, seen, k))(keys)
        return chunk[:, executed]

    rows = []
    for name, window in variants(plan, layout):
        ex = np.asarray(chunks(jnp.asarray(window)))
        dz = ex[..., ACT_TRANSLATION.stop - 1].sum(-1)
        grip = np.asarray(ad.unadapt_width(jnp.asarray(ex[..., ACT_WIDTH]), p))
        rows.append(
            {
                "variant": name,
                "dz_mean_m": round(float(dz.mean()), 5),
                "dz_min_m": round(float(dz.min()), 5),
                "dz_max_m": round(float(dz.max()), 5),
                "closes": round(float((grip.min(-1) < width).mean()), 4),
            }
        )
        r = rows[-1]
        print(
            f"{name:34s} dz {r['dz_mean_m'] * 100:7.2f} cm [{r['dz_min_m'] * 100:6.2f}, "
            f"{r['dz_max_m'] * 100:6.2f}]  closes {r['closes']:.2f}",
            flush=True,
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        plan = validate(args)
    except ValueError as err:
        fail(f"benchmarks.tools.obs_swap: error: {err}")
    import jax

    from dpadapt_jax.files import write_json

    rows = measure(args, plan)
    doc = {
        "command": "python -m benchmarks.tools.obs_swap "
        + " ".join(map(str, sys.argv[1:] if argv is None else argv)),
        "git_sha": git_sha(),
        "device": str(jax.devices()[0].device_kind),
        "task": args.task,
        "robot": args.robot,
        "gripper": args.gripper,
        "policy": args.policy,
        "policy_step": plan["meta"].get("exported_from_step"),
        "a": args.a,
        "b": args.b,
        "episode": args.episode,
        "step": args.step,
        "adapt": args.adapt,
        "samples": args.samples,
        "seed": args.seed,
        "units": "dz: the executed steps' summed flange z command (m); closes: fraction of "
        "chunks whose executed jaw command falls below the task's grasp width",
        "rows": rows,
    }
    write_json(plan["out"], doc)
    print(f"wrote {plan['out']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
