"""Orbax checkpoints of a training run: weights, EMA weights, optimiser state, configs, normalizer.

A run directory ``out_dir`` holds ``log.jsonl`` and ``checkpoints/<step>/`` (orbax; each step
is written to a temporary directory and renamed, so a crash never leaves a partial step: a
failed save removes its temporary directory, a killed one's is removed by the next save).
Each step holds four items:

- ``ema_params``: the EMA weights, what a policy runs with (restored alone by
  ``load_policy``);
- ``train``: {step, params, opt_state}, what resuming needs besides ``ema_params``;
- ``normalizer``: ``normalizer.to_dict`` (float32 arrays);
- ``meta``: JSON {format_version, policy_config, train_config, dataset}.

Restoring checks the stored configs against the given ones before reading any array, and a
mismatch is a ``ValueError`` that lists every differing field (fields that only matter at
inference, e.g. ``num_inference_steps``, may differ). Arrays that cannot be read (truncated or
overwritten files), or that come back with other shapes or dtypes than the configs give, or
with NaN or infinity, are a one-line ``ValueError`` too: `load_policy` is what validation
calls to prove a policy usable before anything is compiled or written. Restoring compiles
nothing (the targets are abstract, made by ``jax.eval_shape``).
"""

from __future__ import annotations

import gc
import json
import logging
import os
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from dpadapt_jax import normalizer as nz
from dpadapt_jax.config import PolicyConfig, TrainConfig, config_mismatches
from dpadapt_jax.files import portable_path
from dpadapt_jax.policy import init_params

FORMAT_VERSION = 1
CHECKPOINT_SUBDIR = "checkpoints"


def checkpoint_dir(out_dir: str | os.PathLike) -> Path:
    return Path(out_dir).absolute() / CHECKPOINT_SUBDIR


def _manager(out_dir: str | os.PathLike, max_to_keep: int | None = None) -> ocp.CheckpointManager:
    writer = max_to_keep is not None
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        create=writer,  # only a writer creates the directory
        cleanup_tmp_directories=writer,  # a killed run's unfinished steps (see `_save_step`)
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(checkpoint_dir(out_dir), options=options)


# Orbax writes a step into "<step>.orbax-checkpoint-tmp" (some versions add "-<time>") and
# renames it when complete.
TMP_SUFFIX = ".orbax-checkpoint-tmp"


def _save_step(out_dir: str | os.PathLike, step: int, max_to_keep: int, items: dict) -> None:
    """``manager.save`` of ``items`` (name -> orbax save args) at ``step``, all or nothing.

    Orbax writes into a temporary folder beside the steps and renames it into place, so a
    reader never takes a half-written step for one (`latest_step` skips such folders). A
    save that fails (a full disk, an interrupt) removes its temporary folder here; one that a
    kill stops leaves it, and the next writer's manager removes it (``cleanup_tmp_directories``).
    """
    try:
        with _manager(out_dir, max_to_keep) as manager:
            manager.save(step, args=ocp.args.Composite(**items))
            manager.wait_until_finished()
    except BaseException:
        for partial in checkpoint_dir(out_dir).glob(f"{step}{TMP_SUFFIX}*"):
            shutil.rmtree(partial, ignore_errors=True)
        raise


def latest_step(out_dir: str | os.PathLike) -> int | None:
    """The newest complete checkpoint step under ``out_dir``, or None."""
    if not checkpoint_dir(out_dir).is_dir():
        return None
    with _manager(out_dir) as manager:
        return manager.latest_step()


def save(
    out_dir: str | os.PathLike,
    state: Any,
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    normalizer: nz.PolicyNormalizer,
    dataset_info: dict[str, Any],
) -> int:
    """Save a ``TrainState`` (fields step, params, ema_params, opt_state) at its step."""
    step = int(state.step)
    meta = {
        "format_version": FORMAT_VERSION,
        "policy_config": policy_config.to_dict(),
        "train_config": train_config.to_dict(),
        "dataset": dataset_info,
    }
    train_item = {"step": state.step, "params": state.params, "opt_state": state.opt_state}
    items = {
        "ema_params": ocp.args.StandardSave(state.ema_params),
        "train": ocp.args.StandardSave(train_item),
        "normalizer": ocp.args.StandardSave(nz.to_dict(normalizer)),
        "meta": ocp.args.JsonSave(meta),
    }
    _save_step(out_dir, step, train_config.max_to_keep, items)
    return step


def read_meta(out_dir: str | os.PathLike, step: int | None = None) -> dict[str, Any]:
    """The JSON meta item of ``step`` (default: the latest); ValueError if there is none."""
    step = latest_step(out_dir) if step is None else step
    if step is None:
        raise ValueError(f"no checkpoint under {str(checkpoint_dir(out_dir))!r}")
    with _manager(out_dir) as manager:
        meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"checkpoint {step} has format_version {meta.get('format_version')!r}, "
            f"this code reads {FORMAT_VERSION}"
        )
    return meta


