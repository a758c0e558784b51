"""A level-2 policy (a denoiser) of one's own: any noise-prediction network behind
``eps(params, x_k, k, cond)``, here the shipped Flax UNet read from a checkpoint.

    python -m benchmarks.sweep --policy benchmarks.examples.denoiser:factory \
        --policy-arg checkpoint=results/policies/pick_place/diffusion --methods dp,dp_ap

The benchmark runs the DDIM sampler (the spec's steps; the cosine schedule) and so every
method row on it, the projection in the last K steps included. To bring another network,
replace `eps` (and `condition`, which maps the normalized history [To, Do] to the network's
global condition) with yours, keep the units (observations and chunks in [-1, 1] through the
normalizer) and return the same shapes. Run this way the shipped policy gives the sweep the
same episodes as ``--checkpoint`` does (tests/test_interface.py).
"""

from __future__ import annotations

from pathlib import Path

from benchmarks.common import shipped_policy
from dpadapt_jax import checkpoint as ckpt
from dpadapt_jax import interface
from dpadapt_jax.policy import make_model


def factory(task: str, checkpoint: str | None = None) -> interface.PolicyBundle:
    """The state diffusion policy of ``checkpoint`` (default the shipped one of ``task``)."""
    path = Path(checkpoint) if checkpoint else shipped_policy(task)
    config, params, normalizer = ckpt.load_policy(path)
    if config.kind != "diffusion" or config.vision is not None:
        raise ValueError(f"checkpoint={str(path)!r} is not a state diffusion policy")
    net = make_model(config)  # the shipped ConditionalUnet1D: put your own network here

    def eps(params, x, k, cond):  # x [H, Da], k [] int32, cond [To * Do] -> eps [H, Da]
        return net.apply(params, x[None], k, cond[None])[0]

    spec = interface.spec_of(config)  # H, To, Ta, the sampler's steps: PolicySpec(...) for yours
    policy = interface.DenoisingPolicy(spec, eps, name="unet")
    label = f"{path.as_posix()}@{ckpt.latest_step(path)}"
    return interface.PolicyBundle(policy, params, normalizer, label)
