"""Deterministic behaviour-cloning baseline (the BC-z analogue): an MLP from observations to chunks.

Same inputs and outputs as the diffusion policy (flattened To observations -> an [H, Da]
chunk, both normalized), trained by MSE with the same loop, optimiser and checkpoint format.
Being a regression, it averages multimodal demonstrations, which the benchmark's `bc` row
is there to show.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from dpadapt_jax.unet import mish


class BCMLP(nn.Module):
    """obs_cond [B, To*Do] -> chunk [B, H, Da]; Dense+Mish per hidden size, then linear."""

    hidden_dims: tuple[int, ...]
    horizon: int
    action_dim: int

    @nn.compact
    def __call__(self, obs_cond: jax.Array) -> jax.Array:
        x = obs_cond
        for i, width in enumerate(self.hidden_dims):
            x = mish(nn.Dense(width, name=f"hidden_{i}")(x))
        x = nn.Dense(self.horizon * self.action_dim, name="out")(x)
        return x.reshape(x.shape[0], self.horizon, self.action_dim)


def bc_loss(predict_fn, obs_cond: jax.Array, action: jax.Array) -> jax.Array:
    """MSE between ``predict_fn(obs_cond [B, To*Do]) -> [B, H, Da]`` and action [B, H, Da]."""
    return jnp.mean(jnp.square(predict_fn(obs_cond) - action))