def check_policy_config(meta: dict[str, Any], policy_config: PolicyConfig) -> None:
    """ValueError naming each architecture/training field where ``policy_config`` differs."""
    diffs = config_mismatches(
        meta["policy_config"], policy_config.to_dict(), ignore=PolicyConfig.INFERENCE_FIELDS
    )
    if diffs:
        raise ValueError("checkpoint does not match the policy config: " + "; ".join(diffs))


def check_train_config(meta: dict[str, Any], train_config: TrainConfig) -> None:
    """ValueError naming each field (bookkeeping ones aside) where ``train_config`` differs."""
    # A field added after the checkpoint was written held its default for that run.
    stored = {**TrainConfig().to_dict(), **meta["train_config"]}
    diffs = config_mismatches(stored, train_config.to_dict(), ignore=TrainConfig.BOOKKEEPING_FIELDS)
    if diffs:
        raise ValueError("checkpoint does not match the train config: " + "; ".join(diffs))


def _local(target: Any) -> Any:
    """``target``'s array leaves as abstract arrays on this host's first device.

    Orbax would otherwise restore each array onto the devices recorded at save time, and a
    checkpoint written on a GPU host would not load on a CPU-only one (topology mismatch).
    """
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def leaf(x):
        if isinstance(x, np.ndarray) or not hasattr(x, "shape"):
            return x
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

    return jax.tree.map(leaf, target)


def _brief(err: BaseException, limit: int = 240) -> str:
    """An exception's message on one line, cut at ``limit`` characters."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _array_name(path: tuple) -> str:
    """The name orbax stores a leaf under: its tree path joined with dots."""
    return ".".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _read_item(item_dir: Path, target: Any) -> str | None:
    """Why the stored arrays of one item cannot be restored into ``target``, or None.

    Orbax reads every array of a restore at once, and when one fails it leaves the others
    reading into a closed event loop, whose reports (tracebacks on stderr) follow the error.
    So an OCDBT item (orbax's format) is read here first, one value at a time through
    tensorstore's key-value store: a truncated, overwritten or missing file fails here, and
    the shape and dtype recorded for each array of ``target`` is compared with the target's.
    An item of another layout is left to orbax.
    """
    if not (item_dir / "manifest.ocdbt").is_file():
        return None
    import tensorstore as ts

    base = {"driver": "file", "path": f"{item_dir.absolute()}{os.sep}"}
    metadata = {}  # array name -> its .zarray (the values are read and dropped)
    try:
        store = ts.KvStore.open({"driver": "ocdbt", "base": base}).result()
        for key in store.list().result():
            value = store.read(key).result().value
            if key.endswith(b"/.zarray"):
                metadata[key.decode()[: -len("/.zarray")]] = value
    except Exception as err:  # tensorstore raises ValueError and others for damaged files
        return _brief(err)
    for path, want in jax.tree.leaves_with_path(target):
        name = _array_name(path)
        if name not in metadata:
            continue
        try:
            stored = json.loads(metadata[name])
            shape, dtype = tuple(stored["shape"]), np.dtype(stored["dtype"])
        except (ValueError, KeyError, TypeError) as err:
            return f"{name} has unreadable metadata ({_brief(err)})"
        if shape != tuple(want.shape) or dtype != np.dtype(want.dtype):
            return (
                f"{name} is stored as {dtype}{list(shape)}, the config gives "
                f"{np.dtype(want.dtype)}{list(want.shape)}"
            )
    return None


class _LateReads(logging.Filter):
    """Drops asyncio's reports of a failed restore's abandoned reads (`_quiet_late_reads`)."""

    MESSAGES = (
        "Future exception was never retrieved",
        "Task exception was never retrieved",
        "Task was destroyed but it is pending",
    )

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.MESSAGES)


def _from_orbax(obj: Any) -> bool:
    code = getattr(obj, "cr_code", None)
    return code is not None and f"{os.sep}orbax{os.sep}" in code.co_filename


def _drop_late_reads() -> None:
    """Installs (once) a ``sys.unraisablehook`` that drops "Event loop is closed" and the
    exceptions of orbax's coroutines; any other goes on to the hook that was there."""
    previous = sys.unraisablehook
    if getattr(previous, "drops_late_reads", False):
        return

    def hook(unraisable):
        value = unraisable.exc_value
        closed = isinstance(value, RuntimeError) and str(value) == "Event loop is closed"
        if not (closed or _from_orbax(unraisable.object)):
            previous(unraisable)

    hook.drops_late_reads = True
    sys.unraisablehook = hook


def _quiet_late_reads() -> None:
    """After a restore that failed inside orbax (what `_read_item` could not foresee): drops
    the late reports of its abandoned reads and collects them now.

    They are "Event loop is closed" and the coroutines' own exceptions (unraisable; dropped
    by `_drop_late_reads`, in place before every restore since the first come before the
    error does), asyncio's log records (`_LateReads`, added once: a process whose restore
    failed is about to stop) and "coroutine ... was never awaited" warnings.
    """
    asyncio_log = logging.getLogger("asyncio")
    if not any(isinstance(f, _LateReads) for f in asyncio_log.filters):
        asyncio_log.addFilter(_LateReads())
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "coroutine .* was never awaited", RuntimeWarning)
        time.sleep(0.05)  # the other reads of a local checkpoint end within milliseconds
        gc.collect()


