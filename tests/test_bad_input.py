"""Bad input to every entry point: exit code 2, one line on stderr, nothing written or compiled.

Every case calls an entry point's ``main(argv)`` in this process (catching SystemExit, stderr
through capsys) and asserts the contract of docs/design.md section 2: exit code 2, exactly one
non-empty line on stderr that names the flag or field, no file created or changed in the
test's temporary folder (nor in the shared fixtures), and no XLA compile (jax.monitoring's
compile events). The inputs: for every numeric flag 0 where it is invalid, a negative value,
NaN, infinity and a huge value; for every output path a directory where a file is expected,
a path under a regular file, a read-only folder (chmod 0o555; skipped as root, which ignores
permissions) and a missing parent where that is an error; damaged checkpoints (weight files
truncated or overwritten with random bytes). Last, a multi-host sweep with a bad ``--task``
and a coordinator nobody answers exits at once (a subprocess: it would otherwise wait).
"""

import functools
import importlib
import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
POLICIES = REPO / "results" / "policies"
DATASETS = REPO / "results" / "datasets"
COMPILE_EVENTS = (
    "/jax/core/compile/backend_compile_duration",
    "/jax/compilation_cache/compile_requests_use_cache",
)
AS_ROOT = os.geteuid() == 0
HUGE = str(10**30)
INT_BAD = ("-1", "nan", "inf", HUGE)  # and "0" where 0 is invalid
FLOAT_BAD = ("-1", "nan", "inf", "1e30")
COORDINATOR = "192.0.2.1:8476"  # TEST-NET-1: nothing answers there
ENTRY = {
    "sweep": "benchmarks.sweep",
    "collect": "benchmarks.collect",
    "train": "benchmarks.train",
    "report": "benchmarks.report",
    "plot_trajectory": "benchmarks.tools.plot_trajectory",
    "attach_states": "benchmarks.tools.attach_states",
    "vision_throughput": "benchmarks.perf.vision_throughput",
}
# Valid arguments of each entry point (outputs in the test's folder); a case replaces some.
# A flag maps to its value, None for a switch; "" is the positional argument.
BASE = {
    "sweep": {
        "--config": "smoke",
        "--methods": "bc",
        "--bc-checkpoint": str(POLICIES / "pick_place" / "bc"),
        "--out": "{tmp}/out/sweep.csv",
    },
    "collect": {
        "--task": "push",
        "--robot": "franka",
        "--gripper": "G0",
        "--episodes": "2",
        "--out": "{tmp}/out/data",
        "--no-progress": None,
    },
    "train": {
        "--task": "two_mode_lines",
        "--data": "{lines}",
        "--out": "{tmp}/out/run",
        "--config": "tiny",
        "--no-progress": None,
    },
    "report": {"": "{csv}"},
    "plot_trajectory": {
        "--task": "push",
        "--gripper": "G1",
        "--policy": str(POLICIES / "push" / "diffusion"),
        "--max-steps": "8",
        "--out": "{tmp}/out/plot.png",
    },
    "attach_states": {"--no-progress": None},  # every case names its --data
    "vision_throughput": {
        "--task": "pick_place",
        "--state-checkpoint": str(POLICIES / "pick_place" / "diffusion"),
        "--vision-checkpoint": str(POLICIES / "pick_place" / "dp3"),
        "--out": "{tmp}/out/record.json",
    },
}
DAMAGED = ("ema_params cannot be read",)  # the message of a damaged checkpoint
MULTIHOST = {"--coordinator": COORDINATOR, "--num-processes": "2", "--process-id": "0"}


def _case(entry, name, changes, expect, needs=()):
    return pytest.param(entry, changes, expect, needs, id=f"{entry}:{name}")


def _numbers(entry, flag, bad, expect=None, extra=None, zero=True):
    """One case per bad value of a numeric flag (0 first where it is invalid)."""
    values = ("0", *bad) if zero else bad
    return [
        _case(entry, f"{flag}={v}", {**(extra or {}), flag: v}, expect or flag.lstrip("-"))
        for v in values
    ]


def _outputs(entry, flag, kind, extra=None):
    """An output path that is a directory, under a regular file, in a read-only folder."""
    extra = extra or {}
    return [
        _case(entry, f"{flag} is a directory", {**extra, flag: "{taken}" + kind}, flag),
        _case(entry, f"{flag} under a file", {**extra, flag: "{file}/x" + kind}, flag),
        _case(entry, f"{flag} read-only", {**extra, flag: "{ro}/x" + kind}, flag, ("ro",)),
    ]


