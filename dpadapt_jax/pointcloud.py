"""Point clouds for a 3D policy: workspace crop and down-sampling to a fixed number of points.

The input is one back-projected depth image: ``points [P, 3]`` (world frame) and ``valid [P]``
(False where the ray had no return). Every function here takes one cloud, is pure JAX and
jittable (sizes such as ``n`` are static Python ints), and maps over a leading batch with
``jax.vmap``:

- `crop`: keep the points inside an axis-aligned workspace box (bounds included).
- `farthest_point_sample`: iterative farthest-point sampling (FPS) among the valid points
  on squared Euclidean distances, ties to the lowest index, starting by default at the first
  valid point, as DP3 does with pytorch3d's ``sample_farthest_points`` (whose default start
  is the cloud's first point).
- `random_sample`: ``n`` distinct valid points chosen uniformly at random (cheaper).
- `sample_points`: either of the two by name (`SAMPLERS`); `process` = crop, then sample,
  as a `PointCloudSpec` says.

The samplers return ``(indices [n] int32, sampled [n, 3], ok [n] bool)``. Slot ``k`` is ok
when ``k`` is below the number of valid points; when fewer than ``n`` points are valid, the
slots past them repeat the chosen points in order (slot ``k`` takes the point of slot
``k mod n_valid``) and are not ok. Repeated points leave a max-pooling encoder's feature as
it was, so a consumer that ignores ``ok`` still sees the same set. DP3 pads a short cloud
with zero points instead, which adds a point at the origin. With no valid point at all the
indices and points are zeros and no slot is ok.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import lax

from envs.checks import check_range

SAMPLERS = ("fps", "random")
MAX_POINTS = 8192  # PointCloudSpec.n_points upper bound

# A point already chosen by FPS: below every squared distance (>= 0), above invalid points
# (-inf), so the loop never picks it again while an unchosen valid point is left.
_CHOSEN = -1.0


def crop(points: jax.Array, valid: jax.Array, lo, hi) -> jax.Array:
    """``valid`` and inside the box ``lo <= p <= hi`` on every axis; [P] bool.

    A point with a NaN coordinate is outside (comparisons with NaN are false).
    """
    points = jnp.asarray(points)
    lo = jnp.asarray(lo, points.dtype)
    hi = jnp.asarray(hi, points.dtype)
    inside = jnp.all((points >= lo) & (points <= hi), axis=-1)
    return inside & jnp.asarray(valid, bool)


def _check_n(n) -> None:
    check_range("n", n, 1, None, integer=True)


def _squared_distances(points: jax.Array, centre: jax.Array) -> jax.Array:
    """Squared Euclidean distance of each point to ``centre``, summed x + y + z in that order
    (the numpy reference of the tests sums the same way)."""
    d = points - centre
    return d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]


def _finish(points, valid, first) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Indices, points and ok from ``first [n]``, whose first ``n_valid`` slots are the chosen
    distinct valid points: later slots cycle through those; with none valid, all zeros."""
    n = first.shape[0]
    n_valid = jnp.sum(valid.astype(jnp.int32))
    slot = jnp.arange(n, dtype=jnp.int32)
    ok = slot < n_valid
    source = jnp.where(ok, slot, slot % jnp.maximum(n_valid, 1))
    indices = jnp.where(n_valid > 0, first[source], 0).astype(jnp.int32)
    sampled = jnp.where(ok.any(), points[indices], 0.0).astype(points.dtype)
    return indices, sampled, ok