def _restore_arrays(out_dir: str | os.PathLike, step: int, items: dict[str, Any]) -> Any:
    """The array items ``items`` (name -> abstract target) of ``step``, read (`_read_item`),
    restored by orbax and checked against their targets: the same tree, shapes and dtypes,
    finite values. Any failure is a one-line ValueError naming the step and the item.
    """
    where = f"checkpoint {step} under {str(checkpoint_dir(out_dir))!r}"
    for name, target in items.items():
        why = _read_item(checkpoint_dir(out_dir) / str(step) / name, target)
        if why is not None:
            raise ValueError(f"{where}: its {name} cannot be read ({why})")
    _drop_late_reads()
    args = {name: ocp.args.StandardRestore(target) for name, target in items.items()}
    try:
        with _manager(out_dir) as manager:
            restored = manager.restore(step, args=ocp.args.Composite(**args))
    except Exception as err:  # orbax and tensorstore raise many types for damaged files
        _quiet_late_reads()
        raise ValueError(f"{where}: its arrays cannot be read ({_brief(err)})") from None
    for name, target in items.items():
        got = restored[name]
        if jax.tree.structure(got) != jax.tree.structure(target):
            raise ValueError(f"{where}: its {name} holds other arrays than the config gives")
        pairs = zip(jax.tree.leaves_with_path(got), jax.tree.leaves(target), strict=True)
        for (path, leaf), want in pairs:
            label = f"{name}.{_array_name(path)}"
            shape, dtype = tuple(np.shape(leaf)), np.dtype(leaf.dtype)
            if shape != tuple(want.shape) or dtype != np.dtype(want.dtype):
                raise ValueError(
                    f"{where}: {label} is {dtype}{list(shape)}, the config gives "
                    f"{np.dtype(want.dtype)}{list(want.shape)}"
                )
            if np.issubdtype(dtype, np.floating) and not np.isfinite(np.asarray(leaf)).all():
                raise ValueError(f"{where}: {label} holds NaN or infinity")
    return restored


def _normalizer_target(config: PolicyConfig) -> dict[str, np.ndarray]:
    obs, act = np.zeros(config.obs_dim, np.float32), np.zeros(config.action_dim, np.float32)
    return {"obs_low": obs, "obs_high": obs, "action_low": act, "action_high": act}


def restore(
    out_dir: str | os.PathLike,
    target: Any,
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    step: int | None = None,
) -> tuple[Any, nz.PolicyNormalizer, dict[str, Any]]:
    """(TrainState, normalizer, meta) of ``step`` (default: latest), checked against the configs.

    ``target`` is a TrainState (concrete or from ``jax.eval_shape``) giving the structure.
    """
    meta = read_meta(out_dir, step)
    check_policy_config(meta, policy_config)
    check_train_config(meta, train_config)
    step = latest_step(out_dir) if step is None else step
    train_target = {"step": target.step, "params": target.params, "opt_state": target.opt_state}
    items = _restore_arrays(
        out_dir,
        step,
        {
            "ema_params": _local(target.ema_params),
            "train": _local(train_target),
            "normalizer": _normalizer_target(policy_config),
        },
    )
    state = target.replace(
        step=items.train["step"],
        params=items.train["params"],
        opt_state=items.train["opt_state"],
        ema_params=items.ema_params,
    )
    return state, nz.from_dict(items.normalizer), meta


def restore_latest(
    out_dir: str | os.PathLike, target: Any, policy_config: PolicyConfig, train_config: TrainConfig
) -> tuple[Any, nz.PolicyNormalizer, dict[str, Any]] | None:
    """``restore`` of the latest step, or None when ``out_dir`` has no checkpoint."""
    if latest_step(out_dir) is None:
        return None
    return restore(out_dir, target, policy_config, train_config)


