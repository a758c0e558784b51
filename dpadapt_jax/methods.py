"""The methods of the results tables: the registry and the method switch.

`METHODS` names every row of the tables (docs/design.md section 9): the diffusion rows of one
trained policy (`POLICIES`: the state policy's `DIFFUSION_METHODS`, the point-cloud policy's
``dp3`` rows) share its denoiser and differ only in their `MethodSwitch`, ``bc`` is a
different network (one forward pass) and ``oracle`` the scripted expert. A `MethodSwitch` is
the method as traced arrays (adaptation on/off, the DDIM steps that project, the steps that
take a guidance step), so one compiled program serves every diffusion method: ``jax.vmap``
over a batch whose elements carry their own switch (`stack_switches`, `mixed_batch`) runs
several methods side by side without retracing. `dpadapt_jax.constrained.constrained_predict`
reads the switch; ``bc`` gets "no adaptation, no steps"; ``oracle`` has no switch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.checks import check_range

DEFAULT_K_PROJ = 5
DEFAULT_GUIDE_SCALE = 1.0

KINDS = ("diffusion", "bc", "oracle")
_PROJECTION_MODES = ("none", "last", "final", "all")
_GUIDANCE_MODES = ("none", "last")


# --- registry ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PolicySource:
    """A trained policy that method rows run: its network kind, whether it sees point
    clouds (``PolicyConfig.vision``) and the grasp map G*prob (``vision.grasp_map``), and the
    sweep flag that names its checkpoint (default ``results/policies/TASK/<name>``)."""

    kind: str
    vision: bool
    flag: str
    grasp_map: bool = False


POLICIES: Mapping[str, PolicySource] = MappingProxyType(
    {
        "diffusion": PolicySource("diffusion", False, "--checkpoint"),
        "dp3": PolicySource("diffusion", True, "--dp3-checkpoint"),
        "ours": PolicySource("diffusion", True, "--ours-checkpoint", grasp_map=True),
        "bc": PolicySource("bc", False, "--bc-checkpoint"),
        "oracle": PolicySource("oracle", False, ""),
    }
)


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """One row of the results tables.

    Attributes:
      name: registry key.
      kind: "diffusion" (a `MethodSwitch` of the shared denoiser), "bc" (its own network, one
        forward pass) or "oracle" (the scripted expert with the true geometry).
      adapt: feed adapted observations and map the actions back.
      projection: DDIM steps that project: "none", "last" (the last k_proj), "final" (the
        final sample only) or "all".
      guidance: "none" or "last" (a constraint-gradient step in the last k_proj steps).
      description: one line for tables.
      policy: which trained policy the row runs, a key of `POLICIES` (default: its kind):
        the diffusion rows share the state policy ("diffusion") or the point-cloud one
        ("dp3"); one policy's rows differ only in their switches.
    """

    name: str
    kind: str
    adapt: bool
    projection: str = "none"
    guidance: str = "none"
    description: str = ""
    policy: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind={self.kind!r} is unknown: allowed {KINDS}")
        if not self.policy:
            object.__setattr__(self, "policy", self.kind)
        if self.policy not in POLICIES or POLICIES[self.policy].kind != self.kind:
            allowed = [name for name, p in POLICIES.items() if p.kind == self.kind]
            raise ValueError(f"policy={self.policy!r} for kind {self.kind!r}: allowed {allowed}")
        if self.projection not in _PROJECTION_MODES:
            raise ValueError(f"projection={self.projection!r}: allowed {_PROJECTION_MODES}")
        if self.guidance not in _GUIDANCE_MODES:
            raise ValueError(f"guidance={self.guidance!r}: allowed {_GUIDANCE_MODES}")


METHODS: Mapping[str, MethodSpec] = MappingProxyType(
    {
        m.name: m
        for m in (
            MethodSpec("dp", "diffusion", False, description="diffusion policy as trained"),
            MethodSpec("dp_adapt", "diffusion", True, description="adaptation only"),
            MethodSpec(
                "dp_proj", "diffusion", False, "last", description="projection, no adaptation"
            ),
            MethodSpec(
                "dp_ap", "diffusion", True, "last", description="ours: adaptation + projection"
            ),
            MethodSpec(
                "dp_ap_posthoc",
                "diffusion",
                True,
                "final",
                description="adaptation + projection of the final sample only",
            ),
            MethodSpec(
                "dp_ap_all",
                "diffusion",
                True,
                "all",
                description="adaptation + projection at every DDIM step",
            ),
            MethodSpec(
                "dp_guided",
                "diffusion",
                True,
                guidance="last",
                description="adaptation + constraint-gradient guidance",
            ),
            MethodSpec(
                "dp3",
                "diffusion",
                False,
                description="point-cloud diffusion policy (DP3) as trained",
                policy="dp3",
            ),
            MethodSpec(
                "dp3_ap",
                "diffusion",
                True,
                "last",
                description="DP3 with adaptation + projection",
                policy="dp3",
            ),
            MethodSpec(
                "ours_wo_ap",
                "diffusion",
                False,
                description="point cloud + grasp map G*prob, as trained (paper: Ours w/o AP)",
                policy="ours",
            ),
            MethodSpec(
                "ours",
                "diffusion",
                True,
                "last",
                description="point cloud + grasp map G*prob + adaptation + projection",
                policy="ours",
            ),
            MethodSpec("bc", "bc", False, description="deterministic MLP behaviour cloning"),
            MethodSpec("oracle", "oracle", False, description="scripted expert, true geometry"),
        )
    }
)
# The rows of the state diffusion policy (the point-cloud policy's: `methods_of("dp3")`).
DIFFUSION_METHODS = tuple(name for name, m in METHODS.items() if m.policy == "diffusion")


def methods_of(policy: str) -> tuple[str, ...]:
    """The rows that run trained policy ``policy`` (a key of `POLICIES`)."""
    return tuple(name for name, m in METHODS.items() if m.policy == policy)


def get_method(name: str) -> MethodSpec:
    """The registry entry of ``name``; unknown names list the known ones."""
    if name not in METHODS:
        raise ValueError(f"method={name!r} is unknown: known methods are {list(METHODS)}")
    return METHODS[name]


@struct.dataclass
class MethodSwitch:
    """A method as traced data (stack switches with a leading [B] to vmap over methods).

    Attributes:
      adapt: [] float32 0/1, adapted observations in and actions mapped back.
      project_mask: [K] bool, DDIM steps (0 = first, noisiest) after which the QP projects.
      guide_mask: [K] bool, DDIM steps after which a guidance step is taken.
      guide_scale: [] float32, the guidance step's scale (1 = a full Gauss-Newton step).
    """

    adapt: jax.Array
    project_mask: jax.Array
    guide_mask: jax.Array
    guide_scale: jax.Array


def _step_mask(mode: str, steps: int, k_proj: int) -> jax.Array:
    index = jnp.arange(steps)
    if mode == "none":
        return jnp.zeros((steps,), bool)
    if mode == "last":
        return index >= steps - k_proj
    if mode == "final":
        return index == steps - 1
    return jnp.ones((steps,), bool)


def method_switch(
    name: str,
    num_inference_steps: int = 10,
    *,
    k_proj: int = DEFAULT_K_PROJ,
    guide_scale: float = DEFAULT_GUIDE_SCALE,
) -> MethodSwitch:
    """The `MethodSwitch` of method ``name`` for K = ``num_inference_steps`` DDIM steps.

    ``bc`` gets "no adaptation, no steps" (its network has no denoising steps); ``oracle``
    is the scripted expert and has no switch (a ValueError).
    """
    spec = get_method(name)
    if spec.kind == "oracle":
        raise ValueError(
            "method 'oracle' is the scripted expert (run the task's expert with the true "
            "geometry): it has no policy switch"
        )
    check_range("num_inference_steps", num_inference_steps, 1, None, integer=True)
    check_range("k_proj", k_proj, 0, num_inference_steps, integer=True)
    check_range("guide_scale", guide_scale, 0.0, 10.0)
    return MethodSwitch(
        adapt=jnp.float32(1.0 if spec.adapt else 0.0),
        project_mask=_step_mask(spec.projection, num_inference_steps, k_proj),
        guide_mask=_step_mask(spec.guidance, num_inference_steps, k_proj),
        guide_scale=jnp.float32(guide_scale),
    )


def stack_switches(switches: Sequence[MethodSwitch]) -> MethodSwitch:
    """[B] switches (one per batch element) from a sequence."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *switches)


def mixed_batch(methods: Sequence[str], num_inference_steps: int, **kwargs: Any) -> MethodSwitch:
    """[B] switches of the named diffusion methods (one per episode).

    Each distinct method's switch is made once and the batch gathers from them by index, so
    the cost does not grow with B: stacking B switches is one XLA op of B operands, whose
    compile alone took minutes at B = 16,384.
    """
    names = list(dict.fromkeys(methods))
    index = jnp.asarray([names.index(m) for m in methods], jnp.int32)
    table = stack_switches([method_switch(m, num_inference_steps, **kwargs) for m in names])
    return jax.tree_util.tree_map(lambda x: x[index], table)
