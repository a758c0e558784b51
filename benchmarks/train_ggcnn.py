"""Train the GG-CNN of the grasp map G*prob on labelled hand-eye views, and measure it.

    python -m benchmarks.train_ggcnn --out DIR [--views N] [--steps N] [--batch-size B]
        [--train-objects block,teapot] [--test-objects banana] [--test-grippers G1,G4,G5]
        [--episodes N] [--parts images,grasps] [--robot franka] [--seed S]
    python -m benchmarks.train_ggcnn --measure TRAINED --out DIR [--parts grasps] [--episodes N]

Views (`envs.grasp_views.sample_view`) are rendered in the task scenes with the base gripper
G0: the block (drawn as boxes of other sizes) in pick_place's scene and the teapot in pour's,
by default; the banana is held out. The network (`dpadapt_jax.ggcnn`) trains with Adam on
the four heads' weighted squared error. Then it is measured where it was not trained:

- images: fresh views of every object (the held-out ones included) with G0 and with the
  held-out grippers, whose fingers look different in the hand-eye camera. Per set: how often
  some pixel clears the 0.7 threshold ("found"), how often the G*prob centroid's world point
  lies within 2 cm (horizontally) of the object's true grasp centre ("on target"), the
  median of that distance, and the angle error at the centroid;
- grasps: the scripted expert of the object's task, from the episode's start, grasping at
  the world point under the G*prob centroid of one hand-eye view (instead of the true object
  position; the yaw stays the true one), to the task's end: successes per object and gripper.
  The view is taken from a look pose `LOOK_HEIGHT` above the nominal grasp centre (the
  config's object position, not the episode's noisy one), tool down: the kind of pose the
  training views come from. The episode's start (the reference TCP, about 23 cm off the
  object and 45 cm above it) is not: the object sits small at the image's edge there, and
  the network, never trained on such views, finds nothing or the wrong thing.

``--measure TRAINED`` skips the training: it measures the GG-CNN an earlier run wrote to
TRAINED (its training objects are the card's) and writes the same weights with a card whose
measurements are new (``--out`` may be TRAINED itself; its log is kept). ``--parts`` picks
the measurements (``images``, ``grasps``; both by default); with ``--measure`` a part left
out keeps the trained card's numbers. The card's ``measured_on`` names the device of each.

Writes ``DIR/ggcnn.msgpack`` and ``DIR/ggcnn.json`` (config, sha256, training record and the
measurements; what ``benchmarks.train --grasp-map DIR`` reads), ``DIR/log.jsonl``. A killed run
leaves the last complete pair (the card is written after the weights); training is not
resumed (minutes on a GPU). Bad arguments: one line on stderr, exit 2, nothing written.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

from benchmarks.common import MAX_SEED, OneLineParser, check_output_dir
from benchmarks.common import fail as _fail
from envs.checks import check_range

OBJECT_SCENES = {
    "block": ("pick_place", "block"),
    "banana": ("pick_place", "banana"),
    "teapot": ("pour", None),
}
ON_TARGET = 0.02  # m, horizontal distance of the centroid's point to the grasp centre
LOOK_HEIGHT = 0.15  # m, the grasp test's look pose above the nominal grasp centre
PARTS = ("images", "grasps")  # the measurements, each with the device that took it
# Grasp episodes per compiled call. On CPU, a batch of MJX episodes whose Newton solver
# factorizes more than jaxlib's LAPACK kernels do in one task (200k flops: about 180 of the
# scenes' 15 x 15 Cholesky factorizations) is split over XLA's CPU thread pool from inside
# it; on this repository's 2 cores the 400-episode grasp test hung twice, every pool
# thread waiting in that split (gdb's stacks of the second). 64 episodes a call stay under
# that, as the sweep's CPU batch does.
GRASP_BATCH = {"cpu": 64, "gpu": None}


def grasp_batch(flag: int | None, backend: str) -> int | None:
    """``--grasp-batch``, or the backend's default (None: all episodes in one call)."""
    return flag if flag is not None else GRASP_BATCH["cpu" if backend == "cpu" else "gpu"]


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="benchmarks.train_ggcnn", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="directory for the weights and card")
    p.add_argument("--robot", default="franka", help="franka or kuka")
    p.add_argument(
        "--train-objects", default="block,teapot", help="comma list of block, banana, teapot"
    )
    p.add_argument("--test-objects", default="banana", help="held-out objects (comma list)")
    p.add_argument("--test-grippers", default="G1,G4,G5", help="held-out grippers (comma list)")
    p.add_argument("--views", type=int, default=16384, help="training views per object")
    p.add_argument("--test-views", type=int, default=512, help="test views per set")
    p.add_argument("--chunk", type=int, default=256, help="views rendered per compiled call")
    p.add_argument("--steps", type=int, default=6000, help="training steps")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--positive-weight", type=float, default=20.0)
    p.add_argument(
        "--episodes", type=int, default=100, help="scripted grasps per object and gripper"
    )
    p.add_argument(
        "--max-steps", type=int, default=None, help="grasp episodes' length (default the task's)"
    )
    p.add_argument(
        "--grasp-batch",
        type=int,
        default=None,
        help=f"grasp episodes per compiled call (default {GRASP_BATCH['cpu']} on CPU, all on GPU)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=500)
    p.add_argument("--measure", default=None, help="a trained GG-CNN to measure, not train")
    p.add_argument(
        "--parts",
        default="images,grasps",
        help="what to measure (comma list of images, grasps); with --measure, a part left out "
        "keeps the trained card's numbers",
    )
    return p


def _names(flag: str, value: str, allowed) -> tuple[str, ...]:
    """A non-empty comma list of distinct names from ``allowed``, or the one-line refusal."""
    names = tuple(v.strip() for v in value.split(",") if v.strip())
    bad = [n for n in names if n not in allowed]
    if bad or not names or len(set(names)) != len(names):
        _fail(
            f"{flag}={value!r} is out of range: allowed a comma list of distinct "
            f"{', '.join(allowed)}"
        )
    return names


def check_args(args: argparse.Namespace) -> dict:
    from envs.grippers import GRIPPERS
    from envs.robots import ROBOTS

    if args.robot not in ROBOTS:
        _fail(f"--robot={args.robot!r} is unknown: allowed {', '.join(ROBOTS)}")
    train = _names("--train-objects", args.train_objects, OBJECT_SCENES)
    test = _names("--test-objects", args.test_objects, OBJECT_SCENES) if args.test_objects else ()
    grippers = tuple(g.strip() for g in args.test_grippers.split(",") if g.strip())
    bad = [g for g in grippers if g not in GRIPPERS or g == "G0"]
    if bad:
        _fail(
            f"--test-grippers={args.test_grippers!r} is out of range: allowed catalogue ids "
            f"other than G0 ({', '.join(g for g in GRIPPERS if g != 'G0')})"
        )
    try:
        check_range("--views", args.views, 1, 1_000_000, integer=True)
        check_range("--test-views", args.test_views, 1, 100_000, integer=True)
        check_range("--chunk", args.chunk, 1, 65_536, integer=True)
        check_range("--steps", args.steps, 1, 10_000_000, integer=True)
        check_range("--batch-size", args.batch_size, 1, 65_536, integer=True)
        check_range("--learning-rate", args.learning_rate, 0.0, 1.0, low_open=True)
        check_range("--positive-weight", args.positive_weight, 0.0, 1e6)
        check_range("--episodes", args.episodes, 0, 100_000, integer=True)
        if args.grasp_batch is not None:
            check_range("--grasp-batch", args.grasp_batch, 1, 100_000, integer=True)
        check_range("--seed", args.seed, 0, MAX_SEED, integer=True)
        check_range("--log-every", args.log_every, 1, None, integer=True)
        if args.max_steps is not None:
            check_range("--max-steps", args.max_steps, 1, 10_000, integer=True)
    except ValueError as err:
        _fail(str(err))
    parts = _names("--parts", args.parts, PARTS)
    check_output_dir("--out", Path(args.out))
    trained = None
    if args.measure is not None:
        from dpadapt_jax import ggcnn

        try:
            trained = ggcnn.load(args.measure)
        except (ValueError, OSError) as err:
            _fail(f"--measure {args.measure!r}: {err}")
        train = tuple(trained[2].get("training", {}).get("objects", train))
    return {"train": train, "test": test, "grippers": grippers, "trained": trained, "parts": parts}


def _env(robot: str, obj: str, grippers: tuple[str, ...]):
    """The task scene of ``obj`` with a batch of ``grippers`` (config i = grippers[i])."""
    from envs import load

    task, name = OBJECT_SCENES[obj]
    kwargs = {} if name is None else {"object": name}
    return load(task, robot=robot, gripper=list(grippers), **kwargs)


def render_views(env, config, n: int, chunk: int, key, gripper: int = 0):
    """n labelled views of ``env`` with gripper ``gripper`` (numpy): depth [n, H, W], labels
    {..: [n, H, W]}, info {..: [n, ...]}, ``chunk`` views a call; one compiled program serves
    every gripper."""
    import jax
    import jax.numpy as jnp

    from envs.batching import call_in_batches
    from envs.grasp_views import grasp_facts

    fn = _view_program(env, config.camera, grasp_facts(env))
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    return call_in_batches(fn, chunk, keys, jnp.full((n,), gripper, jnp.int32))


@functools.cache
def _view_program(env, camera, facts):
    import jax

    from envs.grasp_views import sample_view

    return jax.jit(jax.vmap(lambda k, c: sample_view(env, camera, facts, k, c)))


def train_network(config, depth, labels, args, log_path: Path, progress=print):
    """Adam on `ggcnn_loss`; returns (params, record)."""
    import jax
    import jax.numpy as jnp
    import optax

    from dpadapt_jax import ggcnn
    from dpadapt_jax.files import append_json_line

    depth = jnp.asarray(depth)
    labels = {k: jnp.asarray(v) for k, v in labels.items()}
    k_init, k_train = jax.random.split(jax.random.key(args.seed))
    params = ggcnn.init_ggcnn(config, k_init)
    opt = optax.adam(args.learning_rate)
    opt_state = opt.init(params)
    n = depth.shape[0]

    def loss_of(p, idx):
        out = ggcnn.predict(config, p, depth[idx])
        return ggcnn.ggcnn_loss(out, {k: v[idx] for k, v in labels.items()}, args.positive_weight)

    @functools.partial(jax.jit, static_argnums=3)
    def steps(p, s, first, count):
        def body(carry, i):
            p, s = carry
            idx = jax.random.randint(jax.random.fold_in(k_train, i), (args.batch_size,), 0, n)
            loss, g = jax.value_and_grad(loss_of)(p, idx)
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), loss

        (p, s), losses = jax.lax.scan(body, (p, s), first + jnp.arange(count))
        return p, s, losses

    done, t0 = 0, time.perf_counter()
    last = None
    while done < args.steps:
        count = min(args.log_every, args.steps - done)
        params, opt_state, losses = steps(params, opt_state, done, count)
        done += count
        last = float(jnp.mean(losses))
        rec = {"step": done, "loss": last, "elapsed_s": round(time.perf_counter() - t0, 2)}
        append_json_line(log_path, rec)
        progress(f"  step {done}/{args.steps} loss {last:.5f} ({rec['elapsed_s']} s)")
    return params, {
        "steps": args.steps,
        "final_loss": last,
        "train_s": round(time.perf_counter() - t0, 2),
    }


