"""Diffusion Policy's PyTorch checkpoints <-> this benchmark's Flax policy, both ways.

Diffusion Policy's low-dimensional policy (``DiffusionUnetLowdimPolicy`` with
``obs_as_global_cond``) keeps a ``ConditionalUnet1D`` under ``model.`` and a
``LinearNormalizer`` under ``normalizer.`` in its state dict. The network is the one of
`dpadapt_jax.unet` (its docstring gives the wiring); the state dict's names and layouts are:

- ``Conv1d`` weight [out, in, k] -> ``nn.Conv`` kernel [k, in, out];
- ``ConvTranspose1d`` weight [in, out, k] -> ``nn.ConvTranspose`` kernel [k, in, out] with the
  taps reversed (PyTorch's transposed convolution is the gradient of a convolution; flax's,
  with ``transpose_kernel=False``, applies the kernel as stored);
- ``Linear`` weight [out, in] -> ``nn.Dense`` kernel [in, out]; ``GroupNorm`` weight -> scale;
- FiLM: PyTorch computes ``scale * h + bias`` (``cond_predict_scale=True``) or ``h + bias``
  (False); ours is ``(1 + scale) * h + bias``. So the scale half of the FiLM bias is
  shifted by one on the way in (and back on the way out), and an additive-only encoder gets
  a zero scale half: the same function, to float32 rounding.
- the normalizer: ``x_norm = scale * x + offset`` per dimension, which is
  `dpadapt_jax.normalizer`'s map with ``low = (-1 - offset) / scale`` and ``high = (1 -
  offset) / scale`` (exact for DP's "limits" mode, its constant dimensions included, and for
  its "gaussian" mode alike).

Arrays here are numpy; reading and writing ``.ckpt`` files (torch) is `benchmarks.import_dp`'s.
Every shape is checked against the config before anything is converted: a state dict of
another architecture is a ValueError naming the first key that differs.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dpadapt_jax import normalizer as nz
from dpadapt_jax.config import PolicyConfig

MODEL_PREFIX = "model."
DP_RANGE_EPS = 1e-4  # Diffusion Policy's LinearNormalizer: a narrower range is a constant
NORMALIZER_PREFIX = "normalizer.params_dict."

# (kind of layer, flax path under params, DP key) of every parameterized layer.
_CONV, _CONVT, _DENSE, _NORM, _FILM = "conv", "convT", "dense", "norm", "film"


def _res_block(flax_name: str, dp: str, has_residual: bool) -> list[tuple[str, tuple, str]]:
    layers = []
    for j, block in ((0, "block_1"), (1, "block_2")):
        layers.append((_CONV, (flax_name, block, "Conv_0"), f"{dp}.blocks.{j}.block.0"))
        layers.append((_NORM, (flax_name, block, "GroupNorm_0"), f"{dp}.blocks.{j}.block.1"))
    layers.append((_FILM, (flax_name, "film"), f"{dp}.cond_encoder.1"))
    if has_residual:
        layers.append((_CONV, (flax_name, "residual"), f"{dp}.residual_conv"))
    return layers


def layer_table(config: PolicyConfig) -> list[tuple[str, tuple, str]]:
    """Every layer of the UNet of ``config``: (kind, flax path, DP key without "model.")."""
    dims = config.down_dims
    layers = [
        (_DENSE, ("step_mlp_in",), "diffusion_step_encoder.1"),
        (_DENSE, ("step_mlp_out",), "diffusion_step_encoder.3"),
    ]
    ins = (config.action_dim, *dims[:-1])
    for i, (d_in, d_out) in enumerate(zip(ins, dims, strict=True)):
        layers += _res_block(f"down_{i}_res_1", f"down_modules.{i}.0", d_in != d_out)
        layers += _res_block(f"down_{i}_res_2", f"down_modules.{i}.1", False)
        if i < len(dims) - 1:
            layers.append((_CONV, (f"down_{i}_downsample",), f"down_modules.{i}.2.conv"))
    layers += _res_block("mid_res_1", "mid_modules.0", False)
    layers += _res_block("mid_res_2", "mid_modules.1", False)
    for j, level in enumerate(reversed(range(1, len(dims)))):
        layers += _res_block(f"up_{level}_res_1", f"up_modules.{j}.0", True)
        layers += _res_block(f"up_{level}_res_2", f"up_modules.{j}.1", False)
        layers.append((_CONVT, (f"up_{level}_upsample",), f"up_modules.{j}.2.conv"))
    layers.append((_CONV, ("final_block", "Conv_0"), "final_conv.0.block.0"))
    layers.append((_NORM, ("final_block", "GroupNorm_0"), "final_conv.0.block.1"))
    layers.append((_CONV, ("final_conv",), "final_conv.1"))
    return layers


def _dp_weight(kind: str, kernel: np.ndarray) -> np.ndarray:
    """Our kernel (or scale) -> DP's weight layout."""
    if kind == _CONV:
        return np.transpose(kernel, (2, 1, 0))  # [k, in, out] -> [out, in, k]
    if kind == _CONVT:
        return np.transpose(kernel[::-1], (1, 2, 0))  # [k, in, out] -> [in, out, k], reversed
    if kind in (_DENSE, _FILM):
        return kernel.T
    return kernel


