"""The policy: observation history -> action chunk, owning the network and the normalizer.

The shipped networks are two instances of the benchmark's policy interface
(`dpadapt_jax.interface`): `FlaxDiffusion` (level 2, a denoiser: ConditionalUnet1D, with
DP3's encoder for a point-cloud policy) and `FlaxBC` (level 1, an actor: one MLP pass).
`as_policy` turns a `PolicyConfig` into its instance; the functions below take either.

``predict_action`` is pure and traceable: jit it with the config (and hook) static, e.g.
``jax.jit(predict_action, static_argnums=0, static_argnames="hook")``, and vmap it over
(obs_history, key) and, if batched, context: ``jax.vmap(f, in_axes=(None, None, None, 0, 0))``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from dpadapt_jax import interface
from dpadapt_jax import normalizer as nz
from dpadapt_jax.bc import BCMLP
from dpadapt_jax.config import PolicyConfig
from dpadapt_jax.diffusion import Hook, cosine_schedule, ddim_sample
from dpadapt_jax.dp3 import PointCloudCondition
from dpadapt_jax.ggcnn import init_ggcnn
from dpadapt_jax.unet import ConditionalUnet1D
from envs import INIT_COMPILER_OPTIONS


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


def make_encoder(config: PolicyConfig) -> PointCloudCondition:
    """DP3's encoder of a point-cloud policy (``config.vision`` must be set)."""
    v = config.vision
    return PointCloudCondition(
        point_channels=v.point_channels, out_dim=v.point_out_dim, state_dims=v.state_mlp_dims
    )


def init_params(config: PolicyConfig, key: jax.Array) -> Any:
    """Fresh parameters (a pytree of float32 arrays). A point-cloud policy's are
    ``{"network": ..., "encoder": ...}`` (the denoiser or MLP, and DP3's encoder, trained
    together); with a grasp map also ``"grasp"``, its GG-CNN (`dpadapt_jax.ggcnn`), which
    training loads and keeps frozen.

    Called on a concrete key it runs one compiled program (eager flax init dispatches, and
    compiles, op by op) with `envs.INIT_COMPILER_OPTIONS`; inside a traced function it is
    part of that function's program (XLA takes compiler options at the top level only)."""
    if isinstance(key, jax.core.Tracer):
        return _fresh_params(config, key)
    return _init_params_program(config, key)


def _fresh_params(config: PolicyConfig, key: jax.Array) -> Any:
    cond = jnp.zeros((1, config.obs_cond_dim), jnp.float32)
    model = make_model(config)
    k_net, k_enc = jax.random.split(key) if config.vision is not None else (key, None)
    if config.kind == "diffusion":
        chunk = jnp.zeros((1, config.horizon, config.action_dim), jnp.float32)
        net = model.init(k_net, chunk, jnp.zeros((1,), jnp.int32), cond)
    else:
        net = model.init(k_net, cond)
    if config.vision is None:
        return net
    v, to = config.vision, config.n_obs_steps
    clouds = jnp.zeros((1, to, v.cloud.n_points, v.point_dim), jnp.float32)
    ok = jnp.ones((1, to, v.cloud.n_points), bool)
    state = jnp.zeros((1, to, v.state_size), jnp.float32)
    params = {"network": net, "encoder": make_encoder(config).init(k_enc, clouds, ok, state)}
    if v.grasp_map is not None:
        params["grasp"] = init_ggcnn(v.grasp_map, jax.random.fold_in(key, 2))
    return params


_init_params_program = jax.jit(
    _fresh_params, static_argnums=0, compiler_options=INIT_COMPILER_OPTIONS
)


def grasp_params(config: PolicyConfig, params: Any) -> Any:
    """The GG-CNN weights of a policy with a grasp map (None without one)."""
    if config.vision is None or config.vision.grasp_map is None:
        return None
    return params["grasp"]


def network_params(config: PolicyConfig, params: Any) -> Any:
    """The denoiser's (or BC MLP's) part of ``params``."""
    return params if config.vision is None else params["network"]


