"""Demonstration datasets on disk and the window indices that training samples from.

A dataset is a directory holding

- ``dataset.npz`` with ``data/obs`` float32 [N, Do], ``data/action`` float32 [N, Da] and
  ``meta/episode_ends`` int64 [E]: the exclusive end index of each episode in the
  concatenated steps, strictly increasing, last == N (Diffusion Policy's replay-buffer layout);
- ``meta.json``: a dict with at least ``REQUIRED_META`` keys, plus ``num_steps``,
  ``num_episodes`` and ``dataset_sha256`` (of ``dataset.npz``) that ``save_dataset`` adds and
  ``load_dataset`` checks, so a half-replaced or corrupted pair is an error, not silent data;
- optionally ``states.npz`` with ``data/qpos`` float32 [N, nq] and ``data/qvel`` [N, nv]: the
  MuJoCo state each observation was made from, pinned by ``states_sha256`` in ``meta.json``.
  Observations that are rendered (point clouds of any camera) are made from these when a
  policy trains, so a dataset never stores images and serves every camera configuration.
  A dataset without them trains state policies only. `attach_states` adds them to an
  existing dataset (``benchmarks.tools.attach_states`` reproduces the collection first).

A dataset can also be a Diffusion Policy **zarr replay buffer** (a directory ending in
``.zarr``: groups ``data`` with ``obs`` and ``action`` (and ``qpos``, ``qvel``) and ``meta``
with ``episode_ends``, the layout of Diffusion Policy's ``ReplayBuffer``), so demonstrations
move both ways between the two code bases: `save_zarr` writes one (zarr format 2, which
Diffusion Policy's zarr 2 reads) with the meta as the root group's attributes, `load_dataset`
reads either kind (the ``zarr`` extra: ``pip install -e ".[zarr]"``). A store written
elsewhere may have no meta: ``meta_defaults`` then fills it, and its fingerprint is the
sha256 of its arrays' bytes, as for a store written here (checked where one is recorded).

Windows follow Diffusion Policy's ``SequenceSampler``: H consecutive steps of one episode,
starting from -(To - 1) to L - H + (Ta - 1) within an episode of length L, with out-of-episode
steps filled by repeating the edge step. Observations of a window are its first To steps.
This module is numpy only (no compilation), so entry points can validate data cheaply.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dpadapt_jax.files import file_sha256, write_atomic, write_json

DATA_FILE = "dataset.npz"
META_FILE = "meta.json"
STATES_FILE = "states.npz"
STATE_KEYS = ("data/qpos", "data/qvel")
REQUIRED_META = ("task", "robot", "gripper", "seed", "control_hz", "code_version")
_KEYS = {"data/obs": np.float32, "data/action": np.float32, "meta/episode_ends": np.int64}
ZARR_SUFFIX = ".zarr"


@dataclasses.dataclass(frozen=True)
class Dataset:
    """obs [N, Do] float32, action [N, Da] float32, episode_ends [E] int64, meta dict;
    qpos [N, nq] and qvel [N, nv] float32, or None where the dataset has no states."""

    obs: np.ndarray
    action: np.ndarray
    episode_ends: np.ndarray
    meta: Mapping[str, Any]
    qpos: np.ndarray | None = None
    qvel: np.ndarray | None = None
    # meta keys a zarr store lacked, taken from `load_dataset`'s meta_defaults
    assumed: tuple[str, ...] = ()

    @property
    def has_states(self) -> bool:
        return self.qpos is not None

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    @property
    def fingerprint(self) -> str:
        return str(self.meta["dataset_sha256"])


def _check_arrays(obs: np.ndarray, action: np.ndarray, episode_ends: np.ndarray) -> None:
    arrays = {"data/obs": obs, "data/action": action, "meta/episode_ends": episode_ends}
    for key, dtype in _KEYS.items():
        if arrays[key].dtype != dtype:
            raise ValueError(f"{key} has dtype {arrays[key].dtype}, expected {np.dtype(dtype)}")
    if obs.ndim != 2 or action.ndim != 2 or obs.shape[1] < 1 or action.shape[1] < 1:
        raise ValueError(
            f"data/obs {obs.shape} and data/action {action.shape} must be [N, Do] and [N, Da]"
        )
    if obs.shape[0] != action.shape[0] or obs.shape[0] == 0:
        raise ValueError(
            f"data/obs has {obs.shape[0]} steps and data/action {action.shape[0]}: "
            "they must be equal and > 0"
        )
    if episode_ends.ndim != 1 or episode_ends.size == 0:
        raise ValueError(f"meta/episode_ends must be [E >= 1], got shape {episode_ends.shape}")
    if episode_ends[0] <= 0 or np.any(np.diff(episode_ends) <= 0):
        raise ValueError("meta/episode_ends must be positive and strictly increasing")
    if episode_ends[-1] != obs.shape[0]:
        raise ValueError(
            f"meta/episode_ends[-1] = {episode_ends[-1]} must equal the step count {obs.shape[0]}"
        )
    for key in ("data/obs", "data/action"):
        if not np.all(np.isfinite(arrays[key])):
            raise ValueError(f"{key} holds NaN or inf")


def _check_states(qpos: np.ndarray, qvel: np.ndarray, steps: int) -> None:
    for key, value in zip(STATE_KEYS, (qpos, qvel), strict=True):
        if value.dtype != np.float32 or value.ndim != 2 or value.shape[0] != steps:
            raise ValueError(
                f"{key} has dtype {value.dtype} and shape {value.shape}: expected float32 "
                f"[{steps}, n], one row per step"
            )
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{key} holds NaN or inf")


def _write_states(directory: Path, qpos, qvel, steps: int) -> str:
    """Writes ``states.npz`` atomically; returns its sha256."""
    qpos, qvel = np.asarray(qpos), np.asarray(qvel)
    _check_states(qpos, qvel, steps)
    buf = io.BytesIO()
    np.savez_compressed(buf, **dict(zip(STATE_KEYS, (qpos, qvel), strict=True)))
    write_atomic(directory / STATES_FILE, buf.getvalue())
    return _sha256(directory / STATES_FILE)


def _checked(obs, action, episode_ends, meta, qpos, qvel):
    """The arrays as numpy, checked (`_check_arrays`), with the meta's required keys."""
    obs, action = np.asarray(obs), np.asarray(action)
    episode_ends = np.asarray(episode_ends)
    _check_arrays(obs, action, episode_ends)
    if (qpos is None) != (qvel is None):
        raise ValueError("qpos and qvel go together: give both or neither")
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"meta lacks required keys {missing}")
    return obs, action, episode_ends


