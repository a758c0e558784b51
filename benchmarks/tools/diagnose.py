"""Why episodes fail: per-episode traces and measures of one sweep cell.

    python -m benchmarks.tools.diagnose --task pick_place --robot kuka --gripper G5 --method dp_ap \
        [--object block] [--platform-h 0.22] [--episodes 16] [--seed 0] [--policy DIR] \
        [--max-steps N] [--option KEY=VALUE ...] [--out JSON] [--npz NPZ] [--mask-arm]
        [--solver-iterations N] [--ls-iterations L]

Runs the first ``--episodes`` episodes of a sweep cell (the sweep's keys,
``episode_keys(seed, 0, N)``: episode i here is episode i of the sweep's cell) with one
diffusion method (a state row such as ``dp_ap``, or a point-cloud row: ``dp3``, ``dp3_ap``,
``ours_wo_ap``, ``ours``; the policy defaults to the task's shipped one of that kind,
`benchmarks.common.DEFAULT_POLICIES`),
recording every control step, and reports per episode:

- ``outcome`` and ``steps`` (the deciding step, as in the sweep);
- ``close_step``: the first step whose commanded jaw opening is below the object's width (the
  policy closing the jaws; None if it never does), and there the flange height
  ``close_flange_z``, the fingertips' height above the object's origin (the block's centre)
  ``close_tip_above_object_origin`` (fingertip_offset below the flange, tool pointing down)
  and the object's horizontal displacement from its start ``close_object_shift``;
- ``max_object_shift_before_lift``: the largest horizontal displacement of the object before it
  first rises 1 cm (pushed by the jaws on the way down);
- tracking: ``track_mean`` / ``track_max``, the distance between the controller's flange target
  and the flange after each step up to close_step (the arm's lag behind the commands), and
  ``command_speed`` / ``flange_speed``, the mean commanded and achieved flange displacement
  per step over the same steps;
- ``contacts``: for a failed episode, the geom pairs within 2 mm at its deciding step (C
  MuJoCo ``mj_forward`` on the recorded positions).

The JSON (``--out``; default ``out/diagnose_{task}_{robot}_{gripper}_{method}.json``) holds the
settings, the rows and a summary (means over successes and over failures); ``--npz`` also
keeps the raw traces (obs, actions, controller targets, qpos; [N, T, ...]). Every argument is
checked before anything is compiled; a problem prints one line to stderr and exits with
code 2. Runs on any backend; on CPU keep ``--episodes`` small (a few minutes for 16).
``--solver-iterations`` sets the task config's ``solver_iterations`` (5 by default) and
``--ls-iterations`` replaces the JAX backend's line-search iterations (8;
`benchmarks.perf.throughput.solver_variant`): a diagnosis of what the solver does to the
cell's outcomes; the record says which it ran.

``--mask-arm`` (point-cloud rows only) shows the policy clouds without the arm's links
(``VisionConfig.mask_arm``), whatever it was trained with: a diagnosis of what the links in
the picture do to the policy, not a sweep result (the sweep always shows a policy the frames
it was trained on).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks.common import (
    OneLineParser,
    check_output_file,
    check_scene,
    fail,
    git_sha,
    parse_task_options,
)
from dpadapt_jax.files import write_json

PROG = "benchmarks.tools.diagnose"
DEFAULT_OUT = "out/diagnose_{task}_{robot}_{gripper}_{method}.json"
CONTACT_DIST = 0.002  # m: contacts reported at a failure's deciding step
LIFT_DZ = 0.01  # m: the object has risen (ends the "before lift" window)


def _parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pick_place", help="pick_place, push or pour")
    parser.add_argument("--robot", default="franka", help="franka or kuka")
    parser.add_argument("--gripper", default="G0", help="catalogue id G0..G6")
    parser.add_argument(
        "--method", default="dp_ap", help="one diffusion method (state or point-cloud row)"
    )
    parser.add_argument("--object", default=None, help="block or banana (pick_place, push)")
    parser.add_argument("--platform-h", type=float, default=None, help="platform height (m)")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default=None, help="exported diffusion policy directory")
    parser.add_argument("--max-steps", type=int, default=None, help="override max_steps")
    parser.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="task config field"
    )
    parser.add_argument("--out", default=None, help=f"JSON path (default {DEFAULT_OUT})")
    parser.add_argument("--npz", default=None, help="also write the raw traces here")
    parser.add_argument(
        "--solver-iterations",
        type=int,
        default=None,
        help="the constraint solver's iterations (the scenes' own: 5; a diagnosis, not a sweep)",
    )
    parser.add_argument(
        "--ls-iterations",
        type=int,
        default=None,
        help="the solver's line-search iterations (the scenes' own: 8)",
    )
    parser.add_argument(
        "--mask-arm",
        action="store_true",
        help="point-cloud rows: clouds without the arm's links, whatever the policy trained on",
    )
    return parser


def validate(args: argparse.Namespace) -> dict:
    """Checks every argument without compiling or writing anything; returns the plan."""
    from benchmarks.common import shipped_policy
    from benchmarks.sweep import task_options
    from benchmarks.tools.plot_trajectory import check_policy, parse_methods
    from dpadapt_jax.methods import METHODS
    from envs.checks import check_range
    from envs.tasks import ALL_TASKS, make_config, task_class

    check_scene(args.task, args.robot, args.gripper)
    rows = [name for name, spec in METHODS.items() if spec.kind == "diffusion"]
    methods = parse_methods(args.method, rows)
    if len(methods) != 1:
        raise ValueError(f"--method {args.method!r}: name one diffusion method")
    method = methods[0]
    kind = METHODS[method].policy  # diffusion (state), dp3 or ours (point-cloud)
    if args.mask_arm and kind == "diffusion":
        raise ValueError(f"--mask-arm goes with a point-cloud method, not {method!r}")
    objects = task_class(args.task).objects
    obj = args.object or objects[0]
    if obj not in objects:
        raise ValueError(f"--object {obj!r} for task {args.task}: allowed {', '.join(objects)}")
    check_range("--episodes", args.episodes, 1, None, integer=True)
    for flag, value in (
        ("--solver-iterations", args.solver_iterations),
        ("--ls-iterations", args.ls_iterations),
    ):
        if value is not None:
            check_range(flag, value, 1, 100, integer=True)
    options = task_options(
        args.task,
        obj,
        platform_h=args.platform_h,
        max_steps=args.max_steps,
        solver_iterations=args.solver_iterations,
    )
    extra = parse_task_options(
        "--option", args.option, ("object", "platform_h", "max_steps", "solver_iterations")
    )
    try:
        config = make_config(args.task, **options, **extra)
    except ValueError as err:
        raise ValueError(f"task config: {err}") from None
    out = Path(
        args.out
        or DEFAULT_OUT.format(task=args.task, robot=args.robot, gripper=args.gripper, method=method)
    )
    if out.suffix.lower() != ".json":
        raise ValueError(f"--out {str(out)!r} must end with .json")
    check_output_file("--out", out)
    npz = None
    if args.npz is not None:
        npz = Path(args.npz)
        if npz.suffix.lower() != ".npz":
            raise ValueError(f"--npz {str(npz)!r} must end with .npz")
        check_output_file("--npz", npz)
    policy = Path(args.policy or shipped_policy(args.task, kind))
    meta, loaded = check_policy(policy, args.task, ALL_TASKS[args.task][1].has_cup, kind)
    if args.mask_arm:
        policy_config = loaded[0]
        vision = policy_config.vision.replace(mask_arm=True)
        loaded = (policy_config.replace(vision=vision), *loaded[1:])
    return {
        "method": method,
        "object": obj,
        "config": config,
        "out": out,
        "npz": npz,
        "policy": policy,
        "meta": meta,
        "loaded": loaded,
    }


def run_cell(args: argparse.Namespace, plan: dict) -> dict:
    """The cell's episodes with every step recorded (numpy arrays)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import envs
    from dpadapt_jax import checkpoint
    from dpadapt_jax import methods as me
    from dpadapt_jax import rollout as ro
    from envs.unroll import episode_keys, episode_keys_split

    env = envs.load(args.task, robot=args.robot, gripper=[args.gripper], config=plan["config"])
    if args.ls_iterations is not None:  # not a config field: the MJX model's, replaced
        from benchmarks.perf.throughput import solver_variant

        env = solver_variant(env, ls_iterations=args.ls_iterations)
    policy_config, params, normalizer = plan.get("loaded") or checkpoint.load_policy(plan["policy"])
    run = ro.make_rollout(env, [(policy_config, normalizer)], record=ro.RECORDS)
    n = args.episodes
    rngs = episode_keys(args.seed, 0, n)
    switches = me.mixed_batch([plan["method"]] * n, policy_config.num_inference_steps)
    out = jax.device_get(run((params,), rngs, jnp.zeros(n, jnp.int32), switches))
    reset = jax.jit(jax.vmap(lambda k: env.reset(episode_keys_split(k)[0], 0).obs))
    obs0 = np.asarray(reset(rngs))
    steps = env.max_steps
    return {
        "env": env,
        "width": env.grasp_width,
        "outcome": np.asarray(out.outcome),
        "length": np.minimum(np.asarray(out.length), steps),
        "obs": np.concatenate([obs0[:, None], np.asarray(out.obs)[:, :steps]], axis=1),
        "actions": np.asarray(out.actions)[:, :steps],
        "target": np.asarray(out.target)[:, :steps],
        "qpos": np.asarray(out.qpos)[:, :steps],
    }


