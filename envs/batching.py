"""Batching: many gripper geometries as one `mjx.Model`, and one map over batch axes.

`batch_models` follows docs/design.md section 3: compile each configuration with C MuJoCo (so
inertia, ``geom_rbound`` and ``geom_aabb`` stay consistent), `mjx.put_model` each, stack the
array leaves that differ, and require the static (numpy) leaves to be identical. The one
static leaf that legitimately differs, ``_impl.geom_rbound_hfield`` (used only by height-field
collisions, absent here), is set to the elementwise maximum across the batch; keyframes
(static, never read by the physics) are zeroed.

`initial_data` makes the batch's starting `mjx.Data` from the C models (keyframe ``home`` +
`mj_forward`). `batched` maps a function over a leading batch axis with `jax.vmap` or
`jax.lax.map` (a loop over the batch). vmap over MJX envs on CPU was once measured 100-200x
slower than lax.map (docs/design.md section 11); the cause was XLA's CPU fusion emitters,
which `envs` switches off on import, after which vmap was as fast as or faster than lax.map
on CPU too (`results/physics_cpu.json`). So the default is vmap everywhere; ``mode="map"``
(or the environment variable ``DPADAPT_BATCH_MODE=map``) selects the loop, e.g. to bound
memory. Both paths are tested to agree. `call_in_batches` calls a compiled function on a long
batch in pieces of one shape (one compile), where a CPU batch must stay small.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import mujoco
import numpy as np
from mujoco import mjx

from envs.physics import EPISODE_AXIS

# Keyframes are static in mjx.Model but never read by the physics; configurations differ
# there (e.g. the open finger width), so a batch drops them: make starting data with
# `initial_data` from the C models instead.
_KEYFRAME_FIELDS = (
    "key_time",
    "key_qpos",
    "key_qvel",
    "key_act",
    "key_mpos",
    "key_mquat",
    "key_ctrl",
)


def _drop_keyframes(models: list[mjx.Model]) -> list[mjx.Model]:
    out = []
    for m in models:
        fields = {f: np.zeros_like(getattr(m, f)) for f in _KEYFRAME_FIELDS if hasattr(m, f)}
        out.append(m.replace(**fields))
    return out


def _fix_hfield_rbound(models: list[mjx.Model]) -> list[mjx.Model]:
    impls = [m._impl for m in models]
    if not all(hasattr(i, "geom_rbound_hfield") for i in impls):
        return models
    rb = np.max(np.stack([np.asarray(i.geom_rbound_hfield) for i in impls]), axis=0)
    return [
        m.replace(_impl=i.replace(geom_rbound_hfield=rb))
        for m, i in zip(models, impls, strict=False)
    ]


def _static_differences(a: mjx.Model, b: mjx.Model) -> list[str]:
    """Names of numpy (static) fields that differ between two models, for error messages."""
    out = []

    def walk(x, y, prefix):
        for name in getattr(x, "__dataclass_fields__", {}):
            vx, vy = getattr(x, name), getattr(y, name)
            if isinstance(vx, np.ndarray):
                if vx.shape != np.shape(vy) or not np.array_equal(vx, vy, equal_nan=True):
                    out.append(prefix + name)
            elif hasattr(vx, "__dataclass_fields__") and not isinstance(vx, jax.Array):
                walk(vx, vy, prefix + name + ".")
            elif not isinstance(vx, jax.Array):
                try:
                    same = bool(vx == vy)
                except (ValueError, TypeError):
                    same = False
                if not same:
                    out.append(prefix + name)

    walk(a, b, "")
    return out


def batch_models(
    models: Sequence[mujoco.MjModel], impl: str = "jax"
) -> tuple[mjx.Model, mjx.Model]:
    """Stacks models of one structure into a batched `mjx.Model` and its ``in_axes``.

    Args:
      models: G compiled models that differ only in array values (sizes, positions,
        masses, ranges, gains), e.g. one scene with G gripper geometries.
      impl: MJX's implementation, ``jax`` or ``warp`` (`envs.physics`).

    Returns:
      (batched, in_axes): leaves that differ across the batch are stacked to shape
      [G, ...] with axis 0 in ``in_axes``; identical leaves are kept once with ``None``.

    Raises:
      ValueError: if the models differ in structure or in a static field.
    """
    if not models:
        raise ValueError("models must be a non-empty sequence of mujoco.MjModel")
    sizes = ("nq", "nv", "nu", "nbody", "njnt", "ngeom", "nsite", "npair", "neq", "ntendon")
    for i, m in enumerate(models[1:], start=1):
        diff = [
            f"{s} {getattr(models[0], s)} vs {getattr(m, s)}"
            for s in sizes
            if getattr(m, s) != getattr(models[0], s)
        ]
        if diff:
            raise ValueError(
                f"model {i} differs from model 0 in static fields (sizes: {', '.join(diff)}): "
                "only array values may differ within a batch"
            )
    mx = _fix_hfield_rbound(_drop_keyframes([mjx.put_model(m, impl=impl) for m in models]))
    leaves0, treedef0 = jax.tree_util.tree_flatten(mx[0])
    flat = [leaves0]
    for i, m in enumerate(mx[1:], start=1):
        leaves, treedef = jax.tree_util.tree_flatten(m)
        if treedef != treedef0:
            diff = _static_differences(mx[0], m)
            raise ValueError(
                f"model {i} differs from model 0 in static fields {diff or '(structure)'}: "
                "only array values may differ within a batch"
            )
        flat.append(leaves)
    out_leaves, axes = [], []
    for column in zip(*flat, strict=True):
        first = np.asarray(column[0])
        if all(np.array_equal(first, np.asarray(c)) for c in column[1:]):
            out_leaves.append(column[0])
            axes.append(None)
        else:
            out_leaves.append(jax.numpy.stack(column))
            axes.append(0)
    batched_model = jax.tree_util.tree_unflatten(treedef0, out_leaves)
    in_axes = jax.tree_util.tree_unflatten(treedef0, axes)
    return batched_model, in_axes


def model_slice(batched_model: mjx.Model, in_axes: mjx.Model, index: int) -> mjx.Model:
    """The ``index``-th model of a batch made by `batch_models`."""
    leaves, treedef = jax.tree_util.tree_flatten(batched_model)
    axes = jax.tree_util.tree_flatten(in_axes, is_leaf=lambda x: x is None)[0]
    return jax.tree_util.tree_unflatten(
        treedef,
        [leaf if ax is None else leaf[index] for leaf, ax in zip(leaves, axes, strict=False)],
    )


BATCH_MODES = ("vmap", "map")


def default_mode() -> str:
    """The batching primitive: ``DPADAPT_BATCH_MODE`` if set, else "vmap"."""
    import os

    mode = os.environ.get("DPADAPT_BATCH_MODE", "vmap")
    if mode not in BATCH_MODES:
        raise ValueError(f"DPADAPT_BATCH_MODE={mode!r} is unknown: allowed {BATCH_MODES}")
    return mode


def _flat_axes(arg: Any, axes: Any) -> list:
    n = len(jax.tree_util.tree_leaves(arg))
    if axes is None or isinstance(axes, int):
        return [axes] * n
    flat = jax.tree_util.tree_flatten(axes, is_leaf=lambda x: x is None)[0]
    if len(flat) != n:
        raise ValueError(f"in_axes has {len(flat)} leaves for an argument with {n} leaves")
    return flat


def batched(fn: Callable, in_axes: int | None | tuple = 0, *, mode: str | None = None) -> Callable:
    """Maps ``fn`` over axis 0 of the arguments whose ``in_axes`` entry is 0.

    Like ``jax.vmap(fn, in_axes)`` (only axis 0 or None per leaf; an entry may be a pytree
    of those, such as the ``in_axes`` of `batch_models`). With ``mode="map"`` it lowers to
    ``jax.lax.map`` instead. Outputs are stacked on axis 0.
    """
    if mode is not None and mode not in BATCH_MODES:
        raise ValueError(f"mode={mode!r} is unknown: allowed {BATCH_MODES}")

    def wrapped(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise ValueError(f"in_axes has {len(axes)} entries for {len(args)} arguments")
        if (mode or default_mode()) == "vmap":
            return jax.vmap(fn, in_axes=axes, axis_name=EPISODE_AXIS)(*args)
        flat, treedefs, flat_axes = [], [], []
        for a, ax in zip(args, axes, strict=False):
            leaves, td = jax.tree_util.tree_flatten(a)
            flat.append(leaves)
            treedefs.append(td)
            flat_axes.append(_flat_axes(a, ax))
        mapped = [
            leaf
            for leaves, axs in zip(flat, flat_axes, strict=False)
            for leaf, ax in zip(leaves, axs, strict=False)
            if ax == 0
        ]
        if not mapped:
            raise ValueError("batched() needs at least one argument with a batch axis")

        def body(xs):
            it = iter(xs)
            rebuilt = []
            for leaves, axs, td in zip(flat, flat_axes, treedefs, strict=False):
                rebuilt.append(
                    jax.tree_util.tree_unflatten(
                        td,
                        [
                            next(it) if ax == 0 else leaf
                            for leaf, ax in zip(leaves, axs, strict=False)
                        ],
                    )
                )
            return fn(*rebuilt)

        return jax.lax.map(body, mapped)

    return wrapped


def call_in_batches(
    fn: Callable,
    batch: int | None,
    *arrays: Any,
    progress: Callable[[int, int], None] | None = None,
) -> Any:
    """``fn(*arrays)`` over their leading axis in calls of ``batch`` rows (all at once where
    ``batch`` is None), as numpy: every call has the same shape (the last one is filled with
    the first rows, then cut off), so a jitted ``fn`` compiles once. ``progress(done, total)``
    runs after each call. Used where a CPU batch must stay small: the grasp test of
    `benchmarks.train_ggcnn` (`GRASP_BATCH` there) and its view rendering."""
    total = len(arrays[0])
    batch = total if batch is None else min(int(batch), total)
    pad = -total % batch
    arrays = tuple(jax.numpy.concatenate([x, x[:pad]]) if pad else x for x in arrays)
    parts = []
    for i in range(0, total + pad, batch):
        parts.append(jax.device_get(fn(*(x[i : i + batch] for x in arrays))))
        if progress is not None:
            progress(min(i + batch, total), total)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:total], *parts)


def model_picker(model: mjx.Model, axes: mjx.Model) -> Callable[[Any], mjx.Model]:
    """``pick(config)``: the model of configuration ``config`` (a traced int is fine) from a
    batched model and its ``in_axes`` (`batch_models`)."""
    leaves, treedef = jax.tree_util.tree_flatten(model)
    flat_axes = jax.tree_util.tree_flatten(axes, is_leaf=lambda x: x is None)[0]

    def pick(config) -> mjx.Model:
        pairs = zip(leaves, flat_axes, strict=True)
        picked = [leaf if ax is None else leaf[config] for leaf, ax in pairs]
        return jax.tree_util.tree_unflatten(treedef, picked)

    return pick


def initial_data(models: Sequence[mujoco.MjModel], key: int | str = "home") -> mjx.Data:
    """Per-model data at keyframe ``key`` after `mj_forward`, stacked on axis 0 [G, ...]."""
    ds = []
    for m in models:
        d = mujoco.MjData(m)
        k = key if isinstance(key, int) else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, key)
        mujoco.mj_resetDataKeyframe(m, d, k)
        mujoco.mj_forward(m, d)
        ds.append(mjx.put_data(m, d))
    return jax.tree_util.tree_map(lambda *x: jax.numpy.stack(x), *ds)
