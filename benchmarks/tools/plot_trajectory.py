"""Plot one policy episode under several methods: height and tool tilt over time.

    python -m benchmarks.tools.plot_trajectory [--task push] [--robot franka] [--gripper G1] \
        [--methods dp,dp_ap] [--policy DIR] [--seed 0] [--episode 0] [--max-steps N] \
        [--height tcp|fingertip|flange] [--tilt-axis x|y] [--rotation-map on|off] \
        [--option KEY=VALUE ...] [--out PNG] [--video MP4]

The paper's push and pour figures: ONE episode (key ``episode_keys(seed, episode)``) of the
exported diffusion policy in ``--policy`` (default the task's shipped one,
`benchmarks.common.shipped_policy`) on
one gripper, run once per method in one batch that gives every method the same key, so the
initial state (and the DDIM noise) is identical and only the method differs. Only the
diffusion methods of `dpadapt_jax.methods.DIFFUSION_METHODS` are allowed (``bc`` needs the BC
network). ``--max-steps`` overrides the task's ``max_steps`` (a shorter episode, e.g. for
tests); the rollout runs ceil(max_steps / Ta) chunks and keeps the first max_steps steps.

Figure (``--out``, PNG; default ``out/trajectory_{task}_{gripper}.png``), time in seconds at
the 10 Hz control rate, t = 0 the reset state, one line per method up to the step that
decided its outcome (marked: o success, x failure, none for a timeout), legend with the
outcome:

- top: the height (m) of ``--height``, measured along the tool axis from the observed
  flange pose: ``tcp`` (default; the end-effector point the paper plots) is the flange
  position plus ``tcp_offset`` times the tool's approach axis, ``fingertip`` the same with
  ``fingertip_offset`` (tcp_offset + pad_height / 2, the point the safety QP bounds) and
  ``flange`` the flange itself. Dashed: the safety bound of the QP, ``surface(xy) +
  eps_safe`` for the fingertip, expressed at the plotted point (``+ fingertip_offset -
  offset``, exact while the tool points down; a tilted tool holds the point higher), with
  the surface (table, or the platform within its footprint + margin) under the flange xy
  of that step; grey: the surface itself.
- bottom: the tool's swing angle (deg) about world x (``--tilt-axis x``) or y, as
  `dpadapt_jax.adaptation.observation_tilt` computes it from the observation. Default: x,
  the axis about which pour's expert tilts the teapot (its own y axis) with the pot sideways,
  pour's default; with the spout along +x (``--option object_yaw=0``) it is world y.
  The rollout's QP has no rotation rows, so no tilt bound is drawn; for pour the task's
  ``pour_angle`` (a threshold on the teapot's tilt, not a constraint) is drawn dotted.

``--rotation-map off`` runs the adapting methods without the tilt map (eq. 2; on by default
for pour, the task that tilts): the same episode with and without it shows the work it does.

Next to the PNG: ``<stem>.json`` (settings, per method outcome, length and every plotted
series) and ``<stem>.csv`` (one row per time step, t = 0 included: time_s, then per method
``<m>_height_m, <m>_bound_m, <m>_theta_x_deg, <m>_theta_y_deg, <m>_live``; live is 1 up to
and including the deciding step, after which the simulator holds the state frozen).

``--video PATH.mp4`` also renders the episodes side by side (methods left to right, a bar in
each method's colour on top; camera "front", 640 x 480 each, 10 frames/s) with
``mujoco.Renderer`` from the recorded qpos (``data.qpos = q; mj_forward``), in a child
process so that its ``MUJOCO_GL`` takes effect. ``MUJOCO_GL`` from the environment is used
if set; else egl then osmesa are tried (osmesa first on a CPU-only machine). Each is probed
with a tiny scene before the episode runs; if none renders, exit code 2 and nothing is
written. System packages (Debian/Ubuntu): ``libegl1`` and, on CPU, ``libegl-mesa0`` +
``libgl1-mesa-dri`` (Mesa's software EGL) for egl, ``libosmesa6`` for osmesa; on NVIDIA GPUs
egl uses the driver's EGL library. The MP4 needs the pip packages ``imageio`` and
``imageio-ffmpeg``; without them a PNG frame strip (``<video stem>_frames.png``: up to 8
evenly spaced frames, a row per method, half size) is written instead, and the run says so.

Every argument (task, robot, gripper, methods, policy directory and its meta: task and
kind, output paths, the GL probe) is checked before anything is compiled or written; a
problem prints one line to stderr and exits with code 2. A rendering failure after a
successful probe exits with code 1 (the figure and series files are kept).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from benchmarks.common import (
    MAX_EPISODES,
    MAX_SEED,
    OneLineParser,
    check_output_file,
    check_scene,
    parse_task_options,
    shipped_policy,
)
from benchmarks.common import fail as _fail

PROG = "benchmarks.tools.plot_trajectory"
DEFAULT_OUT = "out/trajectory_{task}_{gripper}.png"
HEIGHTS = ("tcp", "fingertip", "flange")
TILT_AXES = ("x", "y")
# MUJOCO_GL candidates when the environment sets none (the first that renders is used).
GL_GPU_ORDER = ("egl", "osmesa")
GL_CPU_ORDER = ("osmesa", "egl")
GL_PROBE_TIMEOUT_S = 120
VIDEO_CAMERA = "front"
VIDEO_HEIGHT, VIDEO_WIDTH = 480, 640  # the scenes' offscreen buffer (scene.py)
VIDEO_BAR = 8  # px, the method's colour along the top of its panel
STRIP_FRAMES = 8
REPO_ROOT = Path(__file__).resolve().parents[2]

_GL_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><light pos="0 0 1"/><geom type="sphere" size="0.1"/></worldbody></mujoco>'
)
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 32, 32)
r.update_scene(d)
assert r.render().shape == (32, 32, 3)
r.close()
"""


