"""Point-cloud crop and samplers (`dpadapt_jax.pointcloud`), the DP3 encoder
(`dpadapt_jax.dp3`) and a tiny run of `benchmarks.perf.pointcloud_bench`."""

import json
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dpadapt_jax import dp3
from dpadapt_jax import pointcloud as pc


def fps_reference(points, valid, n, start=None):
    """Plain farthest-point sampling over the valid points, in numpy (float32, distances
    summed x + y + z), with the module's padding rule."""
    idx = np.flatnonzero(valid)
    m = len(idx)
    if m == 0:
        return np.zeros(n, np.int32), np.zeros((n, 3), np.float32), np.zeros(n, bool)
    pts = points[idx].astype(np.float32)

    def sq(c):
        d = pts - c
        return d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]

    first = 0 if start is None or not valid[start] else int(np.searchsorted(idx, start))
    chosen = [first]
    dist = sq(pts[first])
    for _ in range(min(n, m) - 1):
        pick = int(np.argmax(dist))
        chosen.append(pick)
        dist = np.minimum(dist, sq(pts[pick]))
    slots = [chosen[k % m] for k in range(n)]
    indices = idx[slots].astype(np.int32)
    return indices, points[indices], np.arange(n) < m


def random_cloud(seed, p=300, invalid=0.3):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(p, 3)).astype(np.float32)
    valid = rng.random(p) >= invalid
    return points, valid


# --- crop ---------------------------------------------------------------------------------


def test_crop_keeps_the_inclusive_box_and_the_valid_points():
    points = jnp.array(
        [[0, 0, 0], [1, 1, 1], [1.01, 0, 0], [0.5, -0.1, 0.5], [0.5, 0.5, 0.5], [np.nan, 0.5, 0.5]],
        jnp.float32,
    )
    valid = jnp.array([True, True, True, True, False, True])
    kept = pc.crop(points, valid, (0, 0, 0), (1, 1, 1))
    np.testing.assert_array_equal(kept, [True, True, False, False, False, False])


# --- farthest-point sampling --------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_fps_matches_the_numpy_reference(seed):
    points, valid = random_cloud(seed)
    fps = jax.jit(pc.farthest_point_sample, static_argnums=2)
    for mask in (np.ones_like(valid), valid):
        for start in (None, int(np.flatnonzero(mask)[7])):
            want = fps_reference(points, mask, 64, start)
            got = fps(points, mask, 64) if start is None else fps(points, mask, 64, start)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
            np.testing.assert_array_equal(got[2], want[2])
            assert got[0].dtype == jnp.int32 and got[2].all()
            assert mask[np.asarray(got[0])].all()


def test_fps_pads_a_short_cloud_with_its_chosen_points():
    points, valid = random_cloud(5, p=40, invalid=0.75)
    m = int(valid.sum())
    indices, sampled, ok = pc.farthest_point_sample(points, valid, 2 * m + 3)
    want = fps_reference(points, valid, 2 * m + 3)
    np.testing.assert_array_equal(indices, want[0])
    np.testing.assert_array_equal(ok, np.arange(2 * m + 3) < m)
    assert len(set(np.asarray(indices[:m]).tolist())) == m  # the first m are distinct
    np.testing.assert_array_equal(indices[m : 2 * m], indices[:m])  # then they repeat
    np.testing.assert_array_equal(sampled, points[np.asarray(indices)])


def test_fps_more_slots_than_points_and_no_valid_point():
    points, valid = random_cloud(6, p=10, invalid=0.0)
    indices, _, ok = pc.farthest_point_sample(points, valid, 25)
    assert ok.sum() == 10 and sorted(np.asarray(indices[:10]).tolist()) == list(range(10))
    nan = np.full((10, 3), np.nan, np.float32)
    for sampler in (pc.farthest_point_sample, partial(pc.random_sample, key=jax.random.key(0))):
        indices, sampled, ok = sampler(nan, np.zeros(10, bool), 4)
        assert not ok.any() and not indices.any() and not sampled.any()


