"""ConditionalUnet1D: the denoiser network of Diffusion Policy (low-dim variant), in Flax linen.

The chunk [B, H, Da] is treated as a 1-D signal over the horizon with Da channels. A global
condition (the sinusoidal embedding of the diffusion step through an MLP, concatenated with
the flattened To observations) modulates every residual block by FiLM.

FiLM convention: ``h <- (1 + scale) * h + bias`` per channel, with (scale, bias) = a linear
map of Mish(condition). Zero FiLM parameters (kernel and bias of that linear map) are
therefore the identity modulation: the block is then the plain, unconditioned residual block
``conv_block_2(conv_block_1(x)) + residual(x)``, and if every block's FiLM parameters are zero
the network's output does not depend on the condition at all. (Diffusion Policy's own
``scale * h + bias`` would instead zero the first branch.) Tested in tests/test_unet.py.

Layout: channels last (flax), so a Conv1d over the horizon is ``nn.Conv`` with a 1-tuple
kernel. The wiring is Diffusion Policy's: down level i has two residual blocks to
down_dims[i] channels, then (except at the last level) a stride-2 conv (kernel 3); middle: two
residual blocks; up level i (last to 1): concatenate down level i's output, two residual
blocks to down_dims[i-1] channels, a stride-2 transposed conv (kernel 4); then a conv block
and a 1x1 conv back to Da channels. H must be a multiple of 2 ** (len(down_dims) - 1)
(``PolicyConfig`` checks).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

GROUPNORM_EPS = 1e-5  # PyTorch's GroupNorm default, which Diffusion Policy trains with


def mish(x: jax.Array) -> jax.Array:
    return x * jnp.tanh(jax.nn.softplus(x))


def sinusoidal_embedding(timesteps: jax.Array, dim: int) -> jax.Array:
    """Timesteps [B] -> [B, dim]: sin of dim/2 geometric frequencies (1 to 1/10000), then cos."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half) / (half - 1))
    angles = timesteps.astype(jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


class Conv1dBlock(nn.Module):
    """Conv1d ('same' padding) -> GroupNorm -> Mish; [B, L, C_in] -> [B, L, features]."""

    features: int
    kernel_size: int
    n_groups: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Conv(self.features, (self.kernel_size,), padding="SAME")(x)
        x = nn.GroupNorm(num_groups=self.n_groups, epsilon=GROUPNORM_EPS)(x)
        return mish(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM between them, plus a residual path.

    x [B, L, C_in], cond [B, C_cond] -> [B, L, features]. The FiLM layer is the submodule
    named ``film`` (a Dense to 2 * features: scale first, then bias).
    """

    features: int
    kernel_size: int
    n_groups: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block_1")(x)
        film = nn.Dense(2 * self.features, name="film")(mish(cond))
        scale, bias = jnp.split(film[:, None, :], 2, axis=-1)
        h = (1.0 + scale) * h + bias
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block_2")(h)
        if x.shape[-1] != self.features:
            x = nn.Conv(self.features, (1,), name="residual")(x)
        return h + x


class ConditionalUnet1D(nn.Module):
    """Denoiser eps_theta(x_t, t, obs): sample [B, H, Da], timesteps [B] or [], cond [B, To*Do].

    Returns the predicted noise [B, H, Da].
    """

    action_dim: int
    down_dims: tuple[int, ...]
    kernel_size: int
    n_groups: int
    step_embed_dim: int

    @nn.compact
    def __call__(self, sample: jax.Array, timesteps: jax.Array, global_cond: jax.Array):
        batch = sample.shape[0]
        timesteps = jnp.broadcast_to(jnp.asarray(timesteps), (batch,))
        step = sinusoidal_embedding(timesteps, self.step_embed_dim)
        step = nn.Dense(4 * self.step_embed_dim, name="step_mlp_in")(step)
        step = nn.Dense(self.step_embed_dim, name="step_mlp_out")(mish(step))
        cond = jnp.concatenate([step, global_cond.astype(step.dtype)], axis=-1)

        def res_block(features, name):
            return ConditionalResidualBlock1D(features, self.kernel_size, self.n_groups, name=name)

        x = sample
        skips = []
        n_levels = len(self.down_dims)
        for level, features in enumerate(self.down_dims):
            x = res_block(features, f"down_{level}_res_1")(x, cond)
            x = res_block(features, f"down_{level}_res_2")(x, cond)
            skips.append(x)
            if level < n_levels - 1:
                x = nn.Conv(
                    features, (3,), strides=(2,), padding=((1, 1),), name=f"down_{level}_downsample"
                )(x)
        mid = self.down_dims[-1]
        x = res_block(mid, "mid_res_1")(x, cond)
        x = res_block(mid, "mid_res_2")(x, cond)
        # As Diffusion Policy: up level i joins the skip of down level i (same length), then
        # upsamples to level i - 1; the full-resolution skip of level 0 is not used.
        for level in reversed(range(1, n_levels)):
            features = self.down_dims[level - 1]
            x = jnp.concatenate([x, skips[level]], axis=-1)
            x = res_block(features, f"up_{level}_res_1")(x, cond)
            x = res_block(features, f"up_{level}_res_2")(x, cond)
            # Padding k - 1 - p = 2 per side is PyTorch's ConvTranspose1d(k=4, s=2, p=1): L -> 2L.
            x = nn.ConvTranspose(
                features, (4,), strides=(2,), padding=((2, 2),), name=f"up_{level}_upsample"
            )(x)
        x = Conv1dBlock(self.down_dims[0], self.kernel_size, self.n_groups, name="final_block")(x)
        return nn.Conv(self.action_dim, (1,), name="final_conv")(x)