def episode_measures(
    obs, actions, target, length: int, width: float, fingertip_offset: float
) -> dict:
    """The measures of one episode from its traces (obs [T+1, Do] from the reset state on;
    actions / target [T, ...]; step t's action leads from obs[t] to obs[t + 1])."""
    import numpy as np

    from envs.tasks.base import ACT_TRANSLATION, ACT_WIDTH, OBS_FLANGE_POS, OBS_OBJECT_POS

    flange = obs[:, OBS_FLANGE_POS]
    objpos = obs[:, OBS_OBJECT_POS]
    shift = np.linalg.norm(objpos[:, :2] - objpos[0, :2], axis=1)
    risen = np.nonzero(objpos[: length + 1, 2] > objpos[0, 2] + LIFT_DZ)[0]
    lift = int(risen[0]) if risen.size else length + 1
    closing = np.nonzero(actions[:length, ACT_WIDTH] < width)[0]
    close = int(closing[0]) if closing.size else None
    end = close if close is not None else length  # the approach: steps before closing
    n = max(end, 1)  # at least the first step
    lag = np.linalg.norm(target[:n] - flange[1 : n + 1], axis=1)
    row = {
        "close_step": close,
        "close_flange_z": None,
        "close_tip_above_object_origin": None,
        "close_object_shift": None,
        "max_object_shift_before_lift": float(shift[: max(lift, 1)].max()),
        "track_mean": float(lag.mean()),
        "track_max": float(lag.max()),
        "command_speed": float(np.linalg.norm(actions[:n, ACT_TRANSLATION], axis=1).mean()),
        "flange_speed": float(np.linalg.norm(np.diff(flange[: n + 1], axis=0), axis=1).mean()),
    }
    if close is not None:
        row["close_flange_z"] = float(flange[close, 2])
        tip = flange[close, 2] - fingertip_offset
        row["close_tip_above_object_origin"] = float(tip - objpos[close, 2])
        row["close_object_shift"] = float(shift[close])
    return row


