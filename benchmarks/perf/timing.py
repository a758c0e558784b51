"""Timing of compiled JAX programs, shared by the perf tools.

`compile_timed` lowers and compiles a jitted function (the compile time alone);
`time_compiled` times a callable's first call and then its steady state, each call waited
for with ``jax.block_until_ready``.
"""

from __future__ import annotations

import time


def compile_timed(jitted, args) -> tuple:
    """(``jitted`` lowered for ``args`` and compiled, the seconds that took)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def time_compiled(compiled, args, repeats: int, progress=None):
    """(first call and steady-state timings of ``compiled(*args)``, its last output).

    The timings: ``first_call_s`` (includes compiling when ``compiled`` is only jitted),
    ``steady_median_s`` and ``steady_min_s`` over ``repeats`` further calls, ``repeats``.
    ``progress(line)``, if given, hears when the first call starts and ends and each timed
    repeat, so a run stopped during a long compile still says where it was.
    """
    import jax
    import numpy as np

    say = progress or (lambda line: None)
    say("first call (compiles if not yet compiled) ...")
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first_s = time.perf_counter() - t0
    say(f"first call done in {first_s:.1f} s")
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
        say(f"repeat {k + 1}/{repeats}: {times[-1]:.3f} s")
    return dict(
        first_call_s=first_s,
        steady_median_s=float(np.median(times)),
        steady_min_s=float(np.min(times)),
        repeats=repeats,
    ), out