CASES = [
    # benchmarks.sweep
    *_numbers("sweep", "--episodes", INT_BAD),
    *_numbers("sweep", "--seed", INT_BAD, zero=False),
    *_numbers("sweep", "--max-steps", INT_BAD),
    *_numbers("sweep", "--batch", INT_BAD),
    _case("sweep", "--batch over the CPU's bound", {"--batch": "161"}, "on CPU allowed 1 to 160"),
    *_numbers("sweep", "--devices", INT_BAD),
    *_numbers("sweep", "--platform-h", FLOAT_BAD, "platform_h"),
    *_numbers("sweep", "--num-processes", INT_BAD, extra=MULTIHOST),
    *_numbers(
        "sweep", "--process-id", ("-1", "2", "nan", "inf", HUGE), extra=MULTIHOST, zero=False
    ),
    *[
        _case("sweep", f"--coordinator {c}", {**MULTIHOST, "--coordinator": c}, "--coordinator")
        for c in ("nohost", ":8476", "host:0", "host:-1", "host:65536", "host:nan", f"h:{HUGE}")
    ],
    _case("sweep", "coordinator alone", {"--coordinator": COORDINATOR}, "--num-processes"),
    _case("sweep", "process count alone", {"--num-processes": "2"}, "--coordinator"),
    _case("sweep", "--option tilt_map=2", {"--task": "pour", "--option": "tilt_map=2"}, "tilt_map"),
    *[
        _case("sweep", f"--grid {g}", {"--grid": g}, e)
        for g, e in (
            ("tcp_offset=0", "tcp_offset"),
            ("tcp_offset=-1", "tcp_offset"),
            ("tcp_offset=nan", "tcp_offset"),
            ("tcp_offset=inf", "tcp_offset"),
            ("tcp_offset=1e30", "tcp_offset"),
            ("max_opening=0.06:0.12:0", "count"),
            ("max_opening=0.06:0.12:-1", "count"),
            (f"max_opening=0.06:0.12:{HUGE}", "count"),
            ("tcp_offset=0.1:0.1000001:3", "tcp_offset"),
        )
    ],
    *_outputs("sweep", "--out", ".csv"),
    _case("sweep", "--out not a csv", {"--out": "{tmp}/out.txt"}, "--out"),
    *[
        _case(
            "sweep",
            f"{what} policy",
            {"--bc-checkpoint": "{" + what + "_bc}"},
            ("--bc-checkpoint", *DAMAGED),
        )
        for what in ("truncated", "random")
    ],
    _case("sweep", "NaN weights", {"--bc-checkpoint": "{nan_bc}"}, ("--bc", "ema_params")),
    *[
        _case(
            "sweep",
            f"{what} diffusion",
            {"--methods": "dp", "--checkpoint": "{" + what + "_dp}"},
            ("--checkpoint", *DAMAGED),
        )
        for what in ("truncated", "random")
    ],  # fmt: skip
    # benchmarks.collect
    *_numbers("collect", "--episodes", INT_BAD),
    *_numbers("collect", "--seed", INT_BAD, zero=False),
    *_numbers("collect", "--tail", INT_BAD, zero=False),
    *_numbers("collect", "--batch-size", INT_BAD),
    *[
        _case("collect", f"--option {o}", {"--task": "pick_place", "--option": o}, o.split("=")[0])
        for o in (
            "platform_h=0",
            "platform_h=-1",
            "platform_h=NaN",
            "platform_h=Infinity",
            "platform_h=1e30",
            "max_steps=0",
            f"max_steps={HUGE}",
        )
    ],  # fmt: skip
    _case("collect", "--out is a file", {"--out": "{file}"}, "--out"),
    _case("collect", "--out under a file", {"--out": "{file}/data"}, "--out"),
    _case("collect", "--out holds files", {"--out": "{tmp}"}, "--out"),
    _case("collect", "--out read-only", {"--out": "{ro}/data"}, "--out", ("ro",)),
    # benchmarks.train
    *_numbers("train", "--steps", INT_BAD),
    *_numbers("train", "--seed", INT_BAD, zero=False),
    *_numbers("train", "--batch-size", INT_BAD),
    *_numbers("train", "--learning-rate", FLOAT_BAD),
    *_numbers("train", "--tilt-noise-deg", ("-1", "nan", "inf", "6"), zero=False),
    *_numbers("train", "--checkpoint-every", INT_BAD),
    *_numbers("train", "--devices", INT_BAD),
    *_numbers("train", "--points", INT_BAD, extra={"--observation": "pointcloud"}),
    *[
        _case("train", f"--camera-size {c}", {"--observation": "pointcloud", "--camera-size": c}, e)
        for c, e in (
            ("0x0", "width"),
            ("-1x84", "--camera-size"),
            ("nanxnan", "--camera-size"),
            (f"{HUGE}x84", "width"),
        )
    ],  # fmt: skip
    _case("train", "--out is a file", {"--out": "{file}"}, "--out"),
    _case("train", "--out under a file", {"--out": "{file}/run"}, "--out"),
    _case("train", "--out under /proc", {"--out": "/proc/dpadapt_jax_run"}, "--out", ("proc",)),
    _case("train", "--out read-only", {"--out": "{ro}/run"}, "--out", ("ro",)),
    _case("train", "--out damaged checkpoint", {"--out": "{damaged_run}"}, ("--out", "cannot be")),
    _case("train", "--export exists", {"--export": "{taken}"}, "--export"),
    _case("train", "--export under a file", {"--export": "{file}/policy"}, "--export"),
    _case("train", "--export read-only", {"--export": "{ro}/policy"}, "--export", ("ro",)),
    _case("train", "--export is --out", {"--export": "{tmp}/out/run"}, "--export"),
    # benchmarks.report (the .md and .png go beside the CSV)
    _case("report", "csv is a directory", {"": "{taken}.csv"}, "is a directory"),
    _case("report", "csv under a file", {"": "{file}/sweep.csv"}, "does not exist"),
    _case("report", "csv's folder missing", {"": "{tmp}/missing/sweep.csv"}, "does not exist"),
    _case("report", ".md is a directory", {"": "{md_taken}"}, "report's output"),
    _case("report", "read-only folder", {"": "{ro_csv}"}, "report's output", ("ro",)),
    # benchmarks.tools.plot_trajectory
    *_numbers("plot_trajectory", "--seed", INT_BAD, zero=False),
    *_numbers("plot_trajectory", "--episode", INT_BAD, zero=False),
    *_numbers("plot_trajectory", "--max-steps", INT_BAD, "max"),
    *_outputs("plot_trajectory", "--out", ".png"),
    *_outputs("plot_trajectory", "--video", ".mp4"),
    *[
        _case(
            "plot_trajectory",
            f"{what} policy",
            {"--policy": "{" + what + "_push}"},
            ("--policy", *DAMAGED),
        )
        for what in ("truncated", "random")
    ],
    # benchmarks.tools.attach_states (writes states.npz and meta.json into --data)
    _case("attach_states", "--data missing", {"--data": "{tmp}/missing/data"}, "does not exist"),
    _case("attach_states", "--data is a file", {"--data": "{file}"}, "is a file"),
    _case("attach_states", "--data under a file", {"--data": "{file}/data"}, "does not exist"),
    _case("attach_states", "no recorded collection", {"--data": "{lines}"}, "lacks"),
    _case("attach_states", "--data read-only", {"--data": "{ro_push}"}, "--data", ("ro",)),
    *[
        _case("attach_states", f"meta {key}={value}", {"--data": f"{{push_{key}_{i}}}"}, key)
        for key, values in (("episodes_run", (0, -1, 10**30)), ("seed", (-1, 10**30)))
        for i, value in enumerate(values)
    ],
    # benchmarks.perf.vision_throughput
    *_numbers("vision_throughput", "--batch", INT_BAD),
    *_numbers("vision_throughput", "--chunks", INT_BAD),
    *_numbers("vision_throughput", "--repeats", INT_BAD),
    _case("vision_throughput", "unknown task", {"--task": "fly"}, "--task"),
    _case("vision_throughput", "unknown robot", {"--robot": "ur5"}, "--robot"),
    *_outputs("vision_throughput", "--out", ".json"),
    _case(
        "vision_throughput",
        "state policy as vision",
        {"--vision-checkpoint": str(POLICIES / "pick_place" / "diffusion")},
        "--vision-checkpoint",
    ),
    *[
        _case(
            "vision_throughput",
            f"{what} policy",
            {"--state-checkpoint": "{" + what + "_dp}"},
            ("--state-checkpoint", *DAMAGED),
        )
        for what in ("truncated", "random")
    ],  # fmt: skip
]
META_VALUES = {"episodes_run": (0, -1, 10**30), "seed": (-1, 10**30)}  # as in CASES