def observation_condition(
    config: PolicyConfig,
    params: Any,
    obs_norm: jax.Array,
    clouds: jax.Array | None = None,
    cloud_ok: jax.Array | None = None,
) -> jax.Array:
    """The global condition [..., obs_cond_dim] of normalized observations [..., To, Do].

    A state policy flattens them. A point-cloud policy encodes each frame's cloud
    ([..., To, N, point_dim] world frame, ok [..., To, N]; x, y, z mapped from its crop box
    to [-1, 1]) and
    the robot-state part of its observation with DP3's encoder; leading axes are a batch.
    """
    if config.vision is None:
        return obs_norm.reshape(*obs_norm.shape[:-2], config.obs_cond_dim)
    if clouds is None or cloud_ok is None:
        raise ValueError("a point-cloud policy needs clouds and cloud_ok")
    lead = obs_norm.shape[:-2]
    state = obs_norm[..., : config.vision.state_size]
    clouds = config.vision.normalize_points(clouds)
    flat = (-1, config.n_obs_steps)
    cond = make_encoder(config).apply(
        params["encoder"],
        clouds.reshape(*flat, *clouds.shape[-2:]),
        cloud_ok.reshape(*flat, cloud_ok.shape[-1]),
        state.reshape(*flat, state.shape[-1]),
    )
    return cond.reshape(*lead, config.obs_cond_dim)


def sample_normalized_chunk(
    config: PolicyConfig | interface.Policy,
    params: Any,
    obs_cond: jax.Array,
    key: jax.Array,
    *,
    hook: Hook | None = None,
    hook_mask: jax.Array | None = None,
    context: Any = None,
    hook_state: Any = None,
) -> jax.Array | tuple[jax.Array, Any]:
    """Normalized chunk [H, Da] of a level-2 policy (a denoiser) for the global condition
    ``obs_cond`` (`observation_condition`: for a state policy the normalized, flattened
    history); the shipped BC (`FlaxBC`) runs its one forward pass.

    Diffusion: K DDIM steps from noise drawn from ``key`` (hook contract in
    ``dpadapt_jax.diffusion``; the hook sees normalized chunks, so a hook that needs data
    units should carry the normalizer in ``context``). With ``hook_state`` given the hook is
    stateful and ``(chunk, hook_state)`` is returned. BC: one forward pass; a hook is an error.
    """
    policy = as_policy(config)
    if isinstance(policy, FlaxBC):
        if hook is not None or hook_mask is not None or hook_state is not None:
            raise ValueError("the bc policy has no denoising steps: hook must be None")
        return policy.forward(params, obs_cond)
    if policy.level != "denoise":
        raise ValueError(f"policy {policy.name!r} is level {policy.level!r}: it has no denoiser")
    key_init, key_steps = jax.random.split(key)
    x_init = jax.random.normal(key_init, (policy.horizon, policy.action_dim), jnp.float32)

    def eps_fn(x, t):
        return policy.eps(params, x, t, obs_cond)

    return ddim_sample(
        eps_fn,
        cosine_schedule(policy.num_train_timesteps),
        x_init,
        key_steps,
        num_inference_steps=policy.num_inference_steps,
        eta=policy.ddim_eta,
        clip_sample=policy.clip_sample,
        hook=hook,
        hook_mask=hook_mask,
        context=context,
        hook_state=hook_state,
    )


def predict_action(
    config: PolicyConfig | interface.Policy,
    params: Any,
    normalizer: nz.PolicyNormalizer,
    obs_history: jax.Array,
    key: jax.Array,
    *,
    hook: Hook | None = None,
    hook_mask: jax.Array | None = None,
    context: Any = None,
    clouds: jax.Array | None = None,
    cloud_ok: jax.Array | None = None,
) -> jax.Array:
    """Action chunk [H, Da] in data units for obs_history [To, Do] in data units (and, for a
    point-cloud policy, the frames' clouds [To, N, C] and ok [To, N]); no adaptation, no
    projection (`dpadapt_jax.constrained.constrained_predict` adds them). A level-1 policy
    is called with ``context`` as its episode context and takes no hook."""
    policy = as_policy(config)
    expected = (policy.n_obs_steps, policy.obs_dim)
    if obs_history.shape != expected:
        raise ValueError(f"obs_history has shape {obs_history.shape}, expected {expected}")
    if policy.level == "act" and not isinstance(policy, FlaxBC):
        if hook is not None or hook_mask is not None:
            raise ValueError(f"policy {policy.name!r} is level 'act': it takes no hook")
        return checked_chunk(policy, policy.chunk(params, normalizer, obs_history, key, context))
    obs_norm = nz.normalize(normalizer.obs, obs_history)
    obs_cond = condition_of(policy, params, obs_norm, clouds, cloud_ok)
    chunk = sample_normalized_chunk(
        policy, params, obs_cond, key, hook=hook, hook_mask=hook_mask, context=context
    )
    return nz.unnormalize(normalizer.action, chunk)


