"""Shared test setup: CPU only, `envs` imported before JAX starts (its XLA CPU flag), the
smoke sweep that the sweep and sharding tests share (one session run: the slowest fixture),
and a tiny push policy that the trajectory-figure and diagnosis tests share (the same
rollout program, so it compiles once).

The suite keeps one JAX persistent compilation cache in a fresh temporary folder for its
own run (removed at the end): the same programs are compiled again by subprocesses and by
runs that resume a killed one, and those compiles become cache reads. Nothing carries over
from one run of the suite to the next. Set ``JAX_COMPILATION_CACHE_DIR`` to use another.

Under pytest-xdist (``-n 2``, the README's command) each worker gets its own cache folder
inside that one (JAX writes cache files without a lock, so two processes must not share a
folder), and the tests are grouped so that no expensive fixture runs twice: a test file
stays on one worker, and the files that share a session fixture (``smoke``,
``tiny_push_policy``) form one group. The groups go out slowest first (`SLOW_FIRST`), so the
workers finish close together.
"""

import math
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# XLA's CPU backend without LLVM's optimization passes, for the suite's process and the
# subprocesses it starts (unless XLA_FLAGS already names the option): the suite compiles
# hundreds of programs and runs each for a few steps, so the compiles dominate. On 2 cores
# this took test_mjx_batch from 59 to 50 s and the per-kind sweep test from 251 to 193 s.
# Training is the exception (hundreds of steps of one program): `run_time_env` gives its
# subprocesses the backend's own optimization back.
# The xdist workers inherit the controller's XLA_FLAGS, flag included: the marker variable
# tells them (and `run_time_env`) that the suite added it.
_NO_OPT = "--xla_backend_optimization_level=0"
_ADDED = "DPADAPT_TESTS_ADDED_OPT_LEVEL"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _NO_OPT).strip()
    os.environ[_ADDED] = "1"
_OWN_OPT_LEVEL = os.environ.get(_ADDED) == "1"
_SESSION_CACHE = None  # the folder this process made, removed when its session ends
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # a plain run, or the xdist controller
    _SESSION_CACHE = tempfile.mkdtemp(prefix="dpadapt-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _SESSION_CACHE  # inherited by subprocesses
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
if "PYTEST_XDIST_WORKER" in os.environ:  # a worker: its own folder inside the run's
    _base, _worker = os.environ["JAX_COMPILATION_CACHE_DIR"], os.environ["PYTEST_XDIST_WORKER"]
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(_base, _worker)

import time  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

import envs  # noqa: E402,F401  (sets XLA_FLAGS before JAX creates its backend)

# Session fixtures shared across files, and the groups sent out first: the two slowest
# fixtures of the suite (the smoke sweep, 140-200 s to set up on 2 cores; the throughput
# record, 200-310 s), then the push policy's group, which holds two files.
SHARED_FIXTURES = ("smoke", "tiny_push_policy")
SLOW_FIRST = ("smoke", "test_throughput.py", "tiny_push_policy", "test_rollout.py", "push_expert")
# Files that compile the same programs (the in-process program cache of `envs.unroll` shares
# them only within one worker): the push expert of test_experts, test_collect's runs and the
# collection that test_vision trains from.
SHARED_PROGRAMS = {
    "test_collect.py": "push_expert",
    "test_experts.py": "push_expert",
    "test_vision.py": "push_expert",
}


def pytest_sessionfinish(session, exitstatus):
    if _SESSION_CACHE is not None:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """One xdist group per file, merged where files share a session fixture or compiled
    programs; slow groups first."""
    shared = dict(SHARED_PROGRAMS)
    for item in items:
        for name in SHARED_FIXTURES:
            if name in item.fixturenames:
                shared.setdefault(item.path.name, name)
    group = {}
    for item in items:
        group[item] = shared.get(item.path.name, item.path.name)
        item.add_marker(pytest.mark.xdist_group(group[item]))
    if config.getoption("numprocesses", None):
        rank = {name: i for i, name in enumerate(SLOW_FIRST)}
        items.sort(key=lambda item: rank.get(group[item], len(rank)))  # stable: keeps order


# float32's unit roundoff: one rounded operation is off by at most this fraction. Tests that
# compare two separately compiled programs derive their tolerance from it (the computation's
# length and magnitudes), as XLA may order a program's sums differently on another CPU.
F32_ROUNDOFF = 2.0**-24


def positive(value) -> bool:
    """A finite, positive int or float (a measured rate or time in a written record)."""
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def run_time_env(tag: str) -> dict[str, str]:
    """The environment of a subprocess whose time is run time, not compiles (a training run):
    XLA's optimization passes as the backend sets them (the flag this suite added is dropped;
    one that XLA_FLAGS named before the suite started stays), and a compilation cache folder
    ``tag`` of its own inside this process's (other flags, other programs). On 2 cores
    tests/test_train.py took 445 s with its training in-process without the passes and 130 s
    with it in such a subprocess."""
    env = dict(os.environ)
    if _OWN_OPT_LEVEL:
        env["XLA_FLAGS"] = " ".join(f for f in env["XLA_FLAGS"].split() if f != _NO_OPT)
        del env[_ADDED]
    env["JAX_COMPILATION_CACHE_DIR"] = os.path.join(env["JAX_COMPILATION_CACHE_DIR"], tag)
    return env


def run_main(argv):
    """`benchmarks.sweep.main` on string arguments; its exit code, also from SystemExit."""
    from benchmarks.sweep import main

    try:
        return main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
SMOKE_LOG: list[str] = []  # the smoke sweep's progress lines, and "compile NAME" for each compile


@pytest.fixture(scope="session")
def smoke(tmp_path_factory):
    """The CSV of one uninterrupted ``--config smoke`` sweep on the shipped policies.

    Its progress lines and, in order among them, one ``compile NAME`` line for each
    program XLA compiled (or read from the cache) go to `SMOKE_LOG`."""
    import contextlib
    import io

    import jax

    out = tmp_path_factory.mktemp("sweep") / "smoke.csv"
    stream = io.StringIO()

    def on_compile(event, seconds, **kwargs):
        if event == COMPILE_EVENT:
            print(f"compile {kwargs.get('fun_name')}", file=stream)

    t0 = time.perf_counter()
    jax.monitoring.register_event_duration_secs_listener(on_compile)
    try:
        with contextlib.redirect_stderr(stream):
            assert run_main(["--config", "smoke", "--out", out]) == 0
    finally:
        jax.monitoring.unregister_event_duration_listener(on_compile)
        SMOKE_LOG[:] = stream.getvalue().splitlines()
    print(f"\nsmoke sweep: {time.perf_counter() - t0:.1f} s")
    return out


@pytest.fixture(scope="session")
def tiny_push_policy(tmp_path_factory):
    """A push diffusion policy of the tiny preset trained for 20 steps (plumbing only)."""
    from benchmarks import train

    root = tmp_path_factory.mktemp("policy")
    data = Path(__file__).resolve().parents[1] / "results" / "datasets" / "push_g0"
    argv = ["--task", "push", "--data", data, "--out", root / "run", "--config", "tiny"]
    argv += ["--steps", "20", "--export", root / "policy", "--no-progress"]
    assert train.main([str(a) for a in argv]) == 0
    return root / "policy"