def load_policy(
    out_dir: str | os.PathLike, policy_config: PolicyConfig | None = None
) -> tuple[PolicyConfig, Any, nz.PolicyNormalizer]:
    """(PolicyConfig, EMA params, normalizer) of the latest checkpoint, for inference.

    Every array is read and checked (`_restore_arrays`): a damaged checkpoint is a ValueError
    here, not later. Without ``policy_config`` the stored one is returned; with it, it must
    match the stored one except in ``PolicyConfig.INFERENCE_FIELDS`` and is returned as given.
    """
    meta = read_meta(out_dir)
    if policy_config is None:
        policy_config = PolicyConfig.from_dict(meta["policy_config"])
    else:
        check_policy_config(meta, policy_config)
    # The key is made inside eval_shape: a concrete key would compile its seeding.
    params_target = jax.eval_shape(lambda: init_params(policy_config, jax.random.key(0)))
    items = _restore_arrays(
        out_dir,
        latest_step(out_dir),
        {"ema_params": _local(params_target), "normalizer": _normalizer_target(policy_config)},
    )
    return policy_config, items["ema_params"], nz.from_dict(items["normalizer"])


def save_policy(
    dest: str | os.PathLike,
    policy_config: PolicyConfig,
    params: Any,
    normalizer: nz.PolicyNormalizer,
    *,
    step: int,
    dataset_info: dict[str, Any],
    extra: dict[str, Any] | None = None,
) -> None:
    """Write an inference-only policy (what `export_policy` writes and `load_policy` reads)
    from its parts: a policy that was not trained here (e.g. imported, `benchmarks.import_dp`).
    ``dataset_info`` needs at least ``task``; ``extra`` goes into the meta item as it is.
    ``dest`` must not hold a checkpoint yet (ValueError); ``params`` must have the shapes of
    ``init_params(policy_config)`` (ValueError naming the first that differs)."""
    if latest_step(dest) is not None:
        raise ValueError(f"{str(dest)!r} already holds a checkpoint")
    if "task" not in dataset_info:
        raise ValueError("dataset_info needs the policy's 'task'")
    target = jax.eval_shape(lambda: init_params(policy_config, jax.random.key(0)))
    want = jax.tree_util.tree_flatten_with_path(target)[0]
    got = jax.tree_util.tree_flatten_with_path(params)[0]
    if [p for p, _ in want] != [p for p, _ in got]:
        raise ValueError("params do not have the layers of the policy config's network")
    for (path, w), (_, g) in zip(want, got, strict=True):
        if tuple(np.shape(g)) != tuple(w.shape):
            raise ValueError(
                f"params{jax.tree_util.keystr(path)} has shape {np.shape(g)}, expected {w.shape}"
            )
    meta = {
        "format_version": FORMAT_VERSION,
        "policy_config": policy_config.to_dict(),
        "dataset": dict(dataset_info),
        **(extra or {}),
    }
    params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
    _write_policy(dest, step, params, normalizer, meta)


def _write_policy(dest, step: int, params, normalizer: nz.PolicyNormalizer, meta: dict) -> None:
    items = {
        "ema_params": ocp.args.StandardSave(params),
        "normalizer": ocp.args.StandardSave(nz.to_dict(normalizer)),
        "meta": ocp.args.JsonSave(meta),
    }
    _save_step(dest, step, 1, items)
    # Orbax's commit markers name the temporary folder it wrote to (a machine path); local
    # checkpoints are complete without them (the step folder is renamed into place).
    for marker in (checkpoint_dir(dest) / str(step)).rglob("commit_success.txt"):
        marker.unlink()


def export_policy(run_dir: str | os.PathLike, dest: str | os.PathLike) -> int:
    """Write the latest checkpoint of ``run_dir`` as an inference-only policy under ``dest``.

    ``dest`` gets the same layout (``checkpoints/<step>/``) with the ``ema_params``,
    ``normalizer`` and ``meta`` items and no ``train`` item (weights, optimiser state), so
    `load_policy` reads it unchanged while it is about a third of the size. Returns the step.
    ``dest`` must not hold a checkpoint yet (ValueError).
    """
    step = latest_step(run_dir)
    if step is None:
        raise ValueError(f"no checkpoint under {str(checkpoint_dir(run_dir))!r}")
    if latest_step(dest) is not None:
        raise ValueError(f"{str(dest)!r} already holds a checkpoint")
    meta = read_meta(run_dir, step)
    policy_config, ema_params, normalizer = load_policy(run_dir)
    dataset = dict(meta.get("dataset", {}))
    if "path" in dataset:
        dataset["path"] = portable_path(dataset["path"])
    meta = {**meta, "dataset": dataset, "exported_from_step": step}
    _write_policy(dest, step, ema_params, normalizer, meta)
    return step