def test_fps_ignores_what_invalid_points_hold():
    points, valid = random_cloud(7)
    garbage = points.copy()
    garbage[~valid] = np.where(np.arange(3) == 0, np.nan, np.inf)
    want = pc.farthest_point_sample(points, valid, 48)
    got = pc.farthest_point_sample(garbage, valid, 48)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_fps_an_invalid_start_falls_back_to_the_first_valid_point():
    points, valid = random_cloud(8)
    bad = int(np.flatnonzero(~valid)[0])
    np.testing.assert_array_equal(
        pc.farthest_point_sample(points, valid, 16, bad)[0],
        pc.farthest_point_sample(points, valid, 16)[0],
    )


def test_samplers_vmap_over_a_batch():
    clouds = [random_cloud(s) for s in range(3)]
    points = np.stack([c[0] for c in clouds])
    valid = np.stack([c[1] for c in clouds])
    starts = jnp.array([3, 20, 40])
    got = jax.vmap(pc.farthest_point_sample, in_axes=(0, 0, None, 0))(points, valid, 32, starts)
    keys = jax.random.split(jax.random.key(1), 3)
    rand = jax.vmap(pc.random_sample, in_axes=(0, 0, None, 0))(points, valid, 32, keys)
    for b in range(3):
        want = fps_reference(points[b], valid[b], 32, int(starts[b]))
        np.testing.assert_array_equal(got[0][b], want[0])
        np.testing.assert_array_equal(
            rand[0][b], pc.random_sample(points[b], valid[b], 32, keys[b])[0]
        )


# --- random sampling ----------------------------------------------------------------------


def test_random_sample_is_distinct_valid_and_uniform():
    points, valid = random_cloud(9, p=20, invalid=0.5)
    m = int(valid.sum())
    n = 3
    keys = jax.random.split(jax.random.key(2), 4000)
    indices, sampled, ok = jax.vmap(pc.random_sample, in_axes=(None, None, None, 0))(
        points, valid, n, keys
    )
    indices = np.asarray(indices)
    assert ok.all() and valid[indices].all()
    assert all(len(set(row)) == n for row in indices.tolist())
    np.testing.assert_array_equal(sampled, points[indices])
    freq = np.bincount(indices.ravel(), minlength=20)[valid] / len(keys)
    # Each valid point is in a draw with probability n / m; 4000 draws: std <= 0.008.
    np.testing.assert_allclose(freq, n / m, atol=0.035)


def test_random_sample_pads_like_fps():
    points, valid = random_cloud(10, p=30, invalid=0.8)
    m = int(valid.sum())
    indices, _, ok = pc.random_sample(points, valid, m + 5, jax.random.key(3))
    np.testing.assert_array_equal(ok, np.arange(m + 5) < m)
    assert sorted(np.asarray(indices[:m]).tolist()) == np.flatnonzero(valid).tolist()
    np.testing.assert_array_equal(indices[m:], indices[:5])
    indices, _, ok = pc.random_sample(points, valid, 40, jax.random.key(3))  # n > P
    assert ok.sum() == m and valid[np.asarray(indices)].all()


def test_sample_points_dispatches_on_the_method():
    points, valid = random_cloud(11)
    key = jax.random.key(4)
    np.testing.assert_array_equal(
        pc.sample_points(points, valid, 8, key, "fps")[0],
        pc.farthest_point_sample(points, valid, 8)[0],
    )
    np.testing.assert_array_equal(
        pc.sample_points(points, valid, 8, key, "random")[0],
        pc.random_sample(points, valid, 8, key)[0],
    )
    with pytest.raises(ValueError, match=r"^method='grid' is unknown: allowed fps, random$"):
        pc.sample_points(points, valid, 8, key, "grid")
    with pytest.raises(ValueError, match=r"^n=0 is out of range"):
        pc.sample_points(points, valid, 0, key, "fps")


# --- spec and process ---------------------------------------------------------------------


