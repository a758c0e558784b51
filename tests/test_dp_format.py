"""Diffusion Policy's PyTorch state dicts <-> our Flax policy (`dpadapt_jax.dp_format`).

The reference is a PyTorch forward of Diffusion Policy's low-dimensional ConditionalUnet1D
written here from its architecture (functional torch on the state dict's tensors, DP's own
FiLM ``scale * h + bias``): on random weights and inputs our Flax UNet with the converted
weights equals it to 1e-5. That test needs torch (``pip install torch``, an optional extra)
and is skipped without it; the round trips and the shape checks run everywhere.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpadapt_jax import dp_format as df
from dpadapt_jax import normalizer as nz
from dpadapt_jax.config import PolicyConfig
from dpadapt_jax.unet import ConditionalUnet1D

try:
    import torch  # noqa: F401

    HAS_TORCH = True
except ImportError:
    HAS_TORCH = False

CONFIG = PolicyConfig(obs_dim=22, action_dim=7, down_dims=(32, 64, 128), step_embed_dim=64)


def random_state_dict(config, seed=0, cond_predict_scale=True):
    rng = np.random.default_rng(seed)
    out = {}
    for key, shape in df.expected_shapes(config, cond_predict_scale).items():
        fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 1
        scale = 1.0 / math.sqrt(fan_in) if key.endswith("weight") and len(shape) > 1 else 0.3
        value = rng.normal(0.0, scale, shape)
        if key.endswith("block.1.weight") or key.endswith("final_conv.0.block.1.weight"):
            value = 1.0 + 0.2 * rng.normal(size=shape)  # GroupNorm scales around 1
        out[key] = value.astype(np.float32)
    return out


def flax_forward(config, params, x, t, cond):
    net = ConditionalUnet1D(
        action_dim=config.action_dim,
        down_dims=config.down_dims,
        kernel_size=config.kernel_size,
        n_groups=config.n_groups,
        step_embed_dim=config.step_embed_dim,
    )
    return np.asarray(net.apply(params, jnp.asarray(x), jnp.asarray(t), jnp.asarray(cond)))


def torch_forward(sd, x, t, cond, n_groups, cond_predict_scale=True):
    """Diffusion Policy's ConditionalUnet1D, functional, on a ``model.*`` state dict."""
    torch = pytest.importorskip("torch")
    F = torch.nn.functional

    def w(key):
        return torch.as_tensor(np.array(sd["model." + key]), dtype=torch.float64)

    def mish(v):
        return v * torch.tanh(F.softplus(v))

    def conv_block(v, key):
        weight = w(key + ".block.0.weight")
        v = F.conv1d(v, weight, w(key + ".block.0.bias"), padding=weight.shape[-1] // 2)
        v = F.group_norm(v, n_groups, w(key + ".block.1.weight"), w(key + ".block.1.bias"), 1e-5)
        return mish(v)

    def res(v, c, key):
        out = conv_block(v, key + ".blocks.0")
        emb = F.linear(mish(c), w(key + ".cond_encoder.1.weight"), w(key + ".cond_encoder.1.bias"))
        ch = out.shape[1]
        if cond_predict_scale:
            out = emb[:, :ch, None] * out + emb[:, ch:, None]
        else:
            out = out + emb[:, :, None]
        out = conv_block(out, key + ".blocks.1")
        if f"model.{key}.residual_conv.weight" in sd:
            v = F.conv1d(v, w(key + ".residual_conv.weight"), w(key + ".residual_conv.bias"))
        return out + v

    dsed = sd["model.diffusion_step_encoder.1.weight"].shape[1]
    half = dsed // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float64) * -(math.log(10000) / (half - 1)))
    e = torch.as_tensor(t, dtype=torch.float64)[:, None] * freqs[None]
    e = torch.cat([e.sin(), e.cos()], -1)
    e = F.linear(e, w("diffusion_step_encoder.1.weight"), w("diffusion_step_encoder.1.bias"))
    e = F.linear(mish(e), w("diffusion_step_encoder.3.weight"), w("diffusion_step_encoder.3.bias"))
    c = torch.cat([e, torch.as_tensor(cond, dtype=torch.float64)], -1)
    v = torch.as_tensor(x, dtype=torch.float64).permute(0, 2, 1)
    levels = len([k for k in sd if k.endswith(".0.blocks.0.block.0.weight") and "down_" in k])
    skips = []
    for i in range(levels):
        v = res(v, c, f"down_modules.{i}.0")
        v = res(v, c, f"down_modules.{i}.1")
        skips.append(v)
        if i < levels - 1:
            key = f"down_modules.{i}.2.conv"
            v = F.conv1d(v, w(key + ".weight"), w(key + ".bias"), stride=2, padding=1)
    v = res(v, c, "mid_modules.0")
    v = res(v, c, "mid_modules.1")
    for j in range(levels - 1):
        v = torch.cat([v, skips.pop()], 1)
        v = res(v, c, f"up_modules.{j}.0")
        v = res(v, c, f"up_modules.{j}.1")
        key = f"up_modules.{j}.2.conv"
        v = F.conv_transpose1d(v, w(key + ".weight"), w(key + ".bias"), stride=2, padding=1)
    v = conv_block(v, "final_conv.0")
    v = F.conv1d(v, w("final_conv.1.weight"), w("final_conv.1.bias"))
    return v.permute(0, 2, 1).numpy()


def inputs(config, seed=1, batch=3):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(batch, config.horizon, config.action_dim)).astype(np.float32)
    t = rng.integers(0, config.num_train_timesteps, batch).astype(np.int32)
    cond = rng.normal(size=(batch, config.obs_cond_dim)).astype(np.float32)
    return x, t, cond


