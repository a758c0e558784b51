"""Throughput of the chunk projection QP (compile and steady state timed separately).

    python -m benchmarks.projection_bench --out results/projection_cpu.json \
        [--batch 1024 4096] [--repeats 10] [--ta 8] [--seed 0]

Problems come from `dpadapt_jax.projection.random_problems` (chunks near a surface, each
constraint on with probability 1/2). For each batch size it times one jitted, vmapped
`project_chunk`: cold start, and warm-started from the solution of the same chunks
perturbed by 10% (as between successive DDIM steps). The "DDIM vs DDIM + projection" timing
is not here: it needs the sampler (dpadapt_jax.diffusion) and belongs with it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time


def _git_sha() -> str | None:
    """``$DPADAPT_GIT_SHA`` if set (a copied tree whose .git may be stale), else HEAD's sha."""
    if os.environ.get("DPADAPT_GIT_SHA"):
        return os.environ["DPADAPT_GIT_SHA"]
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def time_compiled(compiled, args, repeats: int):
    """(first call and steady-state timings of ``compiled(*args)``, its last output)."""
    import jax
    import numpy as np

    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return dict(
        first_call_s=first_s,
        steady_median_s=float(np.median(times)),
        steady_min_s=float(np.min(times)),
        repeats=repeats,
    ), out


def _time(fn, args, repeats: int) -> dict:
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    timing, out = time_compiled(compiled, args, repeats)
    return dict(compile_s=compile_s, **timing), out


def _summary(stats) -> dict:
    import numpy as np

    s = {k: np.asarray(v) for k, v in dataclasses.asdict(stats).items()}
    ok = ~s["infeasible"]
    return dict(
        iterations_mean=float(s["iterations"].mean()),
        iterations_max=int(s["iterations"].max()),
        converged_rate=float(s["converged"].mean()),
        polished_dims_mean=float(s["num_polished_dims"].mean()),
        infeasible=int((~ok).sum()),
        fallback_used=int(s["fallback_used"].sum()),
        max_violation_feasible=float(s["max_violation"][ok].max(initial=0.0)),
    )


def run(batches: list[int], repeats: int, ta: int, seed: int) -> dict:
    """Measures the projection at each batch size; returns the JSON-ready record."""
    from importlib.metadata import version

    import jax

    from dpadapt_jax import projection as proj

    settings = proj.default_settings()

    def cold(problem):
        return proj.project_chunk(problem, settings)

    def warm(problem, start):
        return proj.project_chunk(problem, settings, start)

    rows = []
    for batch in batches:
        key_problems, key_noise = jax.random.split(jax.random.PRNGKey(seed + batch))
        problems = proj.random_problems(key_problems, batch, ta)
        timing, result = _time(jax.vmap(cold), (problems,), repeats)
        rows.append(
            dict(batch=batch, start="cold", **timing, **_summary(result.stats))
            | dict(solves_per_s=batch / timing["steady_median_s"])
        )
        noise = 1.0 + 0.1 * jax.random.normal(key_noise, problems.delta.shape)
        perturbed = problems.replace(delta=problems.delta * noise)
        timing, result = _time(jax.vmap(warm), (perturbed, result.warm_start), repeats)
        rows.append(
            dict(batch=batch, start="warm", **timing, **_summary(result.stats))
            | dict(solves_per_s=batch / timing["steady_median_s"])
        )
        print(
            f"batch {batch}: cold {rows[-2]['solves_per_s']:,.0f} solves/s "
            f"(compile {rows[-2]['compile_s']:.1f} s), warm {rows[-1]['solves_per_s']:,.0f}",
            flush=True,
        )
    device = jax.devices()[0]
    return dict(
        benchmark="projection_qp",
        ta=ta,
        seed=seed,
        settings=dataclasses.asdict(settings),
        rows=rows,
        device=f"{device.platform}:{device.device_kind}",
        device_count=jax.device_count(),
        cpu_count=os.cpu_count(),
        load_average_1min=os.getloadavg()[0],  # shared machines: other jobs slow the timings
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        jax_version=jax.__version__,
        jaxlib_version=version("jaxlib"),
        jaxopt_version=version("jaxopt"),
        python=platform.python_version(),
        git_sha=_git_sha(),
        time_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        not_measured="DDIM vs DDIM + projection: needs the sampler (dpadapt_jax.diffusion)",
    )


def _write_atomic(path: str, record: dict):
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(record, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks.projection_bench", description=__doc__)
    parser.add_argument("--out", default="results/projection_cpu.json")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 4096])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--ta", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if min(args.batch) < 1 or args.repeats < 1 or args.ta < 1:
        parser.error("--batch, --repeats and --ta must be >= 1")
    record = run(args.batch, args.repeats, args.ta, args.seed)
    _write_atomic(args.out, record)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