def test_spec_defaults_and_validation():
    spec = pc.PointCloudSpec(box_lo=[0, 0, 0], box_hi=[1, 1, 1])
    assert spec.sampler == "fps" and spec.box_lo == (0.0, 0.0, 0.0) and hash(spec)
    bad = [
        (dict(n_points=0), r"^n_points=0 is out of range: allowed integers \[1, 8192\]$"),
        (dict(n_points=8193), r"^n_points=8193 is out of range"),
        (dict(n_points=512.0), r"^n_points=512.0 is out of range"),
        (dict(sampler="voxel"), r"^sampler='voxel' is unknown: allowed fps, random$"),
        (dict(box_lo=(0, 0)), r"^box_lo=\(0, 0\) must be 3 numbers"),
        (dict(box_hi="abc"), r"^box_hi='abc' must be 3 numbers"),
        (dict(box_lo=(0, float("nan"), 0)), r"^box_lo\[1\]=nan is out of range"),
        (
            dict(box_lo=(0, 0, 0.5), box_hi=(1, 1, 0.5)),
            r"^box_hi\[2\]=0.5 is out of range: allowed > 0.5 \(box_lo < box_hi\)$",
        ),
    ]
    for kwargs, message in bad:
        with pytest.raises(ValueError, match=message):
            pc.PointCloudSpec(**kwargs)


def test_process_crops_then_samples():
    points, valid = random_cloud(12, p=400, invalid=0.1)
    spec = pc.PointCloudSpec(n_points=32, box_lo=(-1, -1, -1), box_hi=(1, 1, 1))
    key = jax.random.key(5)
    cloud, ok = jax.jit(partial(pc.process, spec))(points, valid, key)
    kept = valid & np.all(np.abs(points) <= 1, axis=1)
    want = fps_reference(points, kept, 32)
    np.testing.assert_array_equal(cloud, want[1])
    assert ok.all() and cloud.shape == (32, 3)
    random = pc.PointCloudSpec(
        n_points=32, sampler="random", box_lo=spec.box_lo, box_hi=spec.box_hi
    )
    cloud, ok = pc.process(random, points, valid, key)
    assert ok.all() and np.all(np.abs(cloud) <= 1)


# --- DP3 encoder --------------------------------------------------------------------------


def _inputs(seed, b=3, to=2, n=24, ds=5):
    rng = np.random.default_rng(seed)
    clouds = rng.normal(size=(b, to, n, 3)).astype(np.float32)
    ok = rng.random((b, to, n)) > 0.3
    state = rng.normal(size=(b, to, ds)).astype(np.float32)
    return jnp.asarray(clouds), jnp.asarray(ok), jnp.asarray(state)


MODEL = dp3.PointCloudCondition()  # the defaults: DP3's sizes
APPLY = jax.jit(MODEL.apply)  # one compile per input shape, shared by the tests below


@pytest.fixture(scope="module")
def default_params():
    clouds, ok, state = _inputs(0)
    return jax.jit(MODEL.init)(jax.random.key(0), clouds, ok, state)


def test_condition_shapes_and_parameter_count(default_params):
    clouds, ok, state = _inputs(0)
    assert APPLY(default_params, clouds, ok, state).shape == (3, 2 * (64 + 64))
    encoder = default_params["params"]["point_encoder"]
    assert dp3.param_count(encoder) == 59_072  # the docstring's count
    assert dp3.param_count(default_params) == 59_072 + 64 * 5 + 4_224
    small = dp3.PointCloudCondition(point_channels=(16, 32), out_dim=8, state_dims=(12,))
    out, small_params = small.init_with_output(jax.random.key(0), clouds, ok, state)
    assert out.shape == (3, 2 * (8 + 12))
    assert dp3.param_count(small_params) == (4 * 16 + 2 * 16) + (17 * 32 + 2 * 32) + (
        33 * 8 + 2 * 8
    ) + (6 * 12)
    with pytest.raises(ValueError, match="cloud_ok must be"):
        MODEL.apply(default_params, clouds, ok[:, :1], state)