def image_metrics(config, params, views) -> dict:
    """Found / on-target / median distance / angle error of the G*prob centroid on views."""
    import jax.numpy as jnp
    import numpy as np

    depth, labels, info = views
    found, dist, err = _metrics_program(config)(
        params,
        jnp.asarray(depth),
        jnp.asarray(labels["quality"]),
        jnp.asarray(labels["cos2"]),
        jnp.asarray(labels["sin2"]),
        jnp.asarray(info["grasp_centre"]),
        jnp.asarray(info["cam_pos"]),
        jnp.asarray(info["cam_xmat"]),
    )
    found, dist, err = (np.asarray(x) for x in (found, dist, err))
    n = len(found)
    hit = found & (dist <= ON_TARGET)
    return {
        "views": n,
        "found": int(found.sum()),
        "on_target": int(hit.sum()),
        "median_distance_m": float(np.median(dist[found])) if found.any() else None,
        "median_angle_error_deg": float(np.degrees(np.median(err[found]))) if found.any() else None,
    }


@functools.cache
def _metrics_program(config):
    """One compiled program per GG-CNN config (the weights are an argument), for every set."""
    import jax
    import jax.numpy as jnp

    from dpadapt_jax import ggcnn

    def per_view(params, depth, quality_label, cos_l, sin_l, centre, cam_pos, cam_xmat):
        out = ggcnn.predict(config, params, depth)
        _, centroid, found = ggcnn.grasp_map(out["quality"], config.threshold, config.radius_px)
        point = ggcnn.pixel_to_world(config.camera, depth, centroid, cam_pos, cam_xmat)
        dist = jnp.linalg.norm(point[:2] - centre[:2])
        r, c = jnp.round(centroid).astype(jnp.int32)
        pred = jnp.arctan2(out["sin2"][r, c], out["cos2"][r, c])
        # the true angle nearest the centroid: the label pixel closest to it
        rows, cols = jnp.meshgrid(
            jnp.arange(depth.shape[0]), jnp.arange(depth.shape[1]), indexing="ij"
        )
        d2 = jnp.where(quality_label > 0, (rows - r) ** 2 + (cols - c) ** 2, 1 << 30)
        flat = jnp.argmin(d2)
        true = jnp.arctan2(sin_l.reshape(-1)[flat], cos_l.reshape(-1)[flat])
        err2 = jnp.abs(jnp.angle(jnp.exp(1j * (pred - true))))  # on 2 theta
        return found, dist, err2 / 2

    return jax.jit(jax.vmap(per_view, in_axes=(None, 0, 0, 0, 0, 0, 0, 0)))