def _parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push", help="pick_place, push or pour (default push)")
    parser.add_argument("--robot", default="franka", help="franka or kuka (default franka)")
    parser.add_argument("--gripper", default="G1", help="catalogue id G0..G6 (default G1)")
    parser.add_argument(
        "--methods", default="dp,dp_ap", help="comma list of diffusion methods (default dp,dp_ap)"
    )
    parser.add_argument(
        "--policy", default=None, help="exported policy (default: the task's shipped one)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episode", type=int, default=0, help="episode index (default 0)")
    parser.add_argument(
        "--max-steps", type=int, default=None, help="override the task's max_steps (10 Hz steps)"
    )
    parser.add_argument(
        "--option",
        action="append",
        metavar="KEY=VALUE",
        help="any other task config field (as benchmarks.sweep --option); repeat for more",
    )
    parser.add_argument(
        "--height", default="tcp", help="plotted point: tcp (default), fingertip or flange"
    )
    parser.add_argument("--tilt-axis", default=None, help="x or y (default x; y for pour)")
    parser.add_argument(
        "--rotation-map",
        default=None,
        help="on or off: the adapting methods' tilt map (eq. 2; default: the task's, on for pour)",
    )
    parser.add_argument("--out", default=None, help=f"PNG path (default {DEFAULT_OUT})")
    parser.add_argument("--video", default=None, help="also render an MP4 here")
    return parser


# --- validation -------------------------------------------------------------------------------