def test_condition_is_per_frame_and_ignores_point_order(default_params):
    clouds, ok, state = _inputs(1)
    out = APPLY(default_params, clouds, ok, state)
    perm = np.random.default_rng(0).permutation(clouds.shape[2])
    shuffled = APPLY(default_params, clouds[:, :, perm], ok[:, :, perm], state)
    np.testing.assert_allclose(shuffled, out, rtol=1e-6, atol=1e-6)
    # Frame t's part of the condition depends on frame t alone.
    one = APPLY(default_params, clouds[:, 1:], ok[:, 1:], state[:, 1:])
    np.testing.assert_allclose(out[:, 128:], one, rtol=1e-6, atol=1e-6)


def test_not_ok_points_change_nothing_and_an_empty_frame_is_zero(default_params):
    clouds, ok, state = _inputs(2)
    out = APPLY(default_params, clouds, ok, state)
    moved = jnp.where(ok[..., None], clouds, 1e3 * jnp.sign(clouds))
    np.testing.assert_array_equal(APPLY(default_params, moved, ok, state), out)
    empty = ok.at[0, 1].set(False)
    got = APPLY(default_params, clouds, empty, state)
    np.testing.assert_array_equal(got[0, 128 : 128 + 64], 0.0)  # frame 1's point feature
    np.testing.assert_array_equal(got[0, 128 + 64 :], out[0, 128 + 64 :])  # its state part
    np.testing.assert_array_equal(got[1:], out[1:])
    grad = jax.jit(jax.grad(lambda p: MODEL.apply(p, clouds, empty, state).sum()))
    assert all(np.isfinite(g).all() for g in jax.tree_util.tree_leaves(grad(default_params)))


def test_condition_trains_on_a_toy_regression():
    """A linear head on the condition learns each frame's highest point and its state sum."""
    clouds, ok, state = _inputs(3, b=32, to=2, n=32, ds=4)
    top = jnp.max(jnp.where(ok, clouds[..., 2], -jnp.inf), axis=-1)  # [B, To]
    target = jnp.concatenate([top, state.sum(-1)], axis=-1)

    class Net(nn.Module):
        @nn.compact
        def __call__(self, clouds, ok, state):
            return nn.Dense(4)(dp3.PointCloudCondition()(clouds, ok, state))

    net = Net()
    params = net.init(jax.random.key(3), clouds, ok, state)
    opt = optax.adam(3e-3)
    opt_state = opt.init(params)

    def loss_fn(p):
        return jnp.mean((net.apply(p, clouds, ok, state) - target) ** 2)

    @jax.jit
    def step(p, s):
        loss, grad = jax.value_and_grad(loss_fn)(p)
        updates, s = opt.update(grad, s, p)
        return optax.apply_updates(p, updates), s, loss

    first = float(loss_fn(params))
    for _ in range(60):
        params, opt_state, _ = step(params, opt_state)
    last = float(loss_fn(params))
    print(f"toy regression: loss {first:.3f} -> {last:.3f} in 60 adam steps")
    assert last < 0.2 * first


# --- the benchmark ------------------------------------------------------------------------


def test_bench_writes_its_record(tmp_path):
    from benchmarks.perf import pointcloud_bench

    out = tmp_path / "pc.json"
    argv = [
        "--out",
        out,
        "--height",
        "16",
        "--width",
        "16",
        "--n-points",
        "16",
        "--batch",
        "1",
        "2",
        "--repeats",
        "1",
        "--scenes",
        "2",
        "--seeds",
        "1",
    ]
    assert pointcloud_bench.main([str(a) for a in argv]) == 0
    record = json.loads(out.read_text())
    assert set(record["coverage"]) == {"fps", "random"}
    assert [(r["method"], r["batch"]) for r in record["timing"]] == [
        ("fps", 1),
        ("fps", 2),
        ("random", 1),
        ("random", 2),
    ]
    assert all(r["per_cloud_ms"] > 0 for r in record["timing"])
