"""Shared test setup: CPU only, `envs` imported before JAX starts (its XLA CPU flag), the
smoke sweep that the sweep and sharding tests share (one session run: the slowest fixture),
and a tiny push policy that the trajectory-figure and diagnosis tests share (the same
rollout program, so it compiles once).

The suite keeps one JAX persistent compilation cache in a fresh temporary folder for its
own run (removed at the end): the same programs are compiled again by subprocesses and by
runs that resume a killed one, and those compiles become cache reads. Nothing carries over
from one run of the suite to the next. Set ``JAX_COMPILATION_CACHE_DIR`` to use another.
"""

import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _SESSION_CACHE = tempfile.mkdtemp(prefix="dpadapt-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _SESSION_CACHE  # inherited by subprocesses
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
else:
    _SESSION_CACHE = None

import time  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

import envs  # noqa: E402,F401  (sets XLA_FLAGS before JAX creates its backend)


def pytest_sessionfinish(session, exitstatus):
    if _SESSION_CACHE is not None:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


def run_main(argv):
    """`benchmarks.sweep.main` on string arguments; its exit code, also from SystemExit."""
    from benchmarks.sweep import main

    try:
        return main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


@pytest.fixture(scope="session")
def smoke(tmp_path_factory):
    """The CSV of one uninterrupted ``--config smoke`` sweep on the shipped policies."""
    out = tmp_path_factory.mktemp("sweep") / "smoke.csv"
    t0 = time.perf_counter()
    assert run_main(["--config", "smoke", "--out", out, "--quiet"]) == 0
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
