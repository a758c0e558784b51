"""Closed-loop policy rollouts (`dpadapt_jax.rollout`): one compiled program, mixed batch.

Untrained tiny network (fresh `init_params`) with a normalizer fitted on the committed
pick_place dataset: the outcomes mean nothing, the test checks the plumbing (one trace for
several methods and grippers, valid codes, finite stats, determinism).
"""

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from dpadapt_jax import methods as me
from dpadapt_jax import normalizer as nz
from dpadapt_jax import rollout as ro
from dpadapt_jax.config import policy_config
from dpadapt_jax.data import load_dataset
from dpadapt_jax.policy import init_params
from envs.tasks import outcomes as oc

DATASET = Path(__file__).resolve().parents[1] / "results" / "datasets" / "pick_place_g0"
N_CHUNKS = 2
CONFIGS = np.array([0, 1, 0, 1], np.int32)  # G0, G1, G0, G1
METHODS = ("dp", "dp", "dp_ap", "dp_ap")  # every (gripper, method) pair once


@pytest.fixture(scope="module")
def setup():
    env = envs.load("pick_place", gripper=["G0", "G1"])
    data = load_dataset(DATASET)
    config = policy_config("tiny", obs_dim=env.observation_size, action_dim=7)
    params = init_params(config, jax.random.PRNGKey(0))
    normalizer = nz.fit_policy(data.obs, data.action)
    run = ro.make_policy_rollout(
        env, config, normalizer, n_chunks=N_CHUNKS, layout=me.obs_layout(env.has_cup)
    )
    rngs = jax.random.split(jax.random.PRNGKey(1), len(CONFIGS))
    configs = jnp.asarray(CONFIGS)
    switches = ro.mixed_batch(METHODS, config.num_inference_steps)
    t0 = time.perf_counter()
    first = run(params, rngs, configs, switches)
    jax.block_until_ready(first.outcome)
    compile_s = time.perf_counter() - t0
    swapped = ro.mixed_batch(METHODS[::-1], config.num_inference_steps)
    second, run_s = ro.timed(run, params, rngs, configs, swapped)
    again, _ = ro.timed(run, params, rngs, configs, switches)
    print(
        f"\npolicy rollout B=4, {run.n_steps} steps: first call {compile_s:.1f} s, "
        f"then {run_s:.2f} s"
    )
    return dict(run=run, first=first, second=second, again=again, config=config)


def test_one_trace_for_mixed_methods_and_grippers(setup):
    run, first = setup["run"], setup["first"]
    assert run.traces() == 1  # three calls, methods swapped in the second: no retrace
    out = jax.device_get(first)
    t = N_CHUNKS * setup["config"].n_action_steps
    assert out.outcome.shape == (4,) and out.length.shape == (4,)
    assert np.all((out.outcome >= 0) & (out.outcome < len(oc.OUTCOMES)))
    assert np.all((out.length >= 1) & (out.length <= t))
    assert np.all((out.chunks >= 1) & (out.chunks <= N_CHUNKS))
    assert out.flange_z.shape == (4, t) and np.all(np.isfinite(out.flange_z))
    for name, value in vars(out.stats).items():
        assert value.shape == (4,), name
        assert np.all(np.isfinite(value)), name
    # dp (episodes 0, 1) never projects; dp_ap (2, 3) projects in its last K_proj steps.
    proj = out.stats.num_projections
    assert np.all(proj[:2] == 0)
    assert np.all(proj[2:] == me.DEFAULT_K_PROJ * out.chunks[2:])


def test_swapped_methods_follow_the_switch(setup):
    second = jax.device_get(setup["second"])
    proj = second.stats.num_projections
    assert np.all(proj[:2] == me.DEFAULT_K_PROJ * second.chunks[:2])
    assert np.all(proj[2:] == 0)


def test_deterministic(setup):
    first, again = jax.device_get(setup["first"]), jax.device_get(setup["again"])
    np.testing.assert_array_equal(first.outcome, again.outcome)
    np.testing.assert_array_equal(first.length, again.length)
    np.testing.assert_array_equal(first.flange_z, again.flange_z)