def failure_contacts(model, qpos) -> list[dict]:
    """Geom pairs within `CONTACT_DIST` at positions ``qpos`` (C MuJoCo)."""
    import mujoco
    import numpy as np

    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)

    def name(g: int) -> str:
        return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"

    found = {}
    for c in data.contact[: data.ncon]:
        if c.dist < CONTACT_DIST:
            pair = tuple(sorted((name(c.geom1), name(c.geom2))))
            found[pair] = min(found.get(pair, np.inf), float(c.dist))
    return [{"geoms": list(p), "dist_mm": round(d * 1000, 2)} for p, d in sorted(found.items())]


PIXEL_KINDS = ("arm", "gripper", "object", "platform", "table")


def scene_pixels(env, vision, qpos):
    """What the point-cloud policy's camera sees at positions ``qpos`` [F, nq]: per frame, the
    pixels whose back-projected point falls in the crop box, by what their ray hit (counts
    for each of `PIXEL_KINDS`; the arm is `envs.robots.ARM_BODIES`, the gripper the tool and
    its fingers) and how many of those the cloud keeps (all but the arm's with
    ``vision.mask_arm``). Rendered by the policy's own renderer, before the down-sampling to
    its point count."""
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import mjx

    from dpadapt_jax.pointcloud import crop
    from envs.cameras import camera_pose, depth_to_points, geoms_of_bodies, render_depth_and_geom
    from envs.robots import ARM_BODIES
    from envs.scene import scene_ids

    mj, m = env.mj_models[0], env.model_at(0)
    d0 = jax.tree_util.tree_map(lambda x: x[0], env.init_data)
    spec, cloud = vision.camera, vision.cloud

    @jax.jit
    @jax.vmap
    def frame(q):
        dk = mjx.kinematics(m, d0.replace(qpos=q))
        depth, geom = render_depth_and_geom(spec, m, dk)
        points, valid = depth_to_points(spec, depth, *camera_pose(spec, m, dk))
        return geom.reshape(-1), crop(points, valid, cloud.box_lo, cloud.box_hi)

    geom, inbox = (np.asarray(x) for x in frame(jnp.asarray(qpos, jnp.float32)))
    platform = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "platform")
    kinds = {
        "arm": geoms_of_bodies(mj, ARM_BODIES),
        "gripper": geoms_of_bodies(mj, ("tool", "finger_left", "finger_right")),
        "object": np.asarray(scene_ids(mj).object_geoms, np.int32),
        "platform": np.asarray([platform] if platform >= 0 else [], np.int32),
    }
    counts = {k: (np.isin(geom, ids) & inbox).sum(-1) for k, ids in kinds.items()}
    counts["table"] = inbox.sum(-1) - sum(counts.values())  # the table and what else is there
    kept = inbox.sum(-1) - (counts["arm"] if vision.mask_arm else 0)
    return [
        {**{k: int(counts[k][f]) for k in PIXEL_KINDS}, "kept": int(kept[f])}
        for f in range(len(geom))
    ]


