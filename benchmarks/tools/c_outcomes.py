"""Grasp outcomes of policy episodes under C MuJoCo, the judge between the two MJX backends.

    python -m benchmarks.tools.c_outcomes [--method dp] [--gripper G0] [--episodes 100]
        [--seed 0] [--policy DIR] [--iterations 100] [--ls-iterations 50] [--out JSON]

Runs the first ``--episodes`` episodes of a pick_place sweep cell (Franka, block, a gripper
of G0-G5, the shipped state policy; the sweep's keys, ``episode_keys(seed, 0, N)``, so
episode i here starts where episode i of the sweep's cell starts and draws the same denoising
noise) closed loop in C MuJoCo (float64): the numpy mirror of the controller and observation of
`benchmarks.perf.cpu_reference`, the servos of the task's config, the policy jitted per chunk
(`benchmarks.perf.throughput.EpisodePolicy`, which the sequential peer runs too).

Per episode, after every control step, it applies the grasp events of `envs.tasks.outcomes`
to C MuJoCo's state:

- ``missed``: the jaws closed on nothing (the measured opening below ``MISS_RATIO`` times the
  grasp width while neither pad touches the object with more than ``HOLD_FORCE``);
- ``lifted``: both pads hold the object and it is ``LIFT_MIN`` above its start;

and reports the first step of each (None if it never happens), the final object position and
its height above the start.

C MuJoCo runs with its solver converged by default (100 iterations, 50 of the line search):
with the scenes' own 5 and 8 its Newton solver throws the block out of a fast-closing grip in
about half of the episodes (45 m/s in one control step; `results/perf/README.md`), which
neither MJX backend does, so that setting judges nothing. ``--iterations 5 --ls-iterations
8`` shows it. The tool has no collision, drop or placing checks: it answers
whether the policy's grasps close on the block, the event that separates the backends in
Table I case 1 (``results/perf/README.md``). Its episodes run their full length, one at a
time (about 1 s each on a 2-core CPU).

Every argument is checked before anything is compiled; a problem prints one line to stderr
and exits with code 2.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

from benchmarks.common import OneLineParser, check_output_file, fail, git_sha
from dpadapt_jax.files import write_json

PROG = "benchmarks.tools.c_outcomes"
DEFAULT_OUT = "out/c_outcomes_pick_place_{gripper}_{method}.json"


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--method", default="dp", help="a state method row (dp, dp_ap, ...)")
    p.add_argument("--gripper", default="G0", help="one of the catalogue's G0-G5")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default=None, help="exported policy (default: the shipped one)")
    p.add_argument(
        "--iterations",
        type=int,
        default=100,
        help="C MuJoCo's solver iterations (default 100: converged; the scenes' own are 5)",
    )
    p.add_argument(
        "--ls-iterations",
        type=int,
        default=50,
        help="C MuJoCo's line-search iterations (default 50: converged; the scenes' own are 8)",
    )
    p.add_argument("--out", default=None, help=f"JSON to write (default {DEFAULT_OUT})")
    return p


def pad_forces(s, d) -> tuple[float, float]:
    """Normal contact force (N) of the left and right pads on the object."""
    import mujoco
    import numpy as np

    ids = s.ids
    pads = [int(g) for g in ids.grip_geoms[:2]]
    obj = {int(g) for g in ids.object_geoms}
    force = [0.0, 0.0]
    out = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        for side, pad in enumerate(pads):
            if (g1 == pad and g2 in obj) or (g2 == pad and g1 in obj):
                mujoco.mj_contactForce(s.model, d, i, out)
                force[side] += abs(float(out[0]))
    return force[0], force[1]


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    from benchmarks.perf import throughput as tp
    from dpadapt_jax import methods as me
    from envs.checks import check_range

    try:
        check_range("--episodes", args.episodes, 1, 10_000)
        check_range("--seed", args.seed, 0, 2**31 - 1)
        if args.gripper not in tp.CATALOGUE:
            raise ValueError(
                f"--gripper {args.gripper!r}: allowed one of {', '.join(tp.CATALOGUE)}"
            )
        check_range("--iterations", args.iterations, 1, 10_000)
        check_range("--ls-iterations", args.ls_iterations, 1, 10_000)
        if args.method not in me.DIFFUSION_METHODS:
            raise ValueError(
                f"--method {args.method!r}: allowed a state method, one of "
                f"{', '.join(me.DIFFUSION_METHODS)}"
            )
        out = args.out or DEFAULT_OUT.format(method=args.method, gripper=args.gripper.lower())
        check_output_file("--out", Path(out))

        targv = ["--parts", "sequential", "--sequential-episodes", str(args.episodes)]
        targv += ["--seed", str(args.seed)]
        if args.policy is not None:
            targv += ["--policy", args.policy]
        plan = tp.validate(tp._parser().parse_args(targv))
    except ValueError as err:
        fail(f"{PROG}: error: {err}")

    import jax
    import mujoco
    import numpy as np

    from benchmarks.perf import cpu_reference as ref
    from envs.tasks import outcomes as oc
    from envs.tasks import pick_place as pp

    bench = tp.Bench(plan)
    env = bench.env((args.gripper,))
    label = bench.policy()[3]
    model = copy.deepcopy(env.mj_models[0])  # the loaded env's model stays as it is
    scene_solver = (int(model.opt.iterations), int(model.opt.ls_iterations))
    model.opt.iterations, model.opt.ls_iterations = args.iterations, args.ls_iterations
    scene = ref.Scene(env, model, 0)
    switch = bench.switch(args.method)
    index = tp.CATALOGUE.index(args.gripper)
    context = tp._first(bench.contexts(np.full(1, index, np.int32)))
    rest_z = env.config.platform_h + pp.OBJECT_FACTS[env.config.object][0]
    width = env.grasp_width
    steps = bench.episode_steps
    pos, yaw, keys = bench.starts(env, 0, args.episodes)
    qa = scene.ids.object_qpos

    rows = []
    t_start = time.perf_counter()
    for e in range(args.episodes):
        policy = tp.EpisodePolicy(bench, env, keys[e], switch, context)
        d = mujoco.MjData(scene.model)
        target = ref.reset(scene, d, pos[e], yaw[e])
        z0 = float(d.qpos[qa + 2])
        missed = lifted = None
        arm = ref.arm_state([scene], [d])
        for t in range(steps):
            obs = ref.observe([scene], arm)[0]
            target = ref.step(scene, d, target, policy(t, obs, target), arm)
            if not np.all(np.isfinite(d.qpos)):
                break
            mujoco.mj_forward(scene.model, d)  # contacts and kinematics of the step's end
            arm = ref.arm_state([scene], [d])
            left, right = pad_forces(scene, d)
            touch = left > oc.HOLD_FORCE or right > oc.HOLD_FORCE
            held = left > oc.HOLD_FORCE and right > oc.HOLD_FORCE
            if missed is None and arm.opening[0] < oc.MISS_RATIO * width and not touch:
                missed = t
            if lifted is None and held and float(d.qpos[qa + 2]) >= z0 + oc.LIFT_MIN:
                lifted = t
        final = d.qpos[qa : qa + 3].tolist()
        rows.append(
            dict(
                episode=e,
                missed_step=missed,
                lifted_step=lifted,
                final_object_pos=final,
                final_rise=float(final[2] - z0),
                placed=bool(abs(final[2] - rest_z) <= pp.PLACE_Z_TOL),
                finite=bool(np.all(np.isfinite(d.qpos))),
            )
        )
        print(
            f"[{time.strftime('%H:%M:%S')}] episode {e + 1}/{args.episodes}: "
            f"missed {missed}, lifted {lifted}",
            file=sys.stderr,
            flush=True,
        )
    wall = time.perf_counter() - t_start
    # a miss decides an episode only if it comes before the lift, as in the compiled loop
    miss_first = [
        r
        for r in rows
        if r["missed_step"] is not None
        and (r["lifted_step"] is None or r["missed_step"] < r["lifted_step"])
    ]
    summary = dict(
        episodes=len(rows),
        missed_before_lift=len(miss_first),
        lifted=sum(r["lifted_step"] is not None for r in rows),
        placed=sum(r["placed"] for r in rows),
        non_finite=sum(not r["finite"] for r in rows),
        missed_episodes=[r["episode"] for r in miss_first],
    )
    write_json(
        out,
        dict(
            tool=PROG,
            command="python -m " + PROG + " " + " ".join(sys.argv[1:] if argv is None else argv),
            task="pick_place",
            robot="franka",
            gripper=args.gripper,
            method=args.method,
            policy=label,
            seed=args.seed,
            steps=steps,
            servo=scene.config.servo,
            solver_iterations=args.iterations,
            ls_iterations=args.ls_iterations,
            scene_solver_iterations=scene_solver,
            mujoco_version=mujoco.__version__,
            jax_version=jax.__version__,
            device=str(jax.devices()[0].device_kind),
            git_sha=git_sha(),
            wall_s=wall,
            summary=summary,
            rows=rows,
        ),
    )
    print(
        f"{args.method} {args.gripper}, {len(rows)} episodes in C MuJoCo: lifted "
        f"{summary['lifted']}, missed before a lift {summary['missed_before_lift']}, ended at "
        f"the platform's resting height {summary['placed']} ({wall:.0f} s); wrote {out}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