@pytest.mark.parametrize("cond_predict_scale", [True, False])
def test_converted_weights_give_the_pytorch_forward(cond_predict_scale):
    sd = random_state_dict(CONFIG, cond_predict_scale=cond_predict_scale)
    params = df.params_from_state_dict(CONFIG, sd, cond_predict_scale)
    x, t, cond = inputs(CONFIG)
    want = torch_forward(sd, x, t, cond, CONFIG.n_groups, cond_predict_scale)
    got = flax_forward(CONFIG, params, x, t, cond)
    assert np.max(np.abs(want)) > 0.1  # not a vanishing signal
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)


def test_our_weights_exported_and_imported_are_the_same_network():
    from dpadapt_jax.policy import init_params

    params = init_params(CONFIG, jax.random.key(4))
    # random FiLM and biases, so that the shift of the scale half is exercised
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(5), len(leaves))
    leaves = [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    params = jax.tree_util.tree_unflatten(tree, leaves)
    sd = df.params_to_state_dict(CONFIG, params)
    assert df.infer_architecture(sd) == {
        "down_dims": CONFIG.down_dims,
        "kernel_size": CONFIG.kernel_size,
        "step_embed_dim": CONFIG.step_embed_dim,
        "global_cond_dim": CONFIG.obs_cond_dim,
        "action_dim": 7,
        "cond_predict_scale": True,
    }
    back = df.params_from_state_dict(CONFIG, sd)
    for a, b in zip(
        jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(back), strict=True
    ):
        np.testing.assert_allclose(np.asarray(a), b, atol=1e-7, rtol=0)
    x, t, cond = inputs(CONFIG)
    np.testing.assert_allclose(
        flax_forward(CONFIG, back, x, t, cond), flax_forward(CONFIG, params, x, t, cond), atol=1e-5
    )
    if HAS_TORCH:  # and the exported state dict is DP's network too
        want = torch_forward(sd, x, t, cond, CONFIG.n_groups)
        np.testing.assert_allclose(flax_forward(CONFIG, params, x, t, cond), want, atol=1e-5)


def test_normalizers_convert_both_ways_with_constant_dimensions():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(50, 22)).astype(np.float32)
    obs[:, 5] = 0.25  # a constant observation dimension
    action = rng.normal(size=(50, 7)).astype(np.float32)
    action[:, 3:6] = 0.0  # pick-and-place never tilts
    ours = nz.fit_policy(obs, action)
    sd = df.normalizer_to_state_dict(ours)
    back = df.normalizer_from_state_dict(sd, 22, 7)
    for part in ("obs", "action"):
        for end in ("low", "high"):
            np.testing.assert_allclose(
                getattr(getattr(back, part), end), getattr(getattr(ours, part), end), atol=1e-6
            )
        # DP's map x * scale + offset is ours on the data
        data = obs if part == "obs" else action
        scale = sd[f"normalizer.params_dict.{part}.scale"]
        offset = sd[f"normalizer.params_dict.{part}.offset"]
        np.testing.assert_allclose(
            data * scale + offset, nz.normalize(getattr(ours, part), data), atol=1e-6
        )
    np.testing.assert_array_equal(nz.unnormalize(back.action, jnp.ones(7))[3:6], 0.0)


def test_a_state_dict_of_another_architecture_is_refused_by_name():
    sd = random_state_dict(CONFIG)
    wide = PolicyConfig(obs_dim=22, action_dim=7, down_dims=(64, 128, 256), step_embed_dim=64)
    with pytest.raises(ValueError, match=r"'model.diffusion_step_encoder.1.weight'|has shape"):
        df.params_from_state_dict(wide, sd)
    missing = {k: v for k, v in sd.items() if "mid_modules.1" not in k}
    with pytest.raises(ValueError, match="has no 'model.mid_modules.1"):
        df.params_from_state_dict(CONFIG, missing)
    extra = {**sd, "model.local_cond_encoder.0.blocks.0.block.0.weight": np.zeros((1, 1, 1))}
    with pytest.raises(ValueError, match="local condition encoder"):
        df.params_from_state_dict(CONFIG, extra)
    with pytest.raises(ValueError, match="scale has entries <= 0"):
        bad = df.normalizer_to_state_dict(nz.fit_policy(np.eye(22), np.eye(7)))
        bad["normalizer.params_dict.obs.scale"][0] = 0.0
        df.normalizer_from_state_dict(bad, 22, 7)
