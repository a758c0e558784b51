"""MuJoCo Warp's depth renderer (`envs.warp_depth`) against the JAX ray caster
(`envs.cameras.render_depth`) on the pick-and-place scene, its input checks, and the
side-by-side benchmark's refusals (`benchmarks/perf/warp_depth_bench.py`).

The comparison needs ``warp-lang`` (the ``warp`` extra) and is skipped without it; CI does not
install it. It renders where JAX runs: on a GPU machine run it with ``JAX_PLATFORMS=cuda``
(the suite's conftest defaults JAX to the CPU). The checks of the input, and the refusal
without warp-lang, run everywhere and compile nothing.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import cameras, physics, warp_depth
from envs.cameras import SCENE_CAMERA
from envs.scene import make_model, scene_ids

needs_warp = pytest.mark.skipif(not physics.warp_available(), reason="warp-lang is not installed")
SCENES = [("franka", "G0"), ("kuka", "G5")]
CAMERAS = {c.name: c for c in cameras.DEFAULT_CAMERAS}
# Arm poses away from home (rad added to the keyframe's joints) and the fingers' closure
# (keyframe opening times this): in C MuJoCo they keep the flange 0.46-0.79 m above the table
# on both arms, and both cameras see geometry in over half of their pixels.
ARM_OFFSETS = [
    (np.array([0.25, 0.2, -0.2, 0.3, 0.3, -0.25, 0.4]), 0.5),
    (np.array([-0.3, 0.15, 0.25, -0.2, -0.3, 0.2, -0.5]), 0.8),
    (np.array([0.1, -0.2, -0.3, 0.25, 0.2, 0.3, 0.8]), 0.3),
]
# Where both renderers hit the same surface they agree to float32 rounding: the JAX ray
# caster is within 1e-4 m of C MuJoCo's float64 mj_ray (tests/test_cameras.py), and Warp's
# float32 intersections (fast math) at the scenes' 0.01-2.5 m add errors of order 1e-5 m.
# 1 mm is ten times the JAX renderer's own bound and far below a pixel's footprint (about
# 1.5 cm at 1.5 m for the 84-pixel scene camera). A pixel can differ by more only where its
# ray grazes a silhouette within that rounding, hitting the edge in one renderer and what
# lies behind in the other; such pixels are rare (none expected at these sizes), so at most
# 1% of a world's pixels may.
TOL_M = 1e-3
MAX_OFF_FRACTION = 0.01


@functools.cache
def _model(robot: str = "franka", gripper: str = "G0") -> mujoco.MjModel:
    return make_model(robot, gripper, "pick_place")


def _states(m: mujoco.MjModel) -> list[mujoco.MjData]:
    """The keyframe and the `ARM_OFFSETS` poses, each after `mj_forward`."""
    ids = scene_ids(m)
    out = []
    for offset in [None, *ARM_OFFSETS]:
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        if offset is not None:
            d.qpos[ids.arm_qpos] += offset[0]
            d.qpos[ids.finger_qpos] *= offset[1]
        mujoco.mj_forward(m, d)
        out.append(d)
    return out


# ---------------------------------------------------------------------------------------
# Without warp-lang too (nothing compiles)


def test_the_module_imports_without_warp_and_the_camera_says_how_to_install(monkeypatch):
    monkeypatch.setattr(physics, "warp_available", lambda: False)
    with pytest.raises(RuntimeError, match=r'warp-lang package.*pip install -e "\.\[warp\]"'):
        warp_depth.WarpDepthCamera(_model(), SCENE_CAMERA, 2)


@pytest.mark.parametrize(
    "spec, nworld, message",
    [
        (SCENE_CAMERA.replace(name="wrist"), 2, "the model has no camera 'wrist': its cameras"),
        (SCENE_CAMERA.replace(fovy=40.0), 2, "camera 'scene' of the model has fovy=50, the spec"),
        (SCENE_CAMERA, 0, "nworld=0 is out of range: allowed integers >= 1"),
    ],
)
def test_a_camera_warp_would_render_otherwise_is_refused_in_one_line(spec, nworld, message):
    with pytest.raises(ValueError) as err:
        warp_depth.WarpDepthCamera(_model(), spec, nworld)
    assert message in str(err.value) and len(str(err.value).splitlines()) == 1


def test_a_model_whose_zfar_cuts_the_spec_short_is_refused():
    m = make_model("franka", "G0", "pick_place")
    m.vis.map.zfar = 1.0 / m.stat.extent  # 1 m
    with pytest.raises(ValueError, match="zfar 1 m .* below the spec's far=3"):
        warp_depth.check_camera(m, SCENE_CAMERA)


def _bench(argv, tmp_path, capsys):
    from benchmarks.perf import warp_depth_bench

    with pytest.raises(SystemExit) as err:
        warp_depth_bench.main([*argv, "--out", str(tmp_path / "w.json")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and len(lines) == 1
    assert list(tmp_path.iterdir()) == []
    return lines[0]


def test_the_benchmark_without_warp_lang_exits_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(physics, "warp_available", lambda: False)
    line = _bench(["--batch", "8,16", "--camera", "scene,hand"], tmp_path, capsys)
    assert "needs the warp-lang package" in line and 'pip install -e ".[warp]"' in line


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--batch", "0"], "--batch"),
        (["--batch", "8,x"], "--batch"),
        (["--camera", "top"], "--camera 'top' is unknown"),
        (["--repeats", "0"], "--repeats=0"),
        (["--gripper", "G9"], "G9"),
        (["--spread", "-1"], "--spread"),
    ],
)
def test_the_benchmark_checks_its_input_first(argv, message, tmp_path, capsys):
    assert message in _bench(argv, tmp_path, capsys)


# ---------------------------------------------------------------------------------------
# With warp-lang: the two renderers on the same states


@functools.cache
def _jax_render(spec: cameras.CameraSpec):
    return jax.jit(jax.vmap(functools.partial(cameras.render_depth, spec), in_axes=(None, 0)))


@needs_warp
@pytest.mark.parametrize("camera", sorted(CAMERAS))
@pytest.mark.parametrize("robot, gripper", SCENES)
def test_warp_depth_matches_the_jax_ray_caster(robot, gripper, camera):
    """Both cameras at the keyframe and three arm poses: Warp's z-depth is the JAX ray
    caster's to `TOL_M` on all but at most `MAX_OFF_FRACTION` of each image's pixels."""
    m = _model(robot, gripper)
    spec = CAMERAS[camera]
    states = _states(m)
    n = len(states)
    jax_data = jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(m, d) for d in states])
    want = np.asarray(_jax_render(spec)(mjx.put_model(m), jax_data))

    cam = warp_depth.WarpDepthCamera(m, spec, n)
    mw = mjx.put_model(m, impl="warp")
    template = mjx.put_data(m, states[0])

    @jax.jit
    def render(qpos):
        return cam.render_batch(mw, warp_depth.warp_states(m, mw, template, qpos))[0]

    got = np.asarray(render(np.stack([d.qpos for d in states])))
    assert got.shape == want.shape == (n, spec.height, spec.width) and got.dtype == np.float32
    err = np.abs(got - want)
    off = (err > TOL_M).mean(axis=(1, 2))
    close = err[err <= TOL_M]
    print(
        f"\n{robot} {gripper} {camera}: pixels off by > {TOL_M:g} m per world {off.round(4)}, "
        f"max |diff| {err.max():.3g} m, where close: p99 {np.percentile(close, 99):.3g} m"
    )
    assert np.all(off <= MAX_OFF_FRACTION), f"{robot} {gripper} {camera}: {off}"
    for depth in (want, got):
        assert np.all((depth < spec.far).mean(axis=(1, 2)) > 0.25)  # each sees the scene
        assert np.all((depth >= spec.near) & (depth <= spec.far))


@needs_warp
def test_a_batch_of_another_size_is_refused():
    import types

    m = _model()
    cam = warp_depth.WarpDepthCamera(m, SCENE_CAMERA, 4)
    with pytest.raises(ValueError, match=r"qpos of shape \(3, \d+\), the render context 4"):
        cam.render_batch(None, types.SimpleNamespace(qpos=jnp.zeros((3, m.nq))))
    with pytest.raises(ValueError, match="render runs inside a vmap named 'episodes'"):
        cam.render(None, None)
