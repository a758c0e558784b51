"""Per-dimension linear maps between data units and the network's [-1, 1] range.

Fitted on the data's min/max per dimension, as Diffusion Policy's low-dim normalizer. A
dimension whose range is below ``RANGE_EPS`` (a constant in the data) is mapped to 0 whatever
its input, and back to that constant; this keeps a constant dimension from blowing up an
arbitrary offset into the network's input.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

RANGE_EPS = 1e-6  # data units: below this a dimension counts as constant (float32 resolution ~1e-7)


@struct.dataclass
class Normalizer:
    """Limits of one quantity, ``low`` and ``high`` of shape [D] (float32)."""

    low: jax.Array
    high: jax.Array


@struct.dataclass
class PolicyNormalizer:
    """Normalizers of the observations (D = Do) and of the actions (D = Da)."""

    obs: Normalizer
    action: Normalizer


def fit(data: np.ndarray) -> Normalizer:
    """Fit on data [N, D]: per-dimension min and max."""
    data = np.asarray(data, dtype=np.float32)
    if data.ndim != 2 or data.shape[0] == 0:
        raise ValueError(f"fit expects data of shape [N >= 1, D], got {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError("fit: data holds NaN or inf")
    return Normalizer(low=data.min(axis=0), high=data.max(axis=0))


def fit_policy(obs: np.ndarray, action: np.ndarray) -> PolicyNormalizer:
    """Fit both normalizers: obs [N, Do], action [N, Da]."""
    return PolicyNormalizer(obs=fit(obs), action=fit(action))


def _range(norm: Normalizer):
    span = norm.high - norm.low
    constant = span < RANGE_EPS
    return jnp.where(constant, 1.0, span), constant


def normalize(norm: Normalizer, x: jax.Array) -> jax.Array:
    """Data units -> [-1, 1]; x [..., D]; constant dimensions -> 0."""
    span, constant = _range(norm)
    y = 2.0 * (x - norm.low) / span - 1.0
    return jnp.where(constant, 0.0, y).astype(jnp.result_type(x, jnp.float32))


def unnormalize(norm: Normalizer, y: jax.Array) -> jax.Array:
    """[-1, 1] -> data units; y [..., D]; constant dimensions -> their constant (``low``)."""
    span, constant = _range(norm)
    x = (y + 1.0) * 0.5 * span + norm.low
    return jnp.where(constant, norm.low, x).astype(jnp.result_type(y, jnp.float32))


def to_dict(norm: PolicyNormalizer) -> dict[str, np.ndarray]:
    """Flat dict of float32 numpy arrays: obs_low, obs_high, action_low, action_high."""
    return {
        "obs_low": np.asarray(norm.obs.low, np.float32),
        "obs_high": np.asarray(norm.obs.high, np.float32),
        "action_low": np.asarray(norm.action.low, np.float32),
        "action_high": np.asarray(norm.action.high, np.float32),
    }


def from_dict(data: Mapping[str, np.ndarray]) -> PolicyNormalizer:
    """Inverse of ``to_dict``; missing keys or mismatched shapes are a ``ValueError``."""
    keys = ("obs_low", "obs_high", "action_low", "action_high")
    missing = [k for k in keys if k not in data]
    if missing:
        raise ValueError(f"normalizer dict lacks {missing}")
    arrays = {k: np.asarray(data[k], np.float32) for k in keys}
    for name in ("obs", "action"):
        lo, hi = arrays[f"{name}_low"], arrays[f"{name}_high"]
        if lo.ndim != 1 or lo.shape != hi.shape:
            raise ValueError(f"normalizer {name}: low {lo.shape} and high {hi.shape} must be [D]")
    return PolicyNormalizer(
        obs=Normalizer(low=arrays["obs_low"], high=arrays["obs_high"]),
        action=Normalizer(low=arrays["action_low"], high=arrays["action_high"]),
    )