def condition_of(
    policy: interface.Policy,
    params: Any,
    obs_norm: jax.Array,
    clouds: jax.Array | None = None,
    cloud_ok: jax.Array | None = None,
) -> jax.Array:
    """The global condition of normalized observations [To, Do] for ``policy`` (the scene
    it is given when its spec has a vision config)."""
    if policy.vision is not None and (clouds is None or cloud_ok is None):
        raise ValueError(f"policy {policy.name!r} sees point clouds: it needs clouds and cloud_ok")
    scene = None if policy.vision is None else {"clouds": clouds, "cloud_ok": cloud_ok}
    return policy.condition(params, obs_norm, scene)


def checked_chunk(policy: interface.Policy, chunk: Any) -> jax.Array:
    """``chunk`` if it is a float32 array [H, Da]; else a ValueError naming the policy (at
    trace time: shapes and dtypes are static)."""
    expected = (policy.horizon, policy.action_dim)
    shape, dtype = getattr(chunk, "shape", None), getattr(chunk, "dtype", None)
    if shape != expected or dtype != jnp.float32:
        raise ValueError(
            f"policy {policy.name!r} returned a chunk of shape {shape} and dtype {dtype}: "
            f"expected float32 {expected} (H = horizon, Da = action_dim)"
        )
    return chunk


def executed_actions(config: PolicyConfig, chunk: jax.Array) -> jax.Array:
    """The Ta executed steps of a chunk [..., H, Da] -> [..., Ta, Da]: steps To-1 .. To-2+Ta.

    Step To - 1 of the chunk is aligned with the latest observation (Diffusion Policy).
    """
    start = config.n_obs_steps - 1
    return chunk[..., start : start + config.n_action_steps, :]


# --- the shipped networks as instances of the policy interface ---------------------------------


@dataclasses.dataclass(frozen=True)
class _ShippedPolicy(interface.Policy):
    """What the shipped networks share: their `PolicyConfig` is their spec, and their
    condition is `observation_condition` (DP3's encoder where the config sees clouds)."""

    config: PolicyConfig

    @property
    def spec(self) -> PolicyConfig:
        return self.config

    def condition(self, params, obs_norm, scene):
        if scene is None:
            return observation_condition(self.config, params, obs_norm)
        return observation_condition(
            self.config, params, obs_norm, scene["clouds"], scene["cloud_ok"]
        )


@dataclasses.dataclass(frozen=True)
class FlaxDiffusion(_ShippedPolicy):
    """The shipped diffusion policy (level 2): ConditionalUnet1D's eps_theta and, with
    ``config.vision``, DP3's encoder (and the grasp map) as its condition."""

    level: ClassVar[str] = "denoise"

    @property
    def name(self) -> str:
        return "dp3" if self.config.vision is not None else "diffusion"

    def eps(self, params, x, t, cond):
        model = make_model(self.config)
        return model.apply(network_params(self.config, params), x[None], t, cond[None])[0]


@dataclasses.dataclass(frozen=True)
class FlaxBC(_ShippedPolicy):
    """The shipped behaviour-cloning MLP (level 1): normalized history -> chunk in one pass."""

    level: ClassVar[str] = "act"

    @property
    def name(self) -> str:
        return "bc"

    def forward(self, params, obs_cond):
        """The normalized chunk [H, Da] of the normalized, flattened history."""
        model = make_model(self.config)
        return model.apply(network_params(self.config, params), obs_cond[None])[0]

    def chunk(self, params, normalizer, obs_history, key, context):
        obs_cond = self.condition(params, nz.normalize(normalizer.obs, obs_history), None)
        return nz.unnormalize(normalizer.action, self.forward(params, obs_cond))


def as_policy(config: PolicyConfig | interface.Policy) -> interface.Policy:
    """The `interface.Policy` of a shipped config (`FlaxDiffusion` or `FlaxBC`); a policy
    is returned as it is."""
    if isinstance(config, interface.Policy):
        return config
    if isinstance(config, PolicyConfig):
        return FlaxBC(config) if config.kind == "bc" else FlaxDiffusion(config)
    raise ValueError(
        f"policy is {type(config).__name__}: allowed a PolicyConfig or an interface.Policy"
    )
