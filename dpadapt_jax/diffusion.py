"""DDPM training objective and the DDIM sampler (one ``lax.scan``) with a per-step hook.

Conventions follow diffusers as configured by Diffusion Policy: T = 100 train timesteps,
``squaredcos_cap_v2`` betas clipped at 0.999, epsilon prediction; DDIM with "leading" spacing
(timesteps (K - 1) * T // K, ..., T // K, 0), ``set_alpha_to_one`` (the step after t = 0
lands on alpha_bar = 1), eta = 0 and x0 clipped to [-1, 1] by default, and the predicted
epsilon left unclipped in the update (diffusers' ``use_clipped_model_output=False``).

Hook contract (used by projection and guidance)::

    hook(i, chunk, context, step) -> chunk

is called after the DDIM update of execution step i (int32 scalar, 0 = first = noisiest,
K - 1 = last), only where ``hook_mask[i]`` is true. ``chunk`` is the updated sample
x_{t_prev} in the network's normalized units with the sampler's shape (e.g. [H, Da] or
[B, H, Da]); ``context`` is the caller's pytree, passed through untouched; ``step`` is a
``DDIMStep`` with the step's timestep, prev_timestep, alpha_bar_prev, the predicted x0 and
epsilon. The hook must return an array of the chunk's shape and dtype, and the sampler goes on
from it. ``hook_mask`` [K] is traced data: different masks reuse one compiled program. With
an unbatched mask the hook runs (``lax.cond``) only at masked steps; if the mask is batched
under ``vmap``, ``cond`` becomes a select and the hook is evaluated at every step, its result
kept only where the mask is true. ``last_steps_mask(K, n)`` builds the paper's "last n steps".

Stateful hooks: with ``hook_state`` (any pytree) given, the hook is called as
``hook(i, chunk, context, step, hook_state) -> (chunk, hook_state)``, the state is carried
through the scan (unchanged at unmasked steps), and the sampler returns ``(sample,
hook_state)``; e.g. a projection accumulating its solver statistics over the steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

MAX_BETA = 0.999  # diffusers' clip of the cosine schedule's betas near t = T


@struct.dataclass
class NoiseSchedule:
    """betas, alphas_cumprod (alpha_bar): float32 [T]."""

    betas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_train_timesteps(self) -> int:
        return int(self.betas.shape[0])


@struct.dataclass
class DDIMStep:
    """What a hook sees of DDIM step i besides the chunk.

    timestep, prev_timestep: int32 [] (prev_timestep = -1 at the last step);
    alpha_bar_prev: float32 [] (1 at the last step); x0: the predicted clean chunk (clipped
    if the sampler clips), eps: the predicted noise, both of the chunk's shape.
    """

    timestep: jax.Array
    prev_timestep: jax.Array
    alpha_bar_prev: jax.Array
    x0: jax.Array
    eps: jax.Array


Hook = Callable[[jax.Array, jax.Array, Any, DDIMStep], jax.Array]
EpsFn = Callable[[jax.Array, jax.Array], jax.Array]


def cosine_schedule(num_train_timesteps: int = 100) -> NoiseSchedule:
    """``squaredcos_cap_v2``: beta_i = min(1 - f((i+1)/T) / f(i/T), 0.999), f(s) =
    cos((s + 0.008) / 1.008 * pi / 2) ** 2; computed in float64, stored as float32."""

    def f(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    steps = num_train_timesteps
    betas = np.array([min(1 - f((i + 1) / steps) / f(i / steps), MAX_BETA) for i in range(steps)])
    return NoiseSchedule(
        betas=jnp.asarray(betas, jnp.float32),
        alphas_cumprod=jnp.asarray(np.cumprod(1.0 - betas), jnp.float32),
    )


def add_noise(schedule: NoiseSchedule, x0: jax.Array, eps: jax.Array, t: jax.Array) -> jax.Array:
    """Forward process q(x_t | x0): x0, eps [B, ...], t int [B] -> x_t [B, ...]."""
    abar = schedule.alphas_cumprod[t].reshape(t.shape + (1,) * (x0.ndim - t.ndim))
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * eps


def ddpm_loss(eps_fn: EpsFn, schedule: NoiseSchedule, x0: jax.Array, key: jax.Array):
    """Epsilon-prediction MSE for clean chunks x0 [B, H, Da]; t ~ U{0..T-1} per sample.

    ``eps_fn(x_t [B, H, Da], t [B]) -> eps [B, H, Da]``. Returns a float32 scalar.
    """
    key_t, key_eps = jax.random.split(key)
    t = jax.random.randint(key_t, x0.shape[:1], 0, schedule.num_train_timesteps)
    eps = jax.random.normal(key_eps, x0.shape, x0.dtype)
    pred = eps_fn(add_noise(schedule, x0, eps, t), t)
    return jnp.mean(jnp.square(pred - eps))


def ddim_timesteps(num_train_timesteps: int, num_inference_steps: int) -> np.ndarray:
    """Leading spacing: int32 [K], e.g. T=100, K=10 -> 90, 80, ..., 0."""
    ratio = num_train_timesteps // num_inference_steps
    return (np.arange(num_inference_steps)[::-1] * ratio).astype(np.int32)


def last_steps_mask(num_inference_steps: int, n: int) -> jax.Array:
    """bool [K], true at the last n executed steps (projection in the last K_proj steps)."""
    return jnp.arange(num_inference_steps) >= num_inference_steps - n


def ddim_sample(
    eps_fn: EpsFn,
    schedule: NoiseSchedule,
    x_init: jax.Array,
    key: jax.Array,
    *,
    num_inference_steps: int = 10,
    eta: float | jax.Array = 0.0,
    clip_sample: bool = True,
    hook: Hook | None = None,
    hook_mask: jax.Array | None = None,
    context: Any = None,
    hook_state: Any = None,
) -> jax.Array | tuple[jax.Array, Any]:
    """Run K DDIM steps from x_init (pure noise, any shape, e.g. [H, Da] or [B, H, Da]).

    ``eps_fn(x_t, t) -> eps`` with t an int32 scalar; ``key`` draws the eta > 0 noise (one
    fold per step). ``hook`` / ``hook_mask`` [K] / ``context`` / ``hook_state``: see the
    module docstring; without a mask the hook runs at every step. Returns the final sample
    (same shape), or ``(sample, hook_state)`` when ``hook_state`` is given.
    """
    if hook is None and hook_mask is not None:
        raise ValueError("hook_mask was given without a hook")
    if hook is None and hook_state is not None:
        raise ValueError("hook_state was given without a hook")
    stateful = hook_state is not None
    steps = num_inference_steps
    timesteps = ddim_timesteps(schedule.num_train_timesteps, steps)
    prev_timesteps = timesteps - schedule.num_train_timesteps // steps
    if hook_mask is None:
        hook_mask = jnp.ones((steps,), bool)
    hook_mask = jnp.asarray(hook_mask)
    if hook_mask.shape != (steps,):
        raise ValueError(f"hook_mask has shape {hook_mask.shape}, expected ({steps},)")
    abar = schedule.alphas_cumprod

    def body(carry, inputs):
        x, state = carry
        i, t, t_prev, apply_hook = inputs
        eps = eps_fn(x, t)
        a_t = abar[t]
        a_prev = jnp.where(t_prev >= 0, abar[jnp.maximum(t_prev, 0)], 1.0)
        x0 = (x - jnp.sqrt(1.0 - a_t) * eps) / jnp.sqrt(a_t)
        if clip_sample:
            x0 = jnp.clip(x0, -1.0, 1.0)
        variance = (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev)
        std = eta * jnp.sqrt(variance)
        noise = jax.random.normal(jax.random.fold_in(key, i), x.shape, x.dtype)
        direction = jnp.sqrt(jnp.maximum(1.0 - a_prev - std**2, 0.0)) * eps
        x = (jnp.sqrt(a_prev) * x0 + direction + std * noise).astype(x_init.dtype)
        if hook is not None:
            info = DDIMStep(timestep=t, prev_timestep=t_prev, alpha_bar_prev=a_prev, x0=x0, eps=eps)

            def apply(c):
                if stateful:
                    return hook(i, c[0], context, info, c[1])
                return hook(i, c[0], context, info), c[1]

            x, state = jax.lax.cond(apply_hook, apply, lambda c: c, (x, state))
        return (x, state), None

    xs = (
        jnp.arange(steps, dtype=jnp.int32),
        jnp.asarray(timesteps),
        jnp.asarray(prev_timesteps),
        hook_mask,
    )
    (x, state), _ = jax.lax.scan(body, (x_init, hook_state), xs)
    return (x, state) if stateful else x