def _our_kernel(kind: str, weight: np.ndarray) -> np.ndarray:
    """DP's weight -> our kernel (or scale)."""
    if kind == _CONV:
        return np.transpose(weight, (2, 1, 0))
    if kind == _CONVT:
        return np.ascontiguousarray(np.transpose(weight, (2, 0, 1))[::-1])
    if kind in (_DENSE, _FILM):
        return weight.T
    return weight


def _node(tree: Mapping, path: tuple) -> Mapping:
    for name in path:
        tree = tree[name]
    return tree


def params_to_state_dict(config: PolicyConfig, params: Any) -> dict[str, np.ndarray]:
    """A state policy's Flax parameters -> DP's ``model.*`` state dict (float32 numpy)."""
    _check_state_policy(config)
    tree = params["params"]
    out = {}
    for kind, path, key in layer_table(config):
        node = _node(tree, path)
        weight_name = "scale" if kind == _NORM else "kernel"
        weight = np.asarray(node[weight_name], np.float32)
        bias = np.asarray(node["bias"], np.float64)
        if kind == _FILM:  # ours (1 + s) h + b -> DP's s' h + b: s' = 1 + s
            half = bias.shape[0] // 2
            bias = np.concatenate([bias[:half] + 1.0, bias[half:]])
        out[f"{MODEL_PREFIX}{key}.weight"] = np.ascontiguousarray(_dp_weight(kind, weight))
        out[f"{MODEL_PREFIX}{key}.bias"] = bias.astype(np.float32)
    return out


