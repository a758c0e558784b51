"""Frozen configurations of the policy (network, diffusion) and of its training, with presets.

Both configs validate once, at construction, and name the offending field and its allowed
range. Overrides make new objects (``config.replace(down_dims=(64, 128))`` re-validates).
Presets are looked up by name: ``policy_config("tiny", obs_dim=..., action_dim=...)`` and
``train_config("default", total_steps=...)``; an unknown name lists the known ones.

Presets:

- ``tiny``: a 0.2M-parameter denoiser (down_dims (32, 64), kernel 3) and a short,
  fast-converging schedule (400 steps at lr 3e-3), for CPU tests and CI smoke runs.
- ``small``: the shipped policies. down_dims (32, 64, 128), kernel 5, a 64-dim step
  embedding: 1.19M parameters (4.8 MB of float32 EMA weights per task, so the three tasks'
  policies fit the 20 MB that results/ may hold), trained 20k steps at batch 256 with lr 3e-4
  (about 850 epochs of a 60-demonstration dataset).
- ``default``: the larger GPU configuration. down_dims (128, 256, 384), kernel 5, 8 groups and a
  128-dim step embedding are Simple DP3's UNet, whose training scheme the paper says it
  follows: 11.8M parameters against 65.8M for Diffusion Policy's (256, 512, 1024), which
  matters because the denoiser runs K times per chunk for every episode x configuration
  inside the compiled rollout, and because results/ ships checkpoints. The optimiser is
  Diffusion Policy's (AdamW lr 1e-4, betas .95/.999, wd 1e-6, 500 warm-up steps, cosine).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from dpadapt_jax.vision import VisionConfig
from envs.checks import check_range

POLICY_KINDS = ("diffusion", "bc")


def _fail(name: str, value: Any, allowed: str) -> None:
    raise ValueError(f"{name}={value!r} is out of range: allowed {allowed}")


def _check_dims(name: str, value: Any, min_len: int) -> None:
    ok = isinstance(value, tuple) and len(value) >= min_len
    ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value)
    if not ok:
        _fail(name, value, f"tuple of >= {min_len} positive integers")


class _ConfigMixin:
    """``replace``, ``to_dict`` and ``from_dict`` shared by the frozen configs."""

    def replace(self, **changes: Any):
        """A new config with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
            for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        """Inverse of ``to_dict``; unknown or missing keys are a ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown fields {unknown}; known: {sorted(names)}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        try:
            return cls(**kwargs)
        except TypeError as err:  # a missing required field
            raise ValueError(f"{cls.__name__}: {err}") from None


def check_chunk_fields(obj, prefix: str = "") -> None:
    """ValueError unless ``obj``'s obs_dim, action_dim, n_obs_steps, n_action_steps >= 1
    and horizon >= n_obs_steps - 1 + n_action_steps (a PolicyConfig's or a
    `dpadapt_jax.interface.PolicySpec`'s; ``prefix`` goes before the names)."""
    for name in ("obs_dim", "action_dim", "n_obs_steps", "n_action_steps"):
        check_range(prefix + name, getattr(obj, name), 1, None, integer=True)
    check_range(
        prefix + "horizon",
        obj.horizon,
        obj.n_obs_steps - 1 + obj.n_action_steps,
        None,
        integer=True,
        rule="horizon >= n_obs_steps - 1 + n_action_steps",
    )


def check_sampler_fields(obj, prefix: str = "") -> None:
    """ValueError unless ``obj``'s num_train_timesteps >= 2, 1 <= num_inference_steps <=
    num_train_timesteps and ddim_eta in [0, 1]."""
    check_range(prefix + "num_train_timesteps", obj.num_train_timesteps, 2, None, integer=True)
    check_range(
        prefix + "num_inference_steps",
        obj.num_inference_steps,
        1,
        obj.num_train_timesteps,
        integer=True,
        rule="at most num_train_timesteps",
    )
    check_range(prefix + "ddim_eta", obj.ddim_eta, 0.0, 1.0)


@dataclasses.dataclass(frozen=True, kw_only=True)
class PolicyConfig(_ConfigMixin):
    """The policy: network architecture, chunk shapes and the diffusion process.

    Shapes: observations [To, Do] in, action chunk [H, Da] out, of which the Ta steps from
    To - 1 on are executed.
    """

    obs_dim: int  # Do
    action_dim: int  # Da
    kind: str = "diffusion"  # 'diffusion' (ConditionalUnet1D + DDPM/DDIM) or 'bc' (MLP)
    horizon: int = 16  # H
    n_obs_steps: int = 2  # To
    n_action_steps: int = 8  # Ta
    down_dims: tuple[int, ...] = (128, 256, 384)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    num_train_timesteps: int = 100
    num_inference_steps: int = 10  # K
    ddim_eta: float = 0.0
    clip_sample: bool = True
    bc_hidden_dims: tuple[int, ...] = (256, 256, 256)
    # What a point-cloud policy sees (camera, cloud, DP3 encoder); None: a state policy.
    vision: VisionConfig | None = None

    # Fields that only change inference: a checkpoint may be loaded with other values.
    INFERENCE_FIELDS = ("num_inference_steps", "ddim_eta", "clip_sample")

    def __post_init__(self):
        if self.kind not in POLICY_KINDS:
            _fail("kind", self.kind, f"one of {POLICY_KINDS}")
        check_chunk_fields(self)
        _check_dims("down_dims", self.down_dims, 1)
        # Each level but the last halves the horizon.
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            _fail("horizon", self.horizon, f"a multiple of 2**(len(down_dims)-1) = {factor}")
        check_range("kernel_size", self.kernel_size, 1, None, integer=True)
        if self.kernel_size % 2 == 0:
            _fail("kernel_size", self.kernel_size, "an odd integer >= 1 ('same' padding)")
        check_range("n_groups", self.n_groups, 1, None, integer=True)
        for d in self.down_dims:
            if d % self.n_groups:
                _fail("down_dims", self.down_dims, f"multiples of n_groups={self.n_groups}")
        check_range("step_embed_dim", self.step_embed_dim, 4, None, integer=True)
        if self.step_embed_dim % 2:
            _fail("step_embed_dim", self.step_embed_dim, "an even integer >= 4 (sin and cos)")
        check_sampler_fields(self)
        if not isinstance(self.clip_sample, bool):
            _fail("clip_sample", self.clip_sample, "True or False")
        _check_dims("bc_hidden_dims", self.bc_hidden_dims, 1)
        if self.vision is not None:
            if not isinstance(self.vision, VisionConfig):
                _fail("vision", self.vision, "a VisionConfig or None")
            rule = f"at most obs_dim={self.obs_dim}"
            check_range("vision.state_size", self.vision.state_size, 1, self.obs_dim, rule=rule)

    @property
    def obs_cond_dim(self) -> int:
        """The global condition's size: To * Do, the flattened observation history, or for a
        point-cloud policy To * (cloud feature + robot-state feature)."""
        if self.vision is not None:
            return self.n_obs_steps * self.vision.frame_feature_dim
        return self.n_obs_steps * self.obs_dim

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; ``vision`` appears only when set (state policies' dicts, and so
        their checkpoints, are as they were before point clouds)."""
        out = super().to_dict()
        if self.vision is None:
            out.pop("vision")
        else:
            out["vision"] = self.vision.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        data = dict(data)
        if data.get("vision") is not None:
            data["vision"] = VisionConfig.from_dict(data["vision"])
        return super().from_dict(data)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig(_ConfigMixin):
    """Optimiser, schedule, EMA and bookkeeping of a training run.

    EMA follows Diffusion Policy's ``EMAModel`` warm-up: the decay at update n (0-based) is
    ``min(1 - (1 + n) ** -ema_power, ema_max_decay)`` (0 at the first update, so the EMA starts
    at the trained weights, ~0.99 after 500 updates, capped at ``ema_max_decay``).
    Batches are drawn with replacement, a function of (seed, step) only.
    """

    learning_rate: float = 1e-4
    adam_b1: float = 0.95
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    total_steps: int = 50_000  # length of the cosine schedule
    batch_size: int = 256
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    seed: int = 0
    checkpoint_every: int = 5_000
    log_every: int = 100
    max_to_keep: int = 2
    # Observation noise: the standard deviation (deg) of a random offset added to the observed
    # tool tilt, the z row of the tool rotation (R[2, 0] and R[2, 1] of its 6-D entries; to
    # first order a random tilt of that size), one draw per sample for its whole observation
    # window. 0 (the default) is off. It keeps a policy from reading sub-degree tilts, which
    # differ between arms and servos, as a cue (`results/README.md`).
    tilt_noise_deg: float = 0.0

    # Fields that do not change the trained weights: a run may resume with other values.
    BOOKKEEPING_FIELDS = ("checkpoint_every", "log_every", "max_to_keep")

    def __post_init__(self):
        check_range("learning_rate", self.learning_rate, 0.0, 1.0, low_open=True)
        check_range("adam_b1", self.adam_b1, 0.0, 1.0, high_open=True)
        check_range("adam_b2", self.adam_b2, 0.0, 1.0, high_open=True)
        check_range("adam_eps", self.adam_eps, 0.0, 1.0, low_open=True)
        check_range("weight_decay", self.weight_decay, 0.0, 1.0)
        check_range("total_steps", self.total_steps, 1, None, integer=True)
        check_range(
            "warmup_steps",
            self.warmup_steps,
            0,
            self.total_steps - 1,
            integer=True,
            rule="below total_steps",
        )
        check_range("batch_size", self.batch_size, 1, None, integer=True)
        check_range("ema_power", self.ema_power, 0.0, 10.0, low_open=True)
        check_range("ema_max_decay", self.ema_max_decay, 0.0, 1.0, high_open=True)
        check_range("seed", self.seed, 0, 2**31 - 1, integer=True)
        check_range("checkpoint_every", self.checkpoint_every, 1, None, integer=True)
        check_range("log_every", self.log_every, 1, None, integer=True)
        check_range("max_to_keep", self.max_to_keep, 1, None, integer=True)
        check_range("tilt_noise_deg", self.tilt_noise_deg, 0.0, 5.0)


_POLICY_PRESETS: Mapping[str, Mapping[str, Any]] = MappingProxyType(
    {
        "tiny": MappingProxyType(
            dict(
                down_dims=(32, 64),
                kernel_size=3,
                n_groups=8,
                step_embed_dim=32,
                bc_hidden_dims=(64, 64),
            )
        ),
        "small": MappingProxyType(
            dict(down_dims=(32, 64, 128), kernel_size=5, n_groups=8, step_embed_dim=64)
        ),
        "default": MappingProxyType({}),
    }
)
_TRAIN_PRESETS: Mapping[str, Mapping[str, Any]] = MappingProxyType(
    {
        "tiny": MappingProxyType(
            dict(
                learning_rate=3e-3,
                warmup_steps=10,
                total_steps=400,
                batch_size=64,
                checkpoint_every=200,
                log_every=20,
            )
        ),
        "small": MappingProxyType(
            dict(learning_rate=3e-4, warmup_steps=500, total_steps=20_000, batch_size=256)
        ),
        "default": MappingProxyType({}),
    }
)
PRESET_NAMES = tuple(_POLICY_PRESETS)


def _preset(table: Mapping[str, Mapping[str, Any]], name: str) -> Mapping[str, Any]:
    if name not in table:
        raise ValueError(f"unknown config preset {name!r}; known: {', '.join(table)}")
    return table[name]


def policy_config(name: str, *, obs_dim: int, action_dim: int, **overrides: Any) -> PolicyConfig:
    """The named policy preset for a dataset with ``obs_dim`` / ``action_dim``."""
    return PolicyConfig(
        obs_dim=obs_dim, action_dim=action_dim, **{**_preset(_POLICY_PRESETS, name), **overrides}
    )


def train_config(name: str, **overrides: Any) -> TrainConfig:
    """The named training preset."""
    return TrainConfig(**{**_preset(_TRAIN_PRESETS, name), **overrides})


def config_mismatches(
    stored: Mapping[str, Any], given: Mapping[str, Any], ignore: tuple[str, ...] = ()
) -> list[str]:
    """'field: stored X, given Y' for every differing field of two ``to_dict`` outputs."""
    out = []
    for key in sorted(set(stored) | set(given)):
        if key in ignore:
            continue
        a, b = stored.get(key, "<absent>"), given.get(key, "<absent>")
        if a != b:
            out.append(f"{key}: checkpoint {a!r}, given {b!r}")
    return out
