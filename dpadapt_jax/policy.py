"""The policy: observation history -> action chunk, owning the network and the normalizer.

``predict_action`` is pure and traceable: jit it with the config (and hook) static, e.g.
``jax.jit(predict_action, static_argnums=0, static_argnames="hook")``, and vmap it over
(obs_history, key) and, if batched, context: ``jax.vmap(f, in_axes=(None, None, None, 0, 0))``.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dpadapt_jax import normalizer as nz
from dpadapt_jax.bc import BCMLP
from dpadapt_jax.config import PolicyConfig
from dpadapt_jax.diffusion import Hook, cosine_schedule, ddim_sample
from dpadapt_jax.unet import ConditionalUnet1D


def make_model(config: PolicyConfig) -> nn.Module:
    """The network of ``config.kind``: ConditionalUnet1D (eps_theta) or BCMLP."""
    if config.kind == "diffusion":
        return ConditionalUnet1D(
            action_dim=config.action_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
            step_embed_dim=config.step_embed_dim,
        )
    return BCMLP(
        hidden_dims=config.bc_hidden_dims, horizon=config.horizon, action_dim=config.action_dim
    )


@functools.partial(jax.jit, static_argnums=0)
def init_params(config: PolicyConfig, key: jax.Array) -> Any:
    """Fresh network parameters (a pytree of float32 arrays); jitted, as eager flax init
    dispatches (and compiles) op by op."""
    cond = jnp.zeros((1, config.obs_cond_dim), jnp.float32)
    model = make_model(config)
    if config.kind == "diffusion":
        chunk = jnp.zeros((1, config.horizon, config.action_dim), jnp.float32)
        return model.init(key, chunk, jnp.zeros((1,), jnp.int32), cond)
    return model.init(key, cond)


def sample_normalized_chunk(
    config: PolicyConfig,
    params: Any,
    obs_cond: jax.Array,
    key: jax.Array,
    *,
    hook: Hook | None = None,
    hook_mask: jax.Array | None = None,
    context: Any = None,
    hook_state: Any = None,
) -> jax.Array | tuple[jax.Array, Any]:
    """Normalized chunk [H, Da] for a normalized, flattened observation history [To*Do].

    Diffusion: K DDIM steps from noise drawn from ``key`` (hook contract in
    ``dpadapt_jax.diffusion``; the hook sees normalized chunks, so a hook that needs data
    units should carry the normalizer in ``context``). With ``hook_state`` given the hook is
    stateful and ``(chunk, hook_state)`` is returned. BC: one forward pass; a hook is an error.
    """
    model = make_model(config)
    if config.kind == "bc":
        if hook is not None or hook_mask is not None or hook_state is not None:
            raise ValueError("the bc policy has no denoising steps: hook must be None")
        return model.apply(params, obs_cond[None])[0]
    key_init, key_steps = jax.random.split(key)
    x_init = jax.random.normal(key_init, (config.horizon, config.action_dim), jnp.float32)

    def eps_fn(x, t):
        return model.apply(params, x[None], t, obs_cond[None])[0]

    return ddim_sample(
        eps_fn,
        cosine_schedule(config.num_train_timesteps),
        x_init,
        key_steps,
        num_inference_steps=config.num_inference_steps,
        eta=config.ddim_eta,
        clip_sample=config.clip_sample,
        hook=hook,
        hook_mask=hook_mask,
        context=context,
        hook_state=hook_state,
    )


def predict_action(
    config: PolicyConfig,
    params: Any,
    normalizer: nz.PolicyNormalizer,
    obs_history: jax.Array,
    key: jax.Array,
    *,
    hook: Hook | None = None,
    hook_mask: jax.Array | None = None,
    context: Any = None,
) -> jax.Array:
    """Action chunk [H, Da] in data units for obs_history [To, Do] in data units."""
    expected = (config.n_obs_steps, config.obs_dim)
    if obs_history.shape != expected:
        raise ValueError(f"obs_history has shape {obs_history.shape}, expected {expected}")
    obs_cond = nz.normalize(normalizer.obs, obs_history).reshape(-1)
    chunk = sample_normalized_chunk(
        config, params, obs_cond, key, hook=hook, hook_mask=hook_mask, context=context
    )
    return nz.unnormalize(normalizer.action, chunk)


def executed_actions(config: PolicyConfig, chunk: jax.Array) -> jax.Array:
    """The Ta executed steps of a chunk [..., H, Da] -> [..., Ta, Da]: steps To-1 .. To-2+Ta.

    Step To - 1 of the chunk is aligned with the latest observation (Diffusion Policy).
    """
    start = config.n_obs_steps - 1
    return chunk[..., start : start + config.n_action_steps, :]