def parse_methods(text: str, rows: Sequence[str] | None = None) -> list[str]:
    """The methods of the comma list ``text``, each one of ``rows`` (default: the state
    policy's diffusion rows, `dpadapt_jax.methods.DIFFUSION_METHODS`), none twice."""
    from dpadapt_jax.methods import DIFFUSION_METHODS, METHODS

    rows = DIFFUSION_METHODS if rows is None else tuple(rows)
    methods = [m.strip() for m in text.split(",") if m.strip()]
    allowed = ", ".join(rows)
    if not methods:
        raise ValueError(f"--methods {text!r} names no method; allowed: {allowed}")
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r} in --methods; allowed: {allowed}")
        if m not in rows:
            raise ValueError(f"method {m!r} is not a diffusion method; allowed: {allowed}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"--methods {text!r} names a method twice")
    return methods


def output_paths(png: Path) -> dict[str, Path]:
    return {"png": png, "json": png.with_suffix(".json"), "csv": png.with_suffix(".csv")}


def strip_path(video: Path) -> Path:
    return video.with_name(video.stem + "_frames.png")


def validate(args: argparse.Namespace) -> dict:
    """Checks every argument without compiling or writing anything; returns the plan."""
    from envs.checks import check_range
    from envs.tasks import ALL_TASKS, make_config

    check_scene(args.task, args.robot, args.gripper)
    methods = parse_methods(args.methods)
    check_range("--episode", args.episode, 0, MAX_EPISODES - 1, integer=True)
    check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
    extra = parse_task_options("--option", args.option, flagged=("max_steps",))
    options = {} if args.max_steps is None else {"max_steps": args.max_steps}
    try:
        config = make_config(args.task, **options, **extra)
    except ValueError as err:
        flag = "--max-steps" if str(err).startswith("max_steps=") else "--option"
        raise ValueError(f"{flag}: {err}") from None
    if args.height not in HEIGHTS:
        raise ValueError(f"unknown --height {args.height!r}; known: {', '.join(HEIGHTS)}")
    # pour tilts the pot about its own y axis: world y, or world x with the pot sideways
    yaw = getattr(config, "object_yaw", 0.0)
    sideways = abs(math.sin(yaw)) > abs(math.cos(yaw))
    tilt_axis = args.tilt_axis or ("y" if args.task == "pour" and not sideways else "x")
    if tilt_axis not in TILT_AXES:
        raise ValueError(f"unknown --tilt-axis {tilt_axis!r}; known: {', '.join(TILT_AXES)}")

    if args.rotation_map not in (None, "on", "off"):
        raise ValueError(f"--rotation-map {args.rotation_map!r}: allowed on, off")

    png = Path(args.out or DEFAULT_OUT.format(task=args.task, gripper=args.gripper))
    if png.suffix.lower() != ".png":
        raise ValueError(f"--out {str(png)!r} must end with .png")
    outputs = output_paths(png)
    for path in outputs.values():
        check_output_file("--out", path)
    video = None
    if args.video is not None:
        video = Path(args.video)
        if video.suffix.lower() != ".mp4":
            raise ValueError(f"--video {str(video)!r} must end with .mp4")
        if strip_path(video) in outputs.values():
            raise ValueError(f"--video {str(video)!r} collides with the --out files")
        check_output_file("--video", video)
        check_output_file("--video", strip_path(video))

    policy = Path(args.policy or shipped_policy(args.task))
    meta, loaded = check_policy(policy, args.task, ALL_TASKS[args.task][1].has_cup)
    backend = choose_gl_backend() if video is not None else None
    return {
        "methods": methods,
        "config": config,
        "tilt_axis": tilt_axis,
        "outputs": outputs,
        "video": video,
        "policy": policy,
        "meta": meta,
        "loaded": loaded,
        "gl": backend,
    }


def check_policy(
    policy: Path, task: str, has_cup: bool, source: str | None = None
) -> tuple[dict, tuple]:
    """ValueError naming --policy unless ``policy`` is an exported diffusion policy of
    ``task``, its weights included (read in full, compiling nothing), and, with ``source``
    (a key of `dpadapt_jax.methods.POLICIES`), one that sees point clouds and the grasp map
    as that trained policy does; returns its meta and `dpadapt_jax.checkpoint.load_policy`'s
    (config, params, normalizer)."""
    from dpadapt_jax.methods import POLICIES
    from envs.tasks.base import OBS_SIZE

    if not policy.is_dir():
        raise ValueError(
            f"--policy {str(policy)!r} does not exist: train and export one with "
            f"python -m benchmarks.train --task {task} ... --export DIR"
        )
    from benchmarks.common import open_policy

    kinds = {}
    if source is not None:
        kinds = {"vision": POLICIES[source].vision, "grasp_map": POLICIES[source].grasp_map}
    return open_policy("--policy", policy, task, obs_dim=OBS_SIZE + (3 if has_cup else 0), **kinds)


# --- rendering backend ------------------------------------------------------------------------


def _gl_env(backend: str) -> dict[str, str]:
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    return env


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return (lines[-1] if lines else "no message")[:160]


def probe_gl(backend: str) -> str | None:
    """None if MuJoCo renders with ``MUJOCO_GL=backend`` (child process), else why not."""
    try:
        done = subprocess.run(
            [sys.executable, "-c", _GL_PROBE],
            env=_gl_env(backend),
            capture_output=True,
            text=True,
            timeout=GL_PROBE_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        return f"no frame within {GL_PROBE_TIMEOUT_S} s"
    return None if done.returncode == 0 else _last_line(done.stderr)


def choose_gl_backend() -> str:
    """The MUJOCO_GL value to render with; ValueError naming MUJOCO_GL if none works."""
    explicit = os.environ.get("MUJOCO_GL", "").strip().lower()
    if explicit:
        candidates = (explicit,)
    else:
        import jax

        candidates = GL_CPU_ORDER if jax.default_backend() == "cpu" else GL_GPU_ORDER
    reasons = []
    for backend in candidates:
        why = probe_gl(backend)
        if why is None:
            return backend
        reasons.append(f"MUJOCO_GL={backend}: {why}")
    raise ValueError(
        "--video: MuJoCo cannot render here (" + "; ".join(reasons) + "); install libegl1 "
        "(+ libegl-mesa0 on CPU) or libosmesa6 and set MUJOCO_GL=egl or MUJOCO_GL=osmesa"
    )


# --- the episode ------------------------------------------------------------------------------


def run_episode(args: argparse.Namespace, plan: dict) -> dict:
    """Runs the methods' episodes; returns the env, the rollout and the series to plot."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import envs
    from dpadapt_jax import adaptation as ad
    from dpadapt_jax import checkpoint, safety
    from dpadapt_jax import methods as me
    from dpadapt_jax import projection as proj
    from dpadapt_jax import rollout as ro
    from envs.geometry import rot6_to_matrix
    from envs.tasks.outcomes import OUTCOMES, TIMEOUT
    from envs.unroll import episode_keys, episode_keys_split

    methods = plan["methods"]
    env = envs.load(args.task, robot=args.robot, gripper=[args.gripper], config=plan["config"])
    policy_config, params, normalizer = plan.get("loaded") or checkpoint.load_policy(plan["policy"])
    layout = env.obs_layout
    rotation = None if args.rotation_map is None else float(args.rotation_map == "on")
    table = ro.gripper_contexts(env, rotation_on=rotation)
    run = ro.make_rollout(env, [(policy_config, normalizer)], record=ro.RECORDS, table=table)
    ta = policy_config.n_action_steps
    n_chunks = run.n_steps // ta
    rng = episode_keys(args.seed, args.episode, 1)[0]
    batch = len(methods)
    rngs = jnp.tile(rng[None], (batch, 1))  # the same key: same initial state and noise
    switches = me.mixed_batch(methods, policy_config.num_inference_steps)
    out = jax.device_get(run((params,), rngs, jnp.zeros(batch, jnp.int32), switches))
    # t = 0: the reset state, from the episode key's reset half as in the rollout.
    start = jax.device_get(jax.jit(env.reset)(episode_keys_split(rng)[0], 0))

    steps = env.max_steps
    obs = np.concatenate(
        [np.repeat(np.asarray(start.obs)[None, None], batch, 0), out.obs[:, :steps]], axis=1
    )
    qpos = np.concatenate(
        [np.repeat(np.asarray(start.data.qpos)[None, None], batch, 0), out.qpos[:, :steps]],
        axis=1,
    )
    flat = jnp.asarray(obs.reshape(-1, obs.shape[-1]))
    rot6 = flat[:, layout.flange_rot6 : layout.flange_rot6 + 6]
    rot = np.asarray(jax.vmap(lambda v: rot6_to_matrix(v, eps=0.0))(rot6))
    tilt = np.asarray(jax.vmap(lambda o: ad.observation_tilt(o, layout))(flat))
    rot = rot.reshape(batch, steps + 1, 3, 3)
    tilt = np.degrees(tilt.reshape(batch, steps + 1, 2))

    gripper = env.grippers[0]
    offset = {"tcp": gripper.tcp_offset, "fingertip": gripper.fingertip_offset, "flange": 0.0}[
        args.height
    ]
    eps_safe = float(proj.ProjectionSettings().eps_safe)  # the rollout's default settings
    flange = obs[..., layout.flange_pos : layout.flange_pos + 3]
    height = flange[..., 2] + offset * rot[..., 2, 2]  # along the approach axis R[:, 2]
    surface = np.asarray(safety.surface_height(ro.task_surface(env), jnp.asarray(flange[..., :2])))
    bound = surface + eps_safe + gripper.fingertip_offset - offset
    lengths = np.minimum(np.asarray(out.length), steps)
    codes = np.asarray(out.outcome)
    live = np.arange(steps + 1)[None] <= lengths[:, None]
    return {
        "env": env,
        "qpos": qpos,
        "time_s": np.arange(steps + 1) * env.dt,
        "height": height,
        "bound": bound,
        "surface": surface,
        "theta": tilt,
        "live": live,
        "lengths": lengths,
        "outcomes": [OUTCOMES[int(c)] for c in codes],
        "timed_out": [int(c) == TIMEOUT for c in codes],
        "eps_safe": eps_safe,
        "offset": float(offset),
        "gripper": gripper,
        "n_chunks": n_chunks,
        "n_action_steps": ta,
        "rotation_on": bool(np.asarray(table.rotation_on).max() > 0.5),
    }


# --- outputs ----------------------------------------------------------------------------------


def _round(values, digits: int = 6) -> list[float]:
    return [round(float(v), digits) for v in values]


def write_series(args: argparse.Namespace, plan: dict, ep: dict) -> None:
    env, gripper, axis = ep["env"], ep["gripper"], plan["tilt_axis"]
    per_method = {}
    for i, m in enumerate(plan["methods"]):
        per_method[m] = {
            "outcome": ep["outcomes"][i],
            "length": int(ep["lengths"][i]),
            "height_m": _round(ep["height"][i]),
            "bound_m": _round(ep["bound"][i]),
            "surface_m": _round(ep["surface"][i]),
            "theta_x_deg": _round(ep["theta"][i, :, 0], 4),
            "theta_y_deg": _round(ep["theta"][i, :, 1], 4),
        }
    doc = {
        "task": args.task,
        "robot": args.robot,
        "gripper": args.gripper,
        "policy": str(plan["policy"]),
        "policy_step": plan["meta"].get("exported_from_step"),
        "seed": args.seed,
        "episode": args.episode,
        "control_hz": round(1.0 / env.dt),
        "max_steps": env.max_steps,
        "n_chunks": ep["n_chunks"],
        "n_action_steps": ep["n_action_steps"],
        "height": args.height,
        "height_definition": (
            f"flange position + {ep['offset']:.4f} m along the tool's approach axis, z"
        ),
        "bound_definition": (
            "surface under the flange xy + eps_safe + fingertip_offset - offset: the safety "
            "QP's fingertip bound expressed at the plotted point (tool pointing down)"
        ),
        "tilt_axis": axis,
        "rotation_map": "on" if ep["rotation_on"] else "off",
        "eps_safe": ep["eps_safe"],
        "tcp_offset": gripper.tcp_offset,
        "fingertip_offset": gripper.fingertip_offset,
        "pour_angle_deg": (
            math.degrees(env.config.pour_angle) if hasattr(env.config, "pour_angle") else None
        ),
        "time_s": _round(ep["time_s"], 3),
        "methods": per_method,
    }
    from dpadapt_jax.files import write_atomic, write_json

    paths = plan["outputs"]
    write_json(paths["json"], doc, indent=1)
    table = io.StringIO(newline="")
    writer = csv.writer(table)
    cols = ("height_m", "bound_m", "theta_x_deg", "theta_y_deg", "live")
    writer.writerow(["time_s"] + [f"{m}_{c}" for m in plan["methods"] for c in cols])
    for t, time_s in enumerate(ep["time_s"]):
        row = [f"{time_s:.3f}"]
        for i in range(len(plan["methods"])):
            row += [
                f"{ep['height'][i, t]:.6f}",
                f"{ep['bound'][i, t]:.6f}",
                f"{ep['theta'][i, t, 0]:.4f}",
                f"{ep['theta'][i, t, 1]:.4f}",
                int(ep["live"][i, t]),
            ]
        writer.writerow(row)
    write_atomic(paths["csv"], table.getvalue())


def plot(args: argparse.Namespace, plan: dict, ep: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    env, axis = ep["env"], plan["tilt_axis"]
    t = ep["time_s"]
    fig, (ax_z, ax_th) = plt.subplots(2, 1, figsize=(7.0, 5.6), sharex=True)
    same_bound = np.allclose(ep["bound"], ep["bound"][:1]) and np.allclose(
        ep["surface"], ep["surface"][:1]
    )
    span = int(ep["lengths"].max()) + 1  # the shared bound is drawn while an episode runs
    bound_label = f"safety bound (surface + {ep['eps_safe'] * 100:.0f} cm at the fingertips)"
    for i, m in enumerate(plan["methods"]):
        color, n = f"C{i}", int(ep["lengths"][i]) + 1
        label = f"{m} ({ep['outcomes'][i]})"
        ax_z.plot(t[:n], ep["height"][i, :n], color=color, lw=1.8, label=label)
        ax_th.plot(t[:n], ep["theta"][i, :n, TILT_AXES.index(axis)], color=color, lw=1.8)
        if not ep["timed_out"][i]:
            mark = "o" if ep["outcomes"][i] == "success" else "x"
            ax_z.plot(t[n - 1], ep["height"][i, n - 1], mark, color=color, ms=7, mew=2)
        if not same_bound:  # the surface under each method's own xy path
            ax_z.plot(t[:n], ep["bound"][i, :n], "--", color=color, lw=1.0)
            ax_z.plot(t[:n], ep["surface"][i, :n], "-", color=color, lw=0.8, alpha=0.4)
    if same_bound:
        ax_z.plot(t[:span], ep["surface"][0, :span], "-", color="0.55", lw=1.0, label="surface")
        ax_z.plot(t[:span], ep["bound"][0, :span], "--", color="k", lw=1.2, label=bound_label)
    else:
        ax_z.plot([], [], "--", color="0.3", lw=1.0, label=bound_label + ", per method")
        ax_z.plot([], [], "-", color="0.3", lw=0.8, alpha=0.4, label="surface, per method")
    ax_z.set_ylabel(f"{args.height} height z (m)")
    ax_z.legend(fontsize=8, loc="best")
    ax_z.grid(alpha=0.3)
    pour_angle = getattr(env.config, "pour_angle", None)
    if pour_angle is not None:
        deg = math.degrees(pour_angle)
        for sign in (1, -1):
            ax_th.axhline(sign * deg, ls=":", color="0.4", lw=1.0)
        ax_th.plot([], [], ls=":", color="0.4", label=f"pour angle ±{deg:.0f}° (task threshold)")
        ax_th.legend(fontsize=8, loc="best")
    ax_th.set_ylabel(f"tool tilt θ_{axis} (deg)")
    ax_th.set_xlabel(f"time (s), {round(1.0 / env.dt)} Hz control")
    ax_th.grid(alpha=0.3)
    fig.suptitle(
        f"{args.task}: {args.robot} + {args.gripper}, seed {args.seed}, episode {args.episode}",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(plan["outputs"]["png"], dpi=130)
    plt.close(fig)


# --- video ------------------------------------------------------------------------------------


def write_video(plan: dict, ep: dict) -> str:
    """Renders the episodes in a child process (its MUJOCO_GL); returns its report line."""
    import mujoco
    import numpy as np
    from matplotlib.colors import to_rgb

    video = plan["video"]
    with tempfile.TemporaryDirectory() as job_dir:
        job = Path(job_dir)
        mujoco.mj_saveModel(ep["env"].mj_models[0], str(job / "model.mjb"))
        np.save(job / "qpos.npy", ep["qpos"])
        colors = [[round(255 * c) for c in to_rgb(f"C{i}")] for i in range(len(plan["methods"]))]
        spec = {
            "video": str(video),
            "strip": str(strip_path(video)),
            "fps": round(1.0 / ep["env"].dt),
            "camera": VIDEO_CAMERA,
            "colors": colors,
            "last_frame": int(ep["lengths"].max()),
        }
        (job / "job.json").write_text(json.dumps(spec))
        code = (
            "import sys; from benchmarks.tools.plot_trajectory import render_worker as w; "
            "w(sys.argv[1])"
        )
        done = subprocess.run(
            [sys.executable, "-c", code, job_dir],
            env=_gl_env(plan["gl"]),
            capture_output=True,
            text=True,
        )
    if done.returncode != 0:
        raise RuntimeError(f"rendering failed (MUJOCO_GL={plan['gl']}): {_last_line(done.stderr)}")
    return _last_line(done.stdout)


def render_worker(job_dir: str) -> None:
    """Child process: renders ``qpos.npy`` [B, F, nq] of ``model.mjb``; writes MP4 or a strip."""
    import mujoco
    import numpy as np

    job = Path(job_dir)
    spec = json.loads((job / "job.json").read_text())
    model = mujoco.MjModel.from_binary_path(str(job / "model.mjb"))
    qpos = np.load(job / "qpos.npy")
    data = mujoco.MjData(model)
    batch, n_frames = qpos.shape[:2]
    h, w = VIDEO_HEIGHT, VIDEO_WIDTH
    frames = np.zeros((n_frames, h, w * batch, 3), np.uint8)
    with mujoco.Renderer(model, h, w) as renderer:
        for b in range(batch):
            for f in range(n_frames):
                data.qpos[:] = qpos[b, f]
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=spec["camera"])
                frames[f, :, b * w : (b + 1) * w] = renderer.render()
            frames[:, :VIDEO_BAR, b * w : (b + 1) * w] = np.asarray(spec["colors"][b], np.uint8)
    gl = os.environ.get("MUJOCO_GL")
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio writes MP4 with)
    except ImportError:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.image import imsave

        last = min(int(spec["last_frame"]), n_frames - 1)  # the longest episode's end
        picks = np.unique(np.linspace(0, last, min(STRIP_FRAMES, last + 1)).round())
        rows = [
            np.concatenate([frames[int(f), ::2, b * w : (b + 1) * w : 2] for f in picks], axis=1)
            for b in range(batch)
        ]
        imsave(spec["strip"], np.concatenate(rows, axis=0))
        print(
            f"imageio / imageio-ffmpeg not importable: wrote a PNG frame strip "
            f"{spec['strip']} ({len(picks)} frames x {batch} methods, MUJOCO_GL={gl}) instead "
            f"of {spec['video']}"
        )
        return
    imageio.mimwrite(spec["video"], list(frames), fps=spec["fps"], macro_block_size=16)
    print(f"wrote {spec['video']} ({n_frames} frames x {batch} methods, MUJOCO_GL={gl})")


# --- entry point ------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        plan = validate(args)
    except ValueError as err:
        _fail(f"{PROG}: error: {err}")

    ep = run_episode(args, plan)
    plan["outputs"]["png"].parent.mkdir(parents=True, exist_ok=True)
    plot(args, plan, ep)
    write_series(args, plan, ep)
    axis = TILT_AXES.index(plan["tilt_axis"])
    for i, m in enumerate(plan["methods"]):
        n = int(ep["lengths"][i]) + 1
        clearance = float((ep["height"][i, :n] - ep["bound"][i, :n]).min())
        print(
            f"{m}: outcome={ep['outcomes'][i]} steps={n - 1} "
            f"min {args.height} z={ep['height'][i, :n].min():.4f} m "
            f"min clearance to the bound={clearance:+.4f} m "
            f"max |theta_{plan['tilt_axis']}|={abs(ep['theta'][i, :n, axis]).max():.1f} deg"
        )
    paths = plan["outputs"]
    print(f"wrote {paths['png']}, {paths['json']}, {paths['csv']}")
    if plan["video"] is not None:
        plan["video"].parent.mkdir(parents=True, exist_ok=True)
        try:
            print(write_video(plan, ep))
        except RuntimeError as err:
            _fail(f"{PROG}: error: {err}", code=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