def _damage(policy: Path, how: str, seed: int = 0) -> None:
    """Truncates (to half) or overwrites with random bytes every weight file of ``policy``, or
    (``nan``) sets 64 bytes inside its largest one to 0xFF (float32 NaNs)."""
    rng = np.random.default_rng(seed)
    files = sorted(p for p in policy.rglob("ema_params/**/d/*") if p.is_file())
    assert files, policy
    if how == "nan":
        path = max(files, key=lambda p: p.stat().st_size)
        data = bytearray(path.read_bytes())
        data[len(data) // 5 : len(data) // 5 + 64] = b"\xff" * 64
        path.write_bytes(bytes(data))
        return
    for path in files:
        data = path.read_bytes()
        if how == "truncated":
            path.write_bytes(data[: len(data) // 2])
        else:
            path.write_bytes(rng.integers(0, 256, len(data), dtype=np.uint8).tobytes())


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """Inputs the cases share (none is written by them: each test checks): a training
    dataset, copies of shipped policies with damaged weights, a run whose checkpoint is
    damaged, and a dataset without states whose meta.json records impossible numbers."""
    from dpadapt_jax import checkpoint
    from dpadapt_jax import config as cfg
    from dpadapt_jax import normalizer as nz
    from dpadapt_jax.data import load_dataset, save_dataset, two_mode_line_dataset
    from dpadapt_jax.train import make_train_state

    root = tmp_path_factory.mktemp("shared")
    places = {}
    obs, action, ends, meta = two_mode_line_dataset(num_episodes=4)
    places["lines"] = save_dataset(root / "lines", obs, action, ends, meta)
    for what in ("truncated", "random"):
        for key, source in (("dp", "pick_place/diffusion"), ("bc", "pick_place/bc")):
            places[f"{what}_{key}"] = shutil.copytree(POLICIES / source, root / f"{what}_{key}")
            _damage(places[f"{what}_{key}"], what)
        places[f"{what}_push"] = shutil.copytree(POLICIES / "push/diffusion", root / f"{what}_p")
        _damage(places[f"{what}_push"], what)
    places["nan_bc"] = shutil.copytree(POLICIES / "pick_place/bc", root / "nan_bc")
    _damage(places["nan_bc"], "nan")
    # A run of benchmarks.train's base arguments whose checkpoint lost its weights (zeros
    # saved without compiling anything, then truncated).
    policy = cfg.policy_config("tiny", obs_dim=obs.shape[1], action_dim=action.shape[1])
    train = cfg.train_config("tiny", seed=0)
    shapes = jax.eval_shape(functools.partial(make_train_state, policy, train))
    state = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    info = {"sha256": load_dataset(places["lines"]).fingerprint}
    places["damaged_run"] = root / "damaged_run"
    checkpoint.save(places["damaged_run"], state, policy, train, nz.fit_policy(obs, action), info)
    _damage(places["damaged_run"], "truncated")
    # attach_states inputs: push_g0 (no states) with impossible recorded numbers
    push = load_dataset(DATASETS / "push_g0")
    for key, values in META_VALUES.items():
        for i, value in enumerate(values):
            name = f"push_{key}_{i}"
            meta = {**push.meta, key: value}
            places[name] = save_dataset(root / name, push.obs, push.action, push.episode_ends, meta)
    places["ro_push"] = shutil.copytree(DATASETS / "push_g0", root / "ro_push")
    places["ro_push"].chmod(0o555)
    yield {name: str(path) for name, path in places.items()}, root
    places["ro_push"].chmod(0o755)


def _folder(tmp_path: Path) -> dict[str, str]:
    """The test's own places: a file, taken names (directories), a sweep CSV, a read-only
    folder (with a CSV in it)."""
    from benchmarks import report

    (tmp_path / "file").write_text("a regular file\n")
    for suffix in ("", ".csv", ".png", ".mp4", ".json"):
        (tmp_path / f"taken{suffix}").mkdir()
    row = {f: "0" for f in report.FIELDS}
    row.update(task="pick_place", robot="franka", object="block", platform_h="0.0900")
    row.update(gripper="G0", tcp_offset="0.1034", max_opening="0.0800", method="dp")
    row.update(episodes="2", successes="1", success_rate="0.5000", ci_low="0.0945")
    row.update(ci_high="0.9055", missed_grasp="1", checkpoint="p@1", wall_s="1.0")
    text = report.csv_text([row])
    for name in ("sweep.csv", "md_taken.csv"):
        (tmp_path / name).write_text(text)
    (tmp_path / "md_taken.md").mkdir()
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "sweep.csv").write_text(text)
    ro.chmod(0o555)
    return {
        "tmp": str(tmp_path),
        "file": str(tmp_path / "file"),
        "taken": str(tmp_path / "taken"),
        "csv": str(tmp_path / "sweep.csv"),
        "md_taken": str(tmp_path / "md_taken.csv"),
        "ro": str(ro),
        "ro_csv": str(ro / "sweep.csv"),
    }


def _snapshot(*roots: Path) -> dict:
    """Every path under ``roots``: kind, size, inode, mtime and mode (a write changes one)."""
    seen = {}
    for root in roots:
        for path in root.rglob("*"):
            st = path.lstat()
            seen[str(path)] = (stat.S_IFMT(st.st_mode), st.st_size, st.st_ino, st.st_mtime_ns)
    return seen


@pytest.fixture(scope="module")
def compiles():
    """The compile events (and their count) seen while it is active."""
    seen = []

    def on_event(event, **kwargs):
        if event in COMPILE_EVENTS:
            seen.append(event)

    def on_duration(event, duration, **kwargs):
        if event in COMPILE_EVENTS:
            seen.append(event)

    jax.monitoring.register_event_listener(on_event)
    jax.monitoring.register_event_duration_secs_listener(on_duration)
    yield seen
    jax.monitoring.unregister_event_listener(on_event)
    jax.monitoring.unregister_event_duration_listener(on_duration)


def _argv(entry: str, changes: dict, places: dict) -> list[str]:
    argv = []
    for flag, value in {**BASE[entry], **changes}.items():
        if flag:
            argv.append(flag)
        if value is not None:
            argv.append(value.format(**places))
    return argv


@pytest.mark.parametrize("entry, changes, expect, needs", CASES)
def test_bad_input_is_one_line_exit_2_no_file_no_compile(
    entry, changes, expect, needs, shared, compiles, tmp_path, capsys
):
    if "ro" in needs and AS_ROOT:
        pytest.skip("root ignores permissions: a read-only folder is writable to it")
    if "proc" in needs and not Path("/proc/self").is_dir():
        pytest.skip("no /proc here")
    places, shared_root = shared
    try:
        places = {**places, **_folder(tmp_path)}
        argv = _argv(entry, changes, places)
        main = importlib.import_module(ENTRY[entry]).main
        capsys.readouterr()
        before = _snapshot(tmp_path, shared_root)
        compiled = len(compiles)
        try:
            code = main(argv)
        except SystemExit as exit_:
            code = exit_.code
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].strip() and err.endswith("\n"), err
        for part in (expect,) if isinstance(expect, str) else expect:
            assert part in lines[0], (part, lines[0])
        assert compiles[compiled:] == [], f"compiled while refusing {argv}"
        assert _snapshot(tmp_path, shared_root) == before
    finally:
        if (tmp_path / "ro").exists():
            (tmp_path / "ro").chmod(0o755)  # so that pytest can remove the folder


def test_multi_host_sweep_refuses_a_bad_task_before_joining_its_coordinator(tmp_path):
    # Process 0 of 2 would host the coordinator and wait for process 1 (minutes).
    argv = ["--coordinator", COORDINATOR, "--num-processes", "2", "--process-id", "0"]
    argv += ["--task", "fly", "--out", str(tmp_path / "sweep.csv")]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.sweep", *argv],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    took = time.perf_counter() - t0
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [
        "benchmarks.sweep: error: unknown --task 'fly'; known: pick_place, push, pour"
    ], done.stderr
    assert not list(tmp_path.iterdir())
    print(f"\nrefused in {took:.1f} s")


def test_the_battery_covers_every_entry_point():
    assert {p.values[0] for p in CASES} == set(ENTRY)
    assert json.dumps(BASE)  # plain strings only