def farthest_point_sample(
    points: jax.Array, valid: jax.Array, n: int, start: int | jax.Array | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``n`` valid points by farthest-point sampling; ``(indices, sampled, ok)``.

    The first pick is ``start``, an index in [0, P) (default: the first valid point; an invalid
    ``start`` falls back to it as well). Each further pick is the valid point farthest from
    the points chosen so far, the lowest index among equals. Distances to the chosen set are
    kept as a running minimum over the ``n - 1`` steps of a `lax.fori_loop`: O(n P) work, n
    sequential steps.
    Invalid points are never chosen; with fewer than ``n`` valid points the rest of the slots
    follow the module's padding rule.
    """
    _check_n(n)
    points, valid = jnp.asarray(points), jnp.asarray(valid, bool)
    # Invalid points may hold anything (NaN from a missed ray): zero them, or a NaN distance
    # would pass through the running minimum and win the argmax.
    points = jnp.where(valid[:, None], points, 0.0)
    first_valid = jnp.argmax(valid).astype(jnp.int32)  # 0 when none is valid
    if start is None:
        start = first_valid
    start = jnp.asarray(start, jnp.int32)
    start = jnp.where(valid[start], start, first_valid)

    # Running minimum squared distance to the chosen set; invalid points at -inf.
    index = jnp.arange(points.shape[0], dtype=jnp.int32)
    dist = jnp.where(valid, _squared_distances(points, points[start]), -jnp.inf)
    dist = jnp.where(index == start, _CHOSEN, dist)
    chosen = jnp.zeros((n,), jnp.int32).at[0].set(start)

    def step(k, carry):
        dist, chosen = carry
        # The argmax as a max and a min over indices: the same pick (the lowest index of the
        # maximum), 1.6-1.9x faster on XLA's CPU backend than its variadic argmax reduction.
        pick = jnp.min(jnp.where(dist == jnp.max(dist), index, points.shape[0]))
        fresh = _squared_distances(points, points[pick])
        dist = jnp.where(index == pick, _CHOSEN, jnp.minimum(dist, fresh))
        return dist, chosen.at[k].set(pick)

    _, chosen = lax.fori_loop(1, n, step, (dist, chosen))
    return _finish(points, valid, chosen)


def random_sample(
    points: jax.Array, valid: jax.Array, n: int, key: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``n`` distinct valid points uniformly at random; ``(indices, sampled, ok)``.

    Each point draws a uniform priority (invalid points get -inf) and the ``n`` highest win
    (`lax.top_k`): every subset of ``n`` valid points is equally likely, in a random order.
    Padding as in the module's rule.
    """
    _check_n(n)
    points, valid = jnp.asarray(points), jnp.asarray(valid, bool)
    priority = jnp.where(valid, jax.random.uniform(key, valid.shape), -jnp.inf)
    m = min(n, valid.shape[0])
    _, top = lax.top_k(priority, m)
    first = jnp.zeros((n,), jnp.int32).at[:m].set(top.astype(jnp.int32))
    return _finish(points, valid, first)


def sample_points(
    points: jax.Array, valid: jax.Array, n: int, key: jax.Array, method: str = "fps"
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`farthest_point_sample` (``"fps"``, ``key`` unused: it starts at the first valid
    point) or `random_sample` (``"random"``); ``method`` is a Python string (static)."""
    if method == "fps":
        return farthest_point_sample(points, valid, n)
    if method == "random":
        return random_sample(points, valid, n, key)
    raise ValueError(f"method={method!r} is unknown: allowed {', '.join(SAMPLERS)}")


def _box(name: str, value) -> tuple[float, float, float]:
    """``value`` as a tuple of 3 finite floats, or a ValueError naming ``name``."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or len(value) != 3:
        raise ValueError(f"{name}={value!r} must be 3 numbers (x, y, z)")
    for axis, v in enumerate(value):
        check_range(f"{name}[{axis}]", v, -math.inf, math.inf)
    return tuple(float(v) for v in value)


@dataclasses.dataclass(frozen=True)
class PointCloudSpec:
    """How a depth camera's cloud becomes a policy's input; validated at construction.

    Attributes:
      n_points: points kept per cloud, 1 to `MAX_POINTS` (DP3 keeps 512 or 1024).
      sampler: one of `SAMPLERS`; ``"fps"`` as DP3.
      box_lo, box_hi: corners of the workspace box in the world frame (metres), lower below
        upper on each axis. The defaults hold the table in front of the robot (table top at
        z = 0, robot base at the origin, +x away from it) from just below the top to 0.5 m
        above it: the table plane is kept (a ``box_lo`` z above 0 drops it).
    """

    n_points: int = 512
    sampler: str = "fps"
    box_lo: tuple[float, float, float] = (0.0, -0.45, -0.01)
    box_hi: tuple[float, float, float] = (0.85, 0.45, 0.5)

    def __post_init__(self):
        check_range("n_points", self.n_points, 1, MAX_POINTS, integer=True)
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler={self.sampler!r} is unknown: allowed {', '.join(SAMPLERS)}")
        lo, hi = _box("box_lo", self.box_lo), _box("box_hi", self.box_hi)
        for axis in range(3):
            check_range(
                f"box_hi[{axis}]", hi[axis], lo[axis], None, low_open=True, rule="box_lo < box_hi"
            )
        object.__setattr__(self, "box_lo", lo)  # lists become tuples: the spec stays hashable
        object.__setattr__(self, "box_hi", hi)


def process(
    spec: PointCloudSpec, points: jax.Array, valid: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One cloud cropped to ``spec``'s box and sampled to ``spec.n_points``: ``(cloud [n, 3],
    ok [n])``. ``spec`` is static (pass it with ``functools.partial`` or as a static jit
    argument); ``key`` feeds the random sampler only."""
    kept = crop(points, valid, spec.box_lo, spec.box_hi)
    _, cloud, ok = sample_points(points, kept, spec.n_points, key, spec.sampler)
    return cloud, ok