def expected_shapes(config: PolicyConfig, cond_predict_scale: bool = True) -> dict[str, tuple]:
    """DP's ``model.*`` key -> shape for the UNet of ``config``."""
    _check_state_policy(config)
    import jax

    from dpadapt_jax.policy import init_params

    shapes = jax.eval_shape(lambda: init_params(config, jax.random.key(0)))["params"]
    out = {}
    for kind, path, key in layer_table(config):
        node = _node(shapes, path)
        weight = node["scale" if kind == _NORM else "kernel"].shape
        bias = node["bias"].shape
        if kind in (_CONV, _CONVT):
            k, c_in, c_out = weight
            weight = (c_out, c_in, k) if kind == _CONV else (c_in, c_out, k)
        elif kind in (_DENSE, _FILM):
            weight = weight[::-1]
        if kind == _FILM and not cond_predict_scale:
            weight, bias = (weight[0] // 2, weight[1]), (bias[0] // 2,)
        out[f"{MODEL_PREFIX}{key}.weight"] = tuple(weight)
        out[f"{MODEL_PREFIX}{key}.bias"] = tuple(bias)
    return out


def params_from_state_dict(
    config: PolicyConfig, state_dict: Mapping[str, np.ndarray], cond_predict_scale: bool = True
) -> dict:
    """DP's ``model.*`` state dict -> our Flax parameters for ``config``; ValueError naming
    the first missing key or the first shape that is not the config's."""
    want = expected_shapes(config, cond_predict_scale)
    for key, shape in want.items():
        if key not in state_dict:
            raise ValueError(f"the state dict has no {key!r} (expected shape {shape})")
        got = tuple(np.shape(state_dict[key]))
        if got != shape:
            raise ValueError(f"{key!r} has shape {got}, the config's network needs {shape}")
    extra = sorted(k for k in state_dict if k.startswith(MODEL_PREFIX) and k not in want)
    if extra:
        raise ValueError(
            f"the state dict has layers this network lacks, first {extra[0]!r} (a local "
            "condition encoder, or obs_as_global_cond=False, is not supported)"
        )
    tree: dict = {}
    for kind, path, key in layer_table(config):
        weight = np.asarray(state_dict[f"{MODEL_PREFIX}{key}.weight"], np.float32)
        bias = np.asarray(state_dict[f"{MODEL_PREFIX}{key}.bias"], np.float64)
        kernel = _our_kernel(kind, weight)
        if kind == _FILM:
            if cond_predict_scale:  # DP's s' h + b -> ours (1 + s) h + b: s = s' - 1
                half = bias.shape[0] // 2
                bias = np.concatenate([bias[:half] - 1.0, bias[half:]])
            else:  # DP's h + b: a zero scale half
                kernel = np.concatenate([np.zeros_like(kernel), kernel], axis=1)
                bias = np.concatenate([np.zeros_like(bias), bias])
        node = tree
        for name in path:
            node = node.setdefault(name, {})
        node["scale" if kind == _NORM else "kernel"] = np.ascontiguousarray(kernel)
        node["bias"] = bias.astype(np.float32)
    return {"params": tree}


def normalizer_to_state_dict(normalizer: nz.PolicyNormalizer) -> dict[str, np.ndarray]:
    """Our normalizer -> DP's ``normalizer.params_dict.{obs,action}.{scale,offset}``."""
    out = {}
    for part in ("obs", "action"):
        norm = getattr(normalizer, part)
        low, high = np.asarray(norm.low, np.float64), np.asarray(norm.high, np.float64)
        span = high - low
        constant = span < nz.RANGE_EPS
        scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        # a constant dimension maps to 0 in ours: offset -low (DP's own convention for it)
        offset = np.where(constant, -low, -1.0 - scale * low)
        out[f"{NORMALIZER_PREFIX}{part}.scale"] = scale.astype(np.float32)
        out[f"{NORMALIZER_PREFIX}{part}.offset"] = offset.astype(np.float32)
        # DP keeps the fitted statistics too; ours has no mean and std: midpoint, range / 4
        stats = {"min": low, "max": high, "mean": (low + high) / 2, "std": span / 4}
        for name, value in stats.items():
            out[f"{NORMALIZER_PREFIX}{part}.input_stats.{name}"] = value.astype(np.float32)
    return out


def normalizer_from_state_dict(
    state_dict: Mapping[str, np.ndarray], obs_dim: int, action_dim: int
) -> nz.PolicyNormalizer:
    """DP's linear normalizer -> ours (`nz.PolicyNormalizer`); ValueError on a missing key, a
    wrong shape or a zero or non-finite scale."""
    parts = {}
    for part, dim in (("obs", obs_dim), ("action", action_dim)):
        arrays = {}
        for field in ("scale", "offset"):
            key = f"{NORMALIZER_PREFIX}{part}.{field}"
            if key not in state_dict:
                raise ValueError(f"the state dict has no {key!r} (DP's LinearNormalizer)")
            arr = np.asarray(state_dict[key], np.float64).reshape(-1)
            if arr.shape != (dim,):
                raise ValueError(
                    f"{key!r} has shape {np.shape(state_dict[key])}, expected ({dim},)"
                )
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{key!r} holds NaN or inf")
            arrays[field] = arr
        scale, offset = arrays["scale"], arrays["offset"]
        if np.any(scale <= 0):
            raise ValueError(f"{NORMALIZER_PREFIX}{part}.scale has entries <= 0")
        lo, hi = (-1.0 - offset) / scale, (1.0 - offset) / scale
        # DP's "limits" mode passes a dimension whose fitted range is under its range_eps
        # (1e-4) through with scale 1 and offset -min; it is a constant, as ours keeps it
        smin = state_dict.get(f"{NORMALIZER_PREFIX}{part}.input_stats.min")
        smax = state_dict.get(f"{NORMALIZER_PREFIX}{part}.input_stats.max")
        if smin is not None and smax is not None:
            smin = np.asarray(smin, np.float64).reshape(-1)
            smax = np.asarray(smax, np.float64).reshape(-1)
            if smin.shape == smax.shape == (dim,):
                constant = (smax - smin < DP_RANGE_EPS) & (scale == 1.0) & (offset == -smin)
                lo, hi = np.where(constant, smin, lo), np.where(constant, smin, hi)
        parts[part] = nz.Normalizer(low=lo.astype(np.float32), high=hi.astype(np.float32))
    return nz.PolicyNormalizer(obs=parts["obs"], action=parts["action"])


def infer_architecture(state_dict: Mapping[str, np.ndarray]) -> dict:
    """What the state dict's shapes say of its UNet: down_dims, kernel_size,
    step_embed_dim, the global condition's size, action_dim and whether the FiLM predicts a
    scale (n_groups, the chunk shapes and the sampler are not in the weights)."""

    def shape(key):
        key = MODEL_PREFIX + key
        if key not in state_dict:
            raise ValueError(
                f"the state dict has no {key!r}: not a Diffusion Policy ConditionalUnet1D"
            )
        return tuple(np.shape(state_dict[key]))

    dims = []
    while f"{MODEL_PREFIX}down_modules.{len(dims)}.0.blocks.0.block.0.weight" in state_dict:
        dims.append(shape(f"down_modules.{len(dims)}.0.blocks.0.block.0.weight")[0])
    if not dims:
        raise ValueError("the state dict has no model.down_modules: not a ConditionalUnet1D")
    out_ch, action_dim, kernel = shape("down_modules.0.0.blocks.0.block.0.weight")
    embed = shape("diffusion_step_encoder.3.weight")[0]
    film_out, cond_dim = shape("down_modules.0.0.cond_encoder.1.weight")
    return {
        "down_dims": tuple(int(d) for d in dims),
        "kernel_size": int(kernel),
        "step_embed_dim": int(embed),
        "global_cond_dim": int(cond_dim - embed),
        "action_dim": int(action_dim),
        "cond_predict_scale": bool(film_out == 2 * out_ch),
    }


def _check_state_policy(config: PolicyConfig) -> None:
    if config.kind != "diffusion" or config.vision is not None:
        raise ValueError(
            "only a state diffusion policy (kind 'diffusion', no vision) has Diffusion "
            "Policy's low-dimensional layout"
        )
