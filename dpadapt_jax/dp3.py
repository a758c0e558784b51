"""DP3's observation encoder in Flax: a PointNet for the point cloud, an MLP for the state.

Followed from the 3D Diffusion Policy (DP3) reference code (repository
YanjieZe/3D-Diffusion-Policy, ``diffusion_policy_3d/model/vision/pointnet_extractor.py``:
``PointNetEncoderXYZ``, ``DP3Encoder``, ``create_mlp``; the settings of
``diffusion_policy_3d/config/dp3.yaml``: ``use_layernorm: true``, ``final_norm: layernorm``,
``encoder_output_dim: 64``, ``state_mlp_size`` (64, 64), xyz only):

- `PointNet`: per point, Dense -> LayerNorm -> ReLU for each of the channels (64, 128, 256);
  the last block has its ReLU too. Then the max over the points, then Dense(out_dim) ->
  LayerNorm with no activation after it.
- `StateMLP`: Dense(64) -> ReLU -> Dense(64): ReLU between layers, none after the last, no
  norm (``create_mlp`` of ``state_mlp_size[:-1]`` hidden layers and a linear output).
- `PointCloudCondition`: each of the ``To`` observation frames is encoded on its own
  (DP3 folds ``[B, To]`` into the batch), the point feature and the state feature are
  concatenated per frame, ``[out_dim + state_dims[-1]]``, and the frames are laid end to end
  (DP3's ``reshape(B, -1)``): the global condition of a FiLM U-Net.

Where this differs from DP3:

- A mask. ``cloud_ok [B, To, N]`` marks the points that count: the others are set to a very
  negative value before the max, so they change nothing, and a frame with no ok point gets
  a zero point feature (``out_dim`` zeros, after the final norm). DP3 has fixed-size clouds
  padded with zero points, which do enter the max.
- Initialisation: Flax's defaults (LeCun-normal kernels, zero biases) where PyTorch's
  ``nn.Linear`` draws kernels and biases uniformly in +-1/sqrt(fan_in).
- LayerNorm epsilon: Flax's 1e-6 where PyTorch uses 1e-5.
- Normalisation stays outside: DP3 feeds the encoder clouds and states scaled per axis to
  [-1, 1] by limits fitted on the dataset (its ``LinearNormalizer``, mode ``limits``, for
  ``point_cloud`` and ``agent_pos`` alike); the caller does that here.
- Not carried over: colour channels (``use_pc_color``), the imagined-robot points and the
  Uni3D backbone.

Parameters with the defaults: 59,072 in the point encoder (Dense 3->64, 64->128, 128->256,
256->64 and their four LayerNorms) and ``64 * Ds + 4,224`` in the state MLP: 63,936 in all for
the 10-dimensional robot part of this repository's observations (flange position, 6D
rotation, gripper width). The count does not depend on ``To`` or ``N``; the test checks it.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# Not-ok points are set to this before the max-pool: below any feature a LayerNorm -> ReLU
# block gives (>= 0), and finite, so no inf - inf appears in a gradient.
_MASKED = -1e9


class PointNet(nn.Module):
    """DP3's point encoder: ``points [..., N, 3]``, ``ok [..., N]`` -> ``[..., out_dim]``.

    Symmetric in the points (a shared per-point MLP, then a max), so reordering a frame's
    points leaves its feature as it was.
    """

    channels: Sequence[int] = (64, 128, 256)
    out_dim: int = 64

    @nn.compact
    def __call__(self, points: jax.Array, ok: jax.Array | None = None) -> jax.Array:
        x = points
        for width in self.channels:
            x = nn.relu(nn.LayerNorm()(nn.Dense(width)(x)))
        if ok is None:
            ok = jnp.ones(x.shape[:-1], bool)
        ok = jnp.asarray(ok, bool)
        pooled = jnp.max(jnp.where(ok[..., None], x, _MASKED), axis=-2)
        feature = nn.LayerNorm()(nn.Dense(self.out_dim)(pooled))
        return jnp.where(ok.any(axis=-1, keepdims=True), feature, 0.0)


class StateMLP(nn.Module):
    """DP3's state MLP: Dense layers of ``dims`` with a ReLU between two, none after the last."""

    dims: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, state: jax.Array) -> jax.Array:
        x = state
        for i, width in enumerate(self.dims):
            x = nn.Dense(width)(x)
            if i < len(self.dims) - 1:
                x = nn.relu(x)
        return x


class PointCloudCondition(nn.Module):
    """The global condition from ``To`` frames of point clouds and robot states.

    ``clouds [B, To, N, C]`` (x, y, z and any further per-point channels, such as the grasp
    map's mask), ``cloud_ok [B, To, N]`` bool, ``state [B, To, Ds]`` ->
    ``[B, To * (out_dim + state_dims[-1])]``: frame 0's point feature, frame 0's state
    feature, frame 1's point feature, and so on. One `PointNet` and one `StateMLP` are shared
    by all frames.
    """

    point_channels: Sequence[int] = (64, 128, 256)
    out_dim: int = 64
    state_dims: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, clouds: jax.Array, cloud_ok: jax.Array, state: jax.Array) -> jax.Array:
        if clouds.ndim != 4 or clouds.shape[-1] < 3:
            raise ValueError(f"clouds must be [B, To, N, C >= 3], got shape {clouds.shape}")
        if cloud_ok.shape != clouds.shape[:-1]:
            raise ValueError(f"cloud_ok must be {clouds.shape[:-1]}, got {cloud_ok.shape}")
        if state.ndim != 3 or state.shape[:2] != clouds.shape[:2]:
            raise ValueError(
                f"state must be [B, To, Ds] = {clouds.shape[:2]} + [Ds], got {state.shape}"
            )
        points = PointNet(self.point_channels, self.out_dim, name="point_encoder")(clouds, cloud_ok)
        states = StateMLP(self.state_dims, name="state_mlp")(state)
        frames = jnp.concatenate([points, states], axis=-1)  # [B, To, out_dim + Ds_out]
        return frames.reshape(frames.shape[0], -1)


def param_count(params) -> int:
    """The number of scalars in a parameter tree."""
    return sum(int(p.size) for p in jax.tree_util.tree_leaves(params))