def look_data(env, m, state, offset):
    """``state``'s data with the arm at the grasp test's look pose: the TCP `LOOK_HEIGHT` above
    the nominal grasp centre (the nominal object position + ``offset``, the grasp centre's
    offset from the object's origin), the start's tool rotation; kinematics done."""
    import jax.numpy as jnp
    from mujoco import mjx

    from envs.controller import solve_flange_ik

    rot = state.start.flange_rot
    tcp = (jnp.asarray(env.nominal_object_pos(), jnp.float32) + offset).at[2].add(LOOK_HEIGHT)
    flange = tcp - rot[:, 2] * state.gripper.tcp_offset
    return mjx.kinematics(m, solve_flange_ik(m, state.data, env.idx, flange, rot))


def grasp_at_centroid(
    env,
    config,
    params,
    episodes: int,
    seed: int,
    max_steps: int | None,
    grippers: int,
    batch: int | None = None,
    progress=None,
):
    """The scripted expert grasping at the G*prob centroid's point, ``episodes`` per gripper
    of ``env``'s batch (one compiled program, called on ``batch`` episodes at a time; all at
    once by default; ``progress(done, total)`` after each call): outcome counts per gripper
    index."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dpadapt_jax import ggcnn
    from envs.batching import call_in_batches
    from envs.grasp_views import grasp_facts, object_grasp_centre
    from envs.tasks import outcomes as oc

    facts = grasp_facts(env)
    steps = env.max_steps if max_steps is None else max_steps

    def episode(rng, gripper):
        state = env.reset(rng, gripper)
        m = env.model_at(state.config)
        offset = object_grasp_centre(env, facts, state.data) - state.start.object_pos
        depth, cam_pos, cam_xmat, centroid, found = ggcnn.hand_view_map(
            config, params, m, look_data(env, m, state, offset)
        )
        point = ggcnn.pixel_to_world(config.camera, depth, centroid, cam_pos, cam_xmat)
        guess = state.start.object_pos.at[:2].set(point[:2] - offset[:2])
        start = state.start.replace(object_pos=guess)

        def body(s, _):
            return env.step(s, env.expert(s.replace(start=start))), None

        final, _ = jax.lax.scan(body, state, None, length=steps)
        err = jnp.linalg.norm(guess[:2] - state.start.object_pos[:2])
        return final.metrics.outcome, found, err

    rngs = jax.random.split(jax.random.key(seed + 1), episodes)
    rngs = jnp.tile(rngs, (grippers, 1)) if rngs.ndim == 2 else jnp.tile(rngs, grippers)
    which = jnp.repeat(jnp.arange(grippers, dtype=jnp.int32), episodes)
    run = jax.jit(jax.vmap(episode))
    outcome, found, err = call_in_batches(run, batch, rngs, which, progress=progress)
    results = []
    for g in range(grippers):
        sel = slice(g * episodes, (g + 1) * episodes)
        counts = oc.count(np.asarray(outcome[sel]))
        results.append(
            {
                "episodes": episodes,
                **counts,
                "found": int(np.sum(found[sel])),
                "median_position_error_m": float(np.median(err[sel])),
            }
        )
    return results


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    sets = check_args(args)
    import jax
    import numpy as np

    from dpadapt_jax import ggcnn

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.jsonl"
    if sets["trained"] is None:
        config = ggcnn.GraspMapConfig()
        log_path.write_text("")
    else:
        config, params, trained_card = sets["trained"]
        old_log = Path(args.measure) / "log.jsonl"
        if old_log.is_file() and old_log.resolve() != log_path.resolve():
            log_path.write_bytes(old_log.read_bytes())
    t0 = time.perf_counter()
    say = functools.partial(print, flush=True)
    say(f"devices: {jax.devices()}")
    base = jax.random.key(args.seed)

    grippers = ("G0",) + sets["grippers"]
    objects = sets["train"] + sets["test"]
    envs = {obj: _env(args.robot, obj, grippers) for obj in objects}

    def views_of(obj, g, n, salt):
        t = time.perf_counter()
        views = render_views(envs[obj], config, n, args.chunk, jax.random.fold_in(base, salt), g)
        say(f"rendered {n} views of {obj} with {grippers[g]} in {time.perf_counter() - t:.1f} s")
        return views

    if sets["trained"] is None:
        train_sets = [views_of(o, 0, args.views, i) for i, o in enumerate(sets["train"])]
        depth = np.concatenate([s[0] for s in train_sets])
        labels = {k: np.concatenate([s[1][k] for s in train_sets]) for k in train_sets[0][1]}
        say(
            f"training on {depth.shape[0]} views ({labels['quality'].mean() * 100:.2f}% grasp "
            "pixels); the first log line comes after the step compiles"
        )
        params, record = train_network(config, depth, labels, args, log_path, say)
        del depth, labels, train_sets
    else:
        say(f"measuring the GG-CNN of {args.measure} (trained on {', '.join(sets['train'])})")

    results = {"images": {}, "grasps": {}}
    parts = sets["parts"]
    for i, obj in enumerate(objects):
        for g, gripper in enumerate(grippers if "images" in parts else ()):
            name = f"{obj}/{gripper}"
            views = views_of(obj, g, args.test_views, 1000 + 100 * i + g)
            held = [w for w, h in (("object", obj in sets["test"]), ("gripper", g > 0)) if h]
            results["images"][name] = {"held_out": held, **image_metrics(config, params, views)}
            say(f"{name}: {results['images'][name]}")
        if args.episodes and "grasps" in parts:
            t = time.perf_counter()
            say(f"scripted grasps at the centroid, {obj}: compiling and running (a line a call)")
            per = grasp_at_centroid(
                envs[obj],
                config,
                params,
                args.episodes,
                args.seed,
                args.max_steps,
                len(grippers),
                grasp_batch(args.grasp_batch, jax.default_backend()),
                progress=lambda done, total, t=t: say(
                    f"  {done}/{total} grasp episodes ({time.perf_counter() - t:.1f} s)"
                ),
            )
            for gripper, res in zip(grippers, per, strict=True):
                results["grasps"][f"{obj}/{gripper}"] = res
                say(f"{obj}/{gripper} grasps at the centroid: {res}")
            say(f"  ({time.perf_counter() - t:.1f} s)")
    if sets["trained"] is None:
        training = {
            "robot": args.robot,
            "gripper": "G0",
            "objects": list(sets["train"]),
            "views_per_object": args.views,
            "batch_size": args.batch_size,
            "learning_rate": args.learning_rate,
            "positive_weight": args.positive_weight,
            "seed": args.seed,
            **record,
        }
        trained_on = {}
    else:  # the measurements are this run's; the training, and where it ran, the card's
        training = trained_card["training"]
        trained_on = {
            "training_device": trained_card.get("training_device", trained_card.get("device"))
        }
    device = str(jax.devices()[0].device_kind)
    measured_on = {part: device for part in parts if results[part]}
    if sets["trained"] is not None:  # a part not measured again: the trained card's, as it was
        old = trained_card.get("measured", {})
        old_on = trained_card.get("measured_on", {})
        for part in PARTS:
            if part not in parts and old.get(part):
                results[part] = old[part]
                measured_on[part] = old_on.get(part, trained_card.get("device"))
    card = {
        "training": training,
        **trained_on,
        "measured": results,
        "measured_on": measured_on,
        "device": device,
        "jax_version": jax.__version__,
        "total_s": round(time.perf_counter() - t0, 1),
    }
    ggcnn.save(out, config, params, card)
    say(f"wrote {out / ggcnn.CARD_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