def save_dataset(
    directory: str | os.PathLike,
    obs: np.ndarray,
    action: np.ndarray,
    episode_ends: np.ndarray,
    meta: Mapping[str, Any],
    qpos: np.ndarray | None = None,
    qvel: np.ndarray | None = None,
) -> Path:
    """Write a dataset (shapes in the module docstring); returns the directory.

    Each file goes to a temporary name in ``directory`` and is then renamed over the target,
    so a crash leaves the previous files or the new ones, and ``meta.json`` (written last)
    pins the content hashes of ``dataset.npz`` and, with ``qpos`` and ``qvel``, of
    ``states.npz``.
    """
    obs, action, episode_ends = _checked(obs, action, episode_ends, meta, qpos, qvel)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    data_path = directory / DATA_FILE

    buf = io.BytesIO()
    np.savez(buf, **{"data/obs": obs, "data/action": action, "meta/episode_ends": episode_ends})
    states_sha = None if qpos is None else _write_states(directory, qpos, qvel, obs.shape[0])
    write_atomic(data_path, buf.getvalue())
    full_meta = {
        **{k: v for k, v in meta.items() if k != "states_sha256"},
        "num_steps": int(obs.shape[0]),
        "num_episodes": int(episode_ends.size),
        "dataset_sha256": _sha256(data_path),
    }
    if states_sha is not None:
        full_meta["states_sha256"] = states_sha
    write_json(directory / META_FILE, full_meta, sort_keys=True)
    return directory


