"""XLA's CPU fusion emitters: off for the process (set in ``XLA_FLAGS`` when this module, the
first that `envs` imports, is imported), back on for programs that ask.

With the emitters on, any loop around `mjx.step` ran 30-60x slower on CPU here
(`results/physics_cpu.json`), so `envs` turns them off unless the user set the flag. jaxlib
0.10.x has the flag; 0.11.2 (the GPU hosts') aborts the process on an unknown XLA flag
("Unknown flag in XLA_FLAGS"), so nothing here touches it there.
"""

import os

from jaxlib.version import __version__ as _jaxlib_version

HAS_EMITTER_FLAG = tuple(int(p) for p in _jaxlib_version.split(".")[:2]) < (0, 11)

# The compiler options (``jax.jit(..., compiler_options=...)``) of programs without physics
# that are mostly random-number generation, such as a network's parameter initialization:
# the fusion emitters back on for them alone. The small policy's initialization compiles in
# 7.6 s with them against 15 s without (2-core CPU, jaxlib 0.10.2), to the same bits; a
# training step compiles alike and runs 15% slower, so it keeps the process's setting.
INIT_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": True} if HAS_EMITTER_FLAG else None


# On import, before JAX creates its CPU backend: off for the process, unless the user set it.
_flags = os.environ.get("XLA_FLAGS", "")
if HAS_EMITTER_FLAG and "xla_cpu_use_fusion_emitters" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_cpu_use_fusion_emitters=false").strip()