def summarize(rows: list[dict]) -> dict:
    import numpy as np

    keys = [  # the measures of `episode_measures` but the closing step itself
        k
        for k, v in rows[0].items()
        if k != "close_step" and (isinstance(v, float) or k.startswith("close_"))
    ]

    def means(group):
        out = {"episodes": len(group)}
        for k in keys:
            vals = [r[k] for r in group if r[k] is not None]
            out[k] = round(float(np.mean(vals)), 5) if vals else None
        return out

    outcomes = {}
    for r in rows:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    ok = [r for r in rows if r["outcome"] == "success"]
    bad = [r for r in rows if r["outcome"] != "success"]
    return {"outcomes": outcomes, "success": means(ok), "failure": means(bad)}


def main(argv: list[str] | None = None) -> int:
    argv = None if argv is None else [str(a) for a in argv]
    args = _parser().parse_args(argv)
    try:
        plan = validate(args)
    except ValueError as err:
        fail(f"{PROG}: error: {err}")

    import numpy as np

    from envs.tasks.outcomes import OUTCOMES

    cell = run_cell(args, plan)
    env = cell["env"]
    gripper = env.grippers[0]
    model = env.mj_models[0]
    rows = []
    for i in range(args.episodes):
        length = int(cell["length"][i])
        outcome = OUTCOMES[int(cell["outcome"][i])]
        row = {"episode": i, "outcome": outcome, "steps": length}
        row.update(
            episode_measures(
                cell["obs"][i],
                cell["actions"][i],
                cell["target"][i],
                length,
                cell["width"],
                gripper.fingertip_offset,
            )
        )
        if outcome != "success":
            row["contacts"] = failure_contacts(model, cell["qpos"][i, max(length - 1, 0)])
        rows.append(row)
    vision = plan["loaded"][0].vision
    if vision is not None:  # what the camera saw at the start and where the jaws closed
        ends = [r["close_step"] for r in rows]
        ends = [max(r["steps"] - 1, 0) if e is None else e for r, e in zip(rows, ends, strict=True)]
        at = [0] * len(rows) + ends
        frames = cell["qpos"][np.tile(np.arange(len(rows)), 2), at]
        seen = scene_pixels(env, vision, frames)
        for i, row in enumerate(rows):
            row["pixels_start"], row["pixels_close"] = seen[i], seen[len(rows) + i]
        print(
            f"ep {i:3d} {outcome:13s} steps {length:3d} close {row['close_step']} "
            f"shift@close {_mm(row['close_object_shift'])} "
            f"max shift {_mm(row['max_object_shift_before_lift'])} "
            f"tip-above-origin@close {_mm(row['close_tip_above_object_origin'])} "
            f"track {_mm(row['track_mean'])}/{_mm(row['track_max'])}"
            + ("" if outcome == "success" else f" contacts {_pairs(row['contacts'])}")
        )
    import jax

    doc = {
        "command": f"python -m {PROG} " + " ".join(argv or sys.argv[1:]),
        "git_sha": (git_sha() or "unknown")[:12],
        "device": jax.devices()[0].device_kind,
        "task": args.task,
        "robot": args.robot,
        "gripper": args.gripper,
        "method": plan["method"],
        "object": plan["object"],
        "platform_h": getattr(plan["config"], "platform_h", None),
        "episodes": args.episodes,
        "seed": args.seed,
        "policy": str(plan["policy"]),
        "policy_step": plan["meta"].get("exported_from_step"),
        "mask_arm": bool(args.mask_arm),
        "solver_iterations": int(cell["env"].model.opt.iterations),
        "ls_iterations": int(cell["env"].model.opt.ls_iterations),
        "object_width": cell["width"],
        "fingertip_offset": gripper.fingertip_offset,
        "units": "m (distances), m per 10 Hz step (speeds)",
        "summary": summarize(rows),
        **({} if vision is None else {"pixels_mean": _pixel_means(rows)}),
        "rows": rows,
    }
    write_json(plan["out"], doc, indent=1)
    if plan["npz"] is not None:
        plan["npz"].parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            plan["npz"],
            **{k: cell[k] for k in ("obs", "actions", "target", "qpos", "outcome", "length")},
        )
    print(json.dumps(doc["summary"]))
    print(f"wrote {plan['out']}" + (f" and {plan['npz']}" if plan["npz"] else ""))
    return 0


def _pixel_means(rows: list[dict]) -> dict:
    """Mean `scene_pixels` counts over the episodes, at the start and where the jaws closed."""
    import numpy as np

    return {
        when: {k: round(float(np.mean([r[f"pixels_{when}"][k] for r in rows])), 1) for k in keys}
        for when in ("start", "close")
        for keys in [rows[0][f"pixels_{when}"].keys()]
    }


def _mm(value) -> str:
    return "-" if value is None else f"{value * 1000:.1f}mm"


def _pairs(contacts: list[dict]) -> str:
    return ", ".join("-".join(c["geoms"]) for c in contacts) or "none"


if __name__ == "__main__":
    sys.exit(main())
