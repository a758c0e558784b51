"""ConditionalUnet1D: shapes, conditioning, and the documented FiLM convention."""

import jax
import jax.numpy as jnp
import numpy as np

from dpadapt_jax.config import policy_config
from dpadapt_jax.policy import init_params, make_model
from dpadapt_jax.unet import ConditionalResidualBlock1D, Conv1dBlock

# float32 convolutions summed in a different order than the composed reference.
FLOAT_TOL = 1e-5

CONFIG = policy_config("tiny", obs_dim=3, action_dim=2)
B = 4


def _inputs(seed):
    k1, k2 = jax.random.split(jax.random.key(seed))
    x = jax.random.normal(k1, (B, CONFIG.horizon, CONFIG.action_dim))
    cond = jax.random.normal(k2, (B, CONFIG.obs_cond_dim))
    return x, cond


def _zero_film(params):
    def zero(path, leaf):
        in_film = any(getattr(p, "key", None) == "film" for p in path)
        return jnp.zeros_like(leaf) if in_film else leaf

    return jax.tree_util.tree_map_with_path(zero, params)


APPLY = jax.jit(make_model(CONFIG).apply)


def test_output_shape_for_two_and_three_levels():
    x, cond = _inputs(0)
    t = jnp.array([0, 5, 50, 99])
    out = APPLY(init_params(CONFIG, jax.random.key(1)), x, t, cond)
    assert out.shape == (B, CONFIG.horizon, CONFIG.action_dim) and out.dtype == jnp.float32
    three = CONFIG.replace(down_dims=(16, 16, 32))
    params3 = jax.eval_shape(lambda k: init_params(three, k), jax.random.key(1))  # no compile
    out3 = jax.eval_shape(make_model(three).apply, params3, x, 3, cond)  # scalar t broadcasts
    assert out3.shape == (B, CONFIG.horizon, CONFIG.action_dim)


def test_condition_and_timestep_change_the_output():
    params = init_params(CONFIG, jax.random.key(2))
    x, cond = _inputs(3)
    t = jnp.full((B,), 10)
    base = APPLY(params, x, t, cond)
    assert float(jnp.max(jnp.abs(APPLY(params, x, t, cond + 1.0) - base))) > 1e-3
    assert float(jnp.max(jnp.abs(APPLY(params, x, t + 40, cond) - base))) > 1e-3
    # Each sample depends on its own condition only.
    other = cond.at[0].add(1.0)
    diff = jnp.max(jnp.abs(APPLY(params, x, t, other) - base), axis=(1, 2))
    assert float(diff[0]) > 1e-3 and float(jnp.max(diff[1:])) == 0.0


def test_zero_film_makes_output_independent_of_condition():
    params = _zero_film(init_params(CONFIG, jax.random.key(4)))
    x, cond = _inputs(5)
    t = jnp.full((B,), 10)
    base = APPLY(params, x, t, cond)
    np.testing.assert_array_equal(APPLY(params, x, t + 40, cond + 3.0), base)


def test_film_is_one_plus_scale_times_h_plus_bias():
    features, kernel, groups = 8, 3, 4
    block = ConditionalResidualBlock1D(features, kernel, groups)
    x = jax.random.normal(jax.random.key(6), (2, 8, 5))
    cond = jax.random.normal(jax.random.key(7), (2, 6))
    params = jax.jit(block.init)(jax.random.key(8), x, cond)["params"]
    scale = jnp.linspace(-0.5, 0.5, features)
    bias = jnp.linspace(1.0, -1.0, features)
    params["film"] = {
        "kernel": jnp.zeros_like(params["film"]["kernel"]),
        "bias": jnp.concatenate([scale, bias]),
    }
    conv = jax.jit(Conv1dBlock(features, kernel, groups).apply)
    h = conv({"params": params["block_1"]}, x)
    h = conv({"params": params["block_2"]}, (1.0 + scale) * h + bias)
    residual = x @ params["residual"]["kernel"][0] + params["residual"]["bias"]  # 1x1 conv
    got = jax.jit(block.apply)({"params": params}, x, cond)
    np.testing.assert_allclose(got, h + residual, atol=FLOAT_TOL)
