"""Bring your own policy: what the benchmark calls, at two levels.

Every policy the rollout runs (`dpadapt_jax.rollout.make_rollout`, and so the sweep) is a
`Policy`: the shipped Flax policies (`dpadapt_jax.policy.FlaxDiffusion`, `FlaxBC`) and a
user's. A `Policy` is static (hashable: a jit argument); its parameters and normalizer are
traced data and travel beside it, as a `PolicyBundle` out of a user's factory.

**Level 1, an actor** (`ActPolicy`): any jittable

    act(params, obs_history [To, Do], key, context) -> chunk [H, Da] float32

in data units. ``obs_history`` is the episode's last To observations, oldest first, in the
layout of the task's `envs.tasks.layout.ObsLayout` (flange position and tilt, gripper
opening, object pose...), *after* the method's adaptation: for an adapting row
(``dp_adapt``, ``dp_ap_posthoc``) it reads as if the base gripper G0 were mounted. ``context``
is the episode's `dpadapt_jax.constrained.InferenceContext` (the base and new gripper's
geometry in ``context.adaptation``, the surfaces, the platform shift, whether the object is
grasped). The chunk's H steps are aligned as Diffusion Policy's: step To - 1 goes with the
latest observation, and steps To - 1 .. To - 2 + Ta are executed. The benchmark maps them
back to the new gripper and, for ``dp_ap_posthoc``, projects them onto the safety
constraints. The rows that act inside the denoising steps (``dp_proj``, ``dp_ap``,
``dp_ap_all``, ``dp_guided``) need level 2.

**Level 2, a denoiser** (`DenoisingPolicy`): the benchmark runs the DDIM sampler itself
(`dpadapt_jax.diffusion.ddim_sample`, the spec's train and inference steps, the cosine
schedule of Diffusion Policy), so every method row, the projection in the last K steps
included, runs on it unchanged. It supplies

    condition(params, obs_norm [To, Do], scene) -> cond [C]       (default: flatten)
    eps(params, x_k [H, Da], k [] int32, cond [C]) -> eps [H, Da]

in the network's units: the normalizer maps observations and actions to [-1, 1]
(`dpadapt_jax.normalizer`); ``scene`` is None for a state policy and, for one whose
``spec.vision`` is set, ``{"clouds": [To, N, C], "cloud_ok": [To, N]}``, the point clouds
the benchmark renders for it (x, y, z mapped from the crop box to [-1, 1]).

The normalizer's action range is also the box the projection keeps every executed step in,
for both levels (`dpadapt_jax.safety.safety_problem`): fit it on the demonstrations
(`dpadapt_jax.normalizer.fit_policy`).

`dpadapt_jax.constrained.check_bundle` validates a bundle against a task with
``jax.eval_shape`` (nothing compiled): the sweep calls it before the first batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

from dpadapt_jax.config import VisionConfig, check_chunk_fields, check_sampler_fields

LEVELS = ("act", "denoise")


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """The shapes and the sampler of a policy.

    Attributes:
      obs_dim, action_dim: Do and Da (the task's observation size; Da = 7: flange
        displacement x, y, z, the tilt increments and the gripper opening).
      horizon, n_obs_steps, n_action_steps: H, To and Ta, with H >= To - 1 + Ta.
      num_inference_steps, num_train_timesteps, ddim_eta, clip_sample: the DDIM sampler of
        a level-2 policy (level 1 keeps the defaults; its switches have K steps all the same).
      vision: what the policy sees besides the state (`dpadapt_jax.config.VisionConfig`),
        rendered by the benchmark; None for a state policy.
    """

    obs_dim: int
    action_dim: int = 7
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    num_inference_steps: int = 10
    num_train_timesteps: int = 100
    ddim_eta: float = 0.0
    clip_sample: bool = True
    vision: VisionConfig | None = None

    def __post_init__(self):
        check_chunk_fields(self, "spec.")
        check_sampler_fields(self, "spec.")
        if self.vision is not None and not isinstance(self.vision, VisionConfig):
            raise ValueError(f"spec.vision={self.vision!r}: allowed None or a VisionConfig")


def spec_of(config: Any) -> PolicySpec:
    """The `PolicySpec` of anything with its fields (a shipped `PolicyConfig`)."""
    fields = [f.name for f in dataclasses.fields(PolicySpec)]
    return PolicySpec(**{name: getattr(config, name) for name in fields})


class Policy:
    """What the rollout calls. Subclasses are frozen dataclasses (hashable) with a ``spec``
    (a `PolicySpec`, or a `PolicyConfig`, which has the same fields) and a ``name``.

    Level "act" implements `chunk`; level "denoise" implements `condition` and `eps`.
    """

    level: ClassVar[str]
    spec: Any
    name: str

    # The spec's fields, read as the rollout reads a PolicyConfig's.
    @property
    def obs_dim(self) -> int:
        return self.spec.obs_dim

    @property
    def action_dim(self) -> int:
        return self.spec.action_dim

    @property
    def horizon(self) -> int:
        return self.spec.horizon

    @property
    def n_obs_steps(self) -> int:
        return self.spec.n_obs_steps

    @property
    def n_action_steps(self) -> int:
        return self.spec.n_action_steps

    @property
    def num_inference_steps(self) -> int:
        return self.spec.num_inference_steps

    @property
    def num_train_timesteps(self) -> int:
        return self.spec.num_train_timesteps

    @property
    def ddim_eta(self) -> float:
        return self.spec.ddim_eta

    @property
    def clip_sample(self) -> bool:
        return self.spec.clip_sample

    @property
    def vision(self) -> VisionConfig | None:
        return self.spec.vision

    def chunk(self, params, normalizer, obs_history, key, context):
        """Level act: the chunk [H, Da] in data units for ``obs_history`` [To, Do]."""
        raise NotImplementedError(f"{type(self).__name__} is a level-{self.level} policy")

    def condition(self, params, obs_norm, scene):
        """Level denoise: the global condition of normalized observations [To, Do]."""
        raise NotImplementedError(f"{type(self).__name__} is a level-{self.level} policy")

    def eps(self, params, x, t, cond):
        """Level denoise: the predicted noise [H, Da] of x_t [H, Da] at timestep t."""
        raise NotImplementedError(f"{type(self).__name__} is a level-{self.level} policy")


def _flatten(params, obs_norm, scene):
    return obs_norm.reshape(-1)


@dataclasses.dataclass(frozen=True)
class ActPolicy(Policy):
    """Level 1: ``act(params, obs_history, key, context) -> chunk`` (module docstring)."""

    spec: PolicySpec
    act: Callable[..., Any]
    name: str = "act"
    level: ClassVar[str] = "act"

    def chunk(self, params, normalizer, obs_history, key, context):
        return self.act(params, obs_history, key, context)


@dataclasses.dataclass(frozen=True)
class DenoisingPolicy(Policy):
    """Level 2: ``eps(params, x_k, k, cond)`` and, optionally, ``condition(params,
    obs_norm, scene)`` (default: the flattened normalized history, Diffusion Policy's
    ``obs_as_global_cond``)."""

    spec: PolicySpec
    eps_fn: Callable[..., Any]
    condition_fn: Callable[..., Any] = _flatten
    name: str = "denoiser"
    level: ClassVar[str] = "denoise"

    def condition(self, params, obs_norm, scene):
        return self.condition_fn(params, obs_norm, scene)

    def eps(self, params, x, t, cond):
        return self.eps_fn(params, x, t, cond)


@dataclasses.dataclass(frozen=True)
class PolicyBundle:
    """A policy with what it runs on: what a factory returns.

    Attributes:
      policy: the `Policy` (static).
      params: its parameters, any pytree of arrays (traced: one compiled program serves
        other values of the same shapes).
      normalizer: its `dpadapt_jax.normalizer.PolicyNormalizer`.
      label: what the sweep's ``checkpoint`` column names it by (e.g. a path and a step).
    """

    policy: Policy
    params: Any
    normalizer: Any
    label: str = ""