def attach_states(directory: str | os.PathLike, qpos: np.ndarray, qvel: np.ndarray) -> None:
    """Adds (or replaces) the states of an existing dataset, leaving ``dataset.npz`` (and so
    its fingerprint) as it is. The caller vouches that the states are those of its steps
    (``benchmarks.tools.attach_states`` reproduces the collection and compares)."""
    dataset = load_dataset(directory)
    directory = Path(directory)
    sha = _write_states(directory, qpos, qvel, dataset.obs.shape[0])
    write_json(directory / META_FILE, {**dataset.meta, "states_sha256": sha}, sort_keys=True)


def _sha256(path: Path) -> str:
    return file_sha256(path)


def load_dataset(
    directory: str | os.PathLike, meta_defaults: Mapping[str, Any] | None = None
) -> Dataset:
    """Read and validate a dataset (a directory of ``dataset.npz`` and ``meta.json``, or a
    ``.zarr`` replay buffer: `load_zarr`); any problem is a ``ValueError`` that names it."""
    directory = Path(directory)
    if directory.suffix == ZARR_SUFFIX:
        return load_zarr(directory, meta_defaults)
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"dataset directory {str(directory)!r} is a file, not a directory")
    if not directory.is_dir():
        raise ValueError(f"dataset directory {str(directory)!r} does not exist")
    data_path, meta_path = directory / DATA_FILE, directory / META_FILE
    for path in (data_path, meta_path):
        if not path.is_file():
            raise ValueError(f"dataset {str(directory)!r} lacks {path.name}")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{meta_path}: not valid JSON ({err})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
    missing = [k for k in (*REQUIRED_META, "dataset_sha256") if k not in meta]
    if missing:
        raise ValueError(f"{meta_path} lacks required keys {missing}")
    if _sha256(data_path) != meta["dataset_sha256"]:
        raise ValueError(f"{data_path} does not match the sha256 in {META_FILE} (corrupt or stale)")
    try:
        with np.load(data_path, allow_pickle=False) as npz:
            missing = [k for k in _KEYS if k not in npz.files]
            if missing:
                raise ValueError(f"{data_path} lacks arrays {missing} (has {npz.files})")
            arrays = {k: npz[k] for k in _KEYS}
    except (OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{data_path}: unreadable ({err})") from None
    obs, action, ends = arrays["data/obs"], arrays["data/action"], arrays["meta/episode_ends"]
    try:
        _check_arrays(obs, action, ends)
    except ValueError as err:
        raise ValueError(f"{data_path}: {err}") from None
    if meta.get("num_steps") != obs.shape[0] or meta.get("num_episodes") != ends.size:
        raise ValueError(f"{meta_path}: num_steps / num_episodes disagree with {DATA_FILE}")
    qpos = qvel = None
    if "states_sha256" in meta:
        qpos, qvel = _load_states(directory, meta["states_sha256"], obs.shape[0])
    return Dataset(obs=obs, action=action, episode_ends=ends, meta=meta, qpos=qpos, qvel=qvel)


def _load_states(directory: Path, sha: str, steps: int) -> tuple[np.ndarray, np.ndarray]:
    path = directory / STATES_FILE
    if not path.is_file():
        raise ValueError(
            f"dataset {str(directory)!r} names states ({META_FILE}) but lacks {path.name}"
        )
    if _sha256(path) != sha:
        raise ValueError(
            f"{path} does not match the states_sha256 in {META_FILE} (corrupt or stale)"
        )
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in STATE_KEYS if k not in npz.files]
            if missing:
                raise ValueError(f"{path} lacks arrays {missing} (has {npz.files})")
            qpos, qvel = (npz[k] for k in STATE_KEYS)
    except (OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: unreadable ({err})") from None
    try:
        _check_states(qpos, qvel, steps)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return qpos, qvel


def _zarr():
    try:
        import zarr
    except ImportError:
        raise ValueError('zarr datasets need the zarr package: pip install -e ".[zarr]"') from None
    return zarr


def arrays_sha256(*arrays: np.ndarray) -> str:
    """sha256 of the arrays' dtypes, shapes and bytes (a zarr store's fingerprint)."""
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def save_zarr(
    path: str | os.PathLike,
    obs: np.ndarray,
    action: np.ndarray,
    episode_ends: np.ndarray,
    meta: Mapping[str, Any],
    qpos: np.ndarray | None = None,
    qvel: np.ndarray | None = None,
) -> Path:
    """Write a Diffusion Policy replay buffer at ``path`` (ending in ``.zarr``, not existing
    yet); the arrays as `save_dataset`'s, the meta (with ``num_steps``, ``num_episodes`` and
    ``dataset_sha256``, `arrays_sha256` of obs, action and episode ends) as the root group's
    attributes. Written under a temporary name and renamed into place: a crash leaves no
    half store at ``path``."""
    import shutil
    import tempfile

    zarr = _zarr()
    path = Path(path)
    if path.suffix != ZARR_SUFFIX:
        raise ValueError(f"{str(path)!r}: a zarr replay buffer's name ends in {ZARR_SUFFIX}")
    if path.exists():
        raise ValueError(f"{str(path)!r} exists: a zarr dataset is written once")
    obs, action, episode_ends = _checked(obs, action, episode_ends, meta, qpos, qvel)
    if qpos is not None:
        qpos, qvel = np.asarray(qpos), np.asarray(qvel)
        _check_states(qpos, qvel, obs.shape[0])
    full_meta = {
        **{k: v for k, v in meta.items() if k not in ("states_sha256", "dataset_sha256")},
        "num_steps": int(obs.shape[0]),
        "num_episodes": int(episode_ends.size),
        "dataset_sha256": arrays_sha256(obs, action, episode_ends),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        try:
            root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
        except TypeError:  # zarr 2: format 2 is the only one
            root = zarr.open_group(str(tmp), mode="w")
        data, meta_group = root.create_group("data"), root.create_group("meta")
        arrays = {"obs": obs, "action": action}
        if qpos is not None:
            arrays.update(qpos=qpos, qvel=qvel)
        for name, value in arrays.items():
            _put(data, name, value)
        _put(meta_group, "episode_ends", episode_ends)
        root.attrs.update(json.loads(json.dumps(full_meta)))
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _put(group, name: str, value: np.ndarray) -> None:
    """An array in a zarr group (zarr 3's ``create_array``, zarr 2's ``array``)."""
    if hasattr(group, "create_array"):
        group.create_array(name, data=value)
    else:
        group.array(name, value)


def load_zarr(path: str | os.PathLike, meta_defaults: Mapping[str, Any] | None = None) -> Dataset:
    """Read and validate a zarr replay buffer (`save_zarr`'s layout, or Diffusion Policy's:
    ``data/obs``, ``data/action``, ``meta/episode_ends``); meta from the root attributes,
    missing keys from ``meta_defaults``; any problem is a ValueError that names it."""
    zarr = _zarr()
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"zarr dataset {str(path)!r} does not exist or is not a directory")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as err:  # zarr raises several types for a non-store
        raise ValueError(
            f"{str(path)!r} is not a zarr store ({type(err).__name__}: {err})"
        ) from None

    def read(key):
        try:
            return np.asarray(root[key][...])
        except KeyError:
            raise ValueError(f"zarr dataset {str(path)!r} lacks {key}") from None

    obs, action = read("data/obs"), read("data/action")
    ends = read("meta/episode_ends")
    if ends.dtype != np.int64 and np.issubdtype(ends.dtype, np.integer):
        ends = ends.astype(np.int64)  # Diffusion Policy writes int64; other writers may not
    for key, arr in (("data/obs", obs), ("data/action", action)):
        if arr.dtype != np.float32 and np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{str(path)!r}: {key} has dtype {arr.dtype}, expected float32")
    try:
        _check_arrays(obs, action, ends)
    except ValueError as err:
        raise ValueError(f"{str(path)!r}: {err}") from None
    attrs = dict(root.attrs)
    meta = {**dict(meta_defaults or {}), **attrs}
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(
            f"zarr dataset {str(path)!r} has no {missing} in its attributes (give them as "
            "the root group's attributes, or the command's defaults)"
        )
    sha = arrays_sha256(obs, action, ends)
    if "dataset_sha256" in attrs and attrs["dataset_sha256"] != sha:
        raise ValueError(f"{str(path)!r}: its arrays do not match its dataset_sha256 (corrupt?)")
    for key, value in (("num_steps", obs.shape[0]), ("num_episodes", ends.size)):
        if key in attrs and attrs[key] != value:
            raise ValueError(
                f"{str(path)!r}: attribute {key}={attrs[key]} but the arrays hold {value}"
            )
    meta.update(dataset_sha256=sha, num_steps=int(obs.shape[0]), num_episodes=int(ends.size))
    qpos = qvel = None
    if "qpos" in root["data"] or "qvel" in root["data"]:
        qpos, qvel = read("data/qpos"), read("data/qvel")
        try:
            _check_states(qpos, qvel, obs.shape[0])
        except ValueError as err:
            raise ValueError(f"{str(path)!r}: {err}") from None
    assumed = tuple(sorted(k for k in REQUIRED_META if k not in attrs))
    return Dataset(obs, action, ends, meta, qpos=qpos, qvel=qvel, assumed=assumed)


def window_indices(
    episode_ends: np.ndarray, horizon: int, pad_before: int, pad_after: int
) -> np.ndarray:
    """Step indices of every training window, int32 [W, H].

    Row w lists the H global step indices of window w, edge-padded within its episode (as
    ``SequenceSampler``: starts from -pad_before to L - H + pad_after, pad_before = To - 1,
    pad_after = Ta - 1). Episodes too short for any window contribute none.
    """
    starts = np.concatenate([[0], episode_ends[:-1]]).astype(np.int64)
    offsets = np.arange(horizon)
    rows = []
    for start, end in zip(starts, episode_ends, strict=True):
        length = int(end - start)
        first = np.arange(-pad_before, length - horizon + pad_after + 1)
        if first.size == 0:
            continue
        local = np.clip(first[:, None] + offsets[None, :], 0, length - 1)
        rows.append(local + start)
    if not rows:
        raise ValueError(
            f"no episode is long enough for a window of H={horizon} "
            f"(pad_before={pad_before}, pad_after={pad_after})"
        )
    return np.concatenate(rows).astype(np.int32)


def two_mode_line_dataset(
    num_episodes: int = 16, episode_length: int = 24, seed: int = 0, speed: float = 0.05
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """A small synthetic dataset for tests and smoke runs: (obs, action, episode_ends, meta).

    Each episode moves a point in a straight line from a random start in [-0.2, 0.2]^2, in
    direction +45 deg (mode +1, even episodes) or -45 deg (mode -1, odd episodes) at ``speed``
    per step. obs [N, 3] = (x, y, mode); action [N, 2] = the next position (x, y).
    """
    rng = np.random.default_rng(seed)
    obs, action = [], []
    t = np.arange(episode_length + 1)[:, None]
    for e in range(num_episodes):
        mode = 1.0 if e % 2 == 0 else -1.0
        direction = np.array([1.0, mode]) / np.sqrt(2.0)
        path = rng.uniform(-0.2, 0.2, size=2) + speed * t * direction
        obs.append(np.concatenate([path[:-1], np.full((episode_length, 1), mode)], axis=1))
        action.append(path[1:])
    meta = {
        "task": "two_mode_lines",
        "robot": "none",
        "gripper": "none",
        "seed": seed,
        "control_hz": 10,
        "code_version": "synthetic",
    }
    episode_ends = np.arange(1, num_episodes + 1, dtype=np.int64) * episode_length
    return (
        np.concatenate(obs).astype(np.float32),
        np.concatenate(action).astype(np.float32),
        episode_ends,
        meta,
    )
