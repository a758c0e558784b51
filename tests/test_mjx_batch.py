"""One batched `mjx.Model` over all Franka grippers vs C MuJoCo, and vmap vs lax.map."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import make_model
from envs.batching import batch_models, batched, initial_data, model_slice

GRIPPERS_FRANKA = ["G0", "G1", "G2", "G3", "G4", "G5"]
N_STEPS = 5
# float32 MJX vs float64 C MuJoCo over 5 steps of an arm with the block resting on the
# table (active contacts): differences are rounding-level, ~1e-6 rad / m.
QPOS_TOL = 2e-5
QVEL_TOL = 2e-3


@pytest.fixture(scope="module")
def franka_batch():
    models = [make_model("franka", g) for g in GRIPPERS_FRANKA]
    bm, axes = batch_models(models)
    d0 = initial_data(models)
    rng = np.random.default_rng(0)
    qvel = rng.normal(0.0, 0.2, size=(len(models), models[0].nv)).astype(np.float32)
    qvel[:, 7:] = 0.0  # fingers (coupled by an equality, at their limit) and object at rest
    d0 = d0.replace(qvel=jnp.asarray(qvel))
    return models, bm, axes, d0


def test_static_leaves_are_shared_and_gripper_leaves_batched(franka_batch):
    models, bm, axes, _ = franka_batch
    assert axes.geom_size == 0 and axes.body_mass == 0 and axes.jnt_range == 0
    assert axes.opt is None or jax.tree_util.tree_leaves(axes.opt) == []
    assert bm.geom_size.shape == (len(models), models[0].ngeom, 3)
    g3 = model_slice(bm, axes, 3)
    np.testing.assert_allclose(np.asarray(g3.geom_size), models[3].geom_size, rtol=1e-6)


def test_structure_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="differs from model 0 in static fields"):
        batch_models([make_model("franka", "G0"), make_model("franka", "G0", object="banana")])


def test_batched_step_matches_c_mujoco_and_compiles_once(franka_batch):
    models, bm, axes, d0 = franka_batch
    traces = []

    def run(m, d):
        traces.append(1)
        return jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=N_STEPS)[0]

    results = {}
    for mode in ("vmap", "map"):
        f = jax.jit(lambda d, mode=mode: batched(run, (axes, 0), mode=mode)(bm, d))
        out = f(d0)
        out = f(d0.replace(time=d0.time))  # second call: no new trace
        results[mode] = jax.device_get(out)
    assert len(traces) == 2  # one trace per mode, covering all six grippers

    for i, m in enumerate(models):
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        d.qvel[:] = np.asarray(d0.qvel[i], dtype=np.float64)
        mujoco.mj_forward(m, d)
        for _ in range(N_STEPS):
            mujoco.mj_step(m, d)
        for mode, out in results.items():
            np.testing.assert_allclose(out.qpos[i], d.qpos, atol=QPOS_TOL, err_msg=f"{mode} {i}")
            np.testing.assert_allclose(out.qvel[i], d.qvel, atol=QVEL_TOL, err_msg=f"{mode} {i}")
    # vmap and lax.map are two float32 programs of the same steps, which XLA may round
    # differently: each is within QPOS_TOL of the float64 reference above, and so is the gap.
    np.testing.assert_allclose(results["vmap"].qpos, results["map"].qpos, atol=QPOS_TOL)


def test_call_in_batches_is_one_call_in_pieces_of_one_shape():
    from envs.batching import call_in_batches

    shapes = []

    @jax.jit
    def fn(x, k):
        shapes.append(x.shape)  # runs once per trace
        return {"twice": 2 * x, "key": jax.random.key_data(k)}

    x = jnp.arange(10.0)
    keys = jax.random.split(jax.random.key(0), 10)
    whole = call_in_batches(fn, None, x, keys)
    seen = []
    pieces = call_in_batches(fn, 4, x, keys, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(4, 10), (8, 10), (10, 10)]  # 4 + 4 + (2 and 2 filled in)
    assert shapes == [(10,), (4,)]  # one compile for every piece
    for name in ("twice", "key"):
        np.testing.assert_array_equal(pieces[name], whole[name])
    assert pieces["twice"].shape == (10,) and isinstance(pieces["twice"], np.ndarray)
    np.testing.assert_array_equal(call_in_batches(fn, 64, x, keys)["twice"], whole["twice"])
