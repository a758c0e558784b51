"""Method registry, adaptation of whole observations, and the constrained DDIM (Algorithm 1).

The DDIM tests run one untrained tiny policy: its samples saturate at the edges of the
action range, and with a range that reaches further down than up (dz in [-4, +1] cm per
step) its chunks dive into the surface, the case the projection has to correct. All seven
diffusion methods run as one vmapped batch, each element with its own switch, compiled once.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import F32_ROUNDOFF

import envs
from dpadapt_jax import adaptation as ad
from dpadapt_jax import config as cf
from dpadapt_jax import constrained, policy, safety
from dpadapt_jax import methods as me
from dpadapt_jax import normalizer as nz
from dpadapt_jax import projection as proj
from dpadapt_jax.diffusion import cosine_schedule, ddim_sample
from envs.grippers import GRIPPERS
from envs.scene import scene_ids
from envs.tasks import base as task_base
from envs.tasks.layout import ObsLayout

# The safety bound of the brief: the QP meets its rows to ~1e-8 after the polish and repair;
# 1e-4 m leaves room for the float32 normalize / unnormalize round trip of the written chunk.
SAFETY_TOL = 1e-4
# float32 round trips of O(1) m / rad quantities through the maps: a few ulps.
ROUND_TRIP_ATOL = 1e-6
# Rotations rebuilt through Gram-Schmidt, arctan2 and Rodrigues in float32.
ROTATION_ATOL = 1e-5
# C MuJoCo IK converges to ~1e-12 m; the float32 adaptation adds ~1e-7 m.
IK_TOL = 1e-6

G0 = GRIPPERS["G0"]
NEW = GRIPPERS["G1"]  # 11 cm longer: the naive policy's fingertips hit the surface
OBJECT_WIDTH = 0.05  # m, grasped by every gripper at this opening
EPS_SAFE = 0.01
PLATFORM_TOP = 0.09
PLATFORM_CENTER = (0.5, 0.15)
PLATFORM_HALF = (0.07, 0.07)
MARGIN = 0.02
ACTION_LOW = np.array([-0.02, -0.02, -0.04, -0.05, -0.05, -0.05, 0.0], np.float32)
ACTION_HIGH = np.array([0.02, 0.02, 0.01, 0.05, 0.05, 0.05, 0.08], np.float32)
DOWN = np.array([1.0, 0.0, 0.0, 0.0, -1.0, 0.0], np.float32)  # tcp frame of the ready pose

CFG = cf.policy_config("tiny", obs_dim=22, action_dim=7)
K = CFG.num_inference_steps
START, TA = CFG.n_obs_steps - 1, CFG.n_action_steps

# One float32 computation compiled as two programs (or vmapped at two batch positions): XLA
# may order each reduction differently for the CPU it compiles for, so the results agree
# only to rounding. A reordered sum of n terms of magnitude <= 1 moves by at most about n u
# (u = 2^-24, float32's unit roundoff). The denoiser's longest reduction is its widest
# convolution (the up path concatenates the skip: 2 * max(down_dims) channels times
# kernel_size taps); each of the K DDIM steps adds one such error to the normalized chunk
# (x_{k-1} is affine in the noise estimate with coefficients <= 1), and unnormalizing scales
# it by the action range's widest half. 10 steps x 384 terms x u x 0.04 m = 9.2e-6 m for the
# tiny config, where one element in 448 was seen 1.13e-6 apart on another 2-core CPU; a
# wrong method differs by the actions' own size (1e-2).
_LONGEST_SUM = 2 * max(CFG.down_dims) * CFG.kernel_size
CROSS_PROGRAM_ATOL = K * _LONGEST_SUM * F32_ROUNDOFF * float(np.max(ACTION_HIGH - ACTION_LOW) / 2)


def params_for(name: str, platform_shift: float = 0.0) -> ad.AdaptationParams:
    return ad.adaptation_params(
        G0,
        GRIPPERS[name],
        grasp_width_base=OBJECT_WIDTH,
        grasp_width_new=OBJECT_WIDTH,
        platform_shift=platform_shift,
    )


def tilted_rot6(theta_y: float) -> np.ndarray:
    """The ready pose's tool frame turned by theta_y about world y (the pour's tilt)."""
    c, s = np.cos(theta_y), np.sin(theta_y)
    ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    r = ry @ np.diag([1.0, -1.0, -1.0])
    return np.concatenate([r[:, 0], r[:, 1]]).astype(np.float32)


def observation(flange, *, rot6=DOWN, width=0.08, obj=(0.5, -0.12, 0.025), target=None):
    obs = np.zeros(22, np.float32)
    obs[0:3], obs[3:9], obs[9] = flange, rot6, width
    obs[10:13] = obj
    obs[19:22] = target if target is not None else (*PLATFORM_CENTER, PLATFORM_TOP)
    return obs


def numpy_surface(xy):
    inside = np.all(
        np.abs(np.asarray(xy) - PLATFORM_CENTER) <= np.add(PLATFORM_HALF, MARGIN), axis=-1
    )
    return np.where(inside, PLATFORM_TOP, 0.0)


# --- registry ---------------------------------------------------------------------------------


def test_registry_rows_and_errors():
    assert set(me.DIFFUSION_METHODS) == {
        "dp",
        "dp_adapt",
        "dp_proj",
        "dp_ap",
        "dp_ap_posthoc",
        "dp_ap_all",
        "dp_guided",
    }
    assert me.get_method("bc").kind == "bc" and me.get_method("oracle").kind == "oracle"
    with pytest.raises(ValueError, match="dp_ap.*oracle"):
        me.method_switch("dp_ap_typo", K)
    with pytest.raises(ValueError, match="scripted expert"):
        me.method_switch("oracle", K)
    bc = me.method_switch("bc", K)
    assert float(bc.adapt) == 0 and not np.any(bc.project_mask | bc.guide_mask)

    def masks(name):
        s = me.method_switch(name, K)
        return (
            float(s.adapt),
            list(np.flatnonzero(s.project_mask)),
            list(np.flatnonzero(s.guide_mask)),
        )

    last = [5, 6, 7, 8, 9]
    assert masks("dp") == (0.0, [], [])
    assert masks("dp_adapt") == (1.0, [], [])
    assert masks("dp_proj") == (0.0, last, [])
    assert masks("dp_ap") == (1.0, last, [])
    assert masks("dp_ap_posthoc") == (1.0, [K - 1], [])
    assert masks("dp_ap_all") == (1.0, list(range(K)), [])
    assert masks("dp_guided") == (1.0, [], last)
    with pytest.raises(ValueError, match="k_proj"):
        me.method_switch("dp_ap", K, k_proj=11)


def test_mixed_batch_is_each_episodes_own_switch_in_order():
    names = ["dp_ap", "dp", "dp_guided", "dp_ap", "dp_ap_all", "dp", "dp_ap"]
    mixed = me.mixed_batch(names, K, k_proj=3, guide_scale=0.5)
    own = me.stack_switches([me.method_switch(n, K, k_proj=3, guide_scale=0.5) for n in names])
    leaves = zip(jax.tree_util.tree_leaves(mixed), jax.tree_util.tree_leaves(own), strict=True)
    for got, want in leaves:
        assert got.shape == want.shape and got.dtype == want.dtype
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    with pytest.raises(ValueError, match="oracle"):
        me.mixed_batch(["dp", "oracle"], K)


def test_layout_matches_the_tasks():
    layout = ObsLayout()
    assert layout.flange_pos == task_base.OBS_FLANGE_POS.start
    assert layout.flange_z == task_base.OBS_FLANGE_Z
    assert layout.flange_rot6 == task_base.OBS_FLANGE_ROT.start
    assert layout.width == task_base.OBS_WIDTH
    assert layout.object_pos == task_base.OBS_OBJECT_POS.start
    assert layout.target == task_base.OBS_TARGET.start
    assert layout.obs_dim == task_base.OBS_SIZE and ObsLayout.for_task(True).obs_dim == 25
    assert ad.ACTION_WIDTH == task_base.ACT_WIDTH == proj.NUM_DIMS
    with pytest.raises(ValueError, match="target"):
        ObsLayout(obs_dim=20)


# --- observation adaptation -------------------------------------------------------------------


@pytest.mark.parametrize("name", ["G1", "G3", "G4", "G5"])
def test_observation_round_trip(name):
    params = params_for(name, platform_shift=0.13)
    rng = np.random.default_rng(0)
    for grasped in (0.0, 1.0):
        for theta in (-0.4, 0.0, 0.35):
            obs = observation(
                (0.45, 0.05, 0.3), rot6=tilted_rot6(theta), width=rng.uniform(0.03, 0.08)
            )
            obs[10:13] = rng.uniform(0.0, 0.5, 3)
            adapted, clamps = ad.adapt_observation(obs, params, grasped, rotation_on=1.0)
            back, clamps_back = ad.unadapt_observation(adapted, params, grasped, rotation_on=1.0)
            assert int(clamps) == 0 and int(clamps_back) == 0
            np.testing.assert_allclose(back, obs, atol=ROTATION_ATOL)
            np.testing.assert_allclose(back[:3], obs[:3], atol=ROUND_TRIP_ATOL)
            untouched = np.r_[0:2, 10:12, 13:21]
            np.testing.assert_array_equal(np.asarray(adapted)[untouched], obs[untouched])
            # the platform shift lowers the target always, the object once grasped
            np.testing.assert_allclose(adapted[21], obs[21] - 0.13, atol=ROUND_TRIP_ATOL)
            np.testing.assert_allclose(adapted[12], obs[12] - 0.13 * grasped, atol=1e-6)
    # With adaptation off (identity parameters) every map is exactly the identity.
    ident = ad.effective_params(params, 0.0)
    obs = observation((0.45, 0.05, 0.3), rot6=tilted_rot6(0.3), width=0.05)
    np.testing.assert_array_equal(ad.adapt_observation(obs, ident, 1.0, 1.0)[0], obs)


@pytest.mark.parametrize("name", ["G1", "G3", "G4", "G5"])
def test_adapted_observation_is_the_base_grippers_at_the_same_tcp_pose(name):
    new = GRIPPERS[name]
    grasp_new = 0.6 * new.max_opening
    params = ad.adaptation_params(G0, new, grasp_width_base=OBJECT_WIDTH, grasp_width_new=grasp_new)
    for tcp_z in (0.02, 0.1, 0.3):
        for width_new, width_base in ((grasp_new, OBJECT_WIDTH), (new.max_opening, 0.08)):
            # Pointing down: the flange is tcp_offset above the TCP.
            obs_new = observation((0.5, 0.0, tcp_z + new.tcp_offset), width=width_new)
            obs_base = observation((0.5, 0.0, tcp_z + G0.tcp_offset), width=width_base)
            adapted, _ = ad.adapt_observation(obs_new, params, 0.0, rotation_on=1.0)
            np.testing.assert_allclose(adapted, obs_base, atol=ROUND_TRIP_ATOL)
    # Tilted: equal lateral TCP offsets d1 sin(theta1) = d2 sin(theta2) give equal tilts.
    for theta_base in (-0.5, 0.3, 0.6):
        theta_new = np.arcsin(G0.tcp_offset / new.tcp_offset * np.sin(theta_base))
        obs_new = observation((0.5, 0.0, 0.3), rot6=tilted_rot6(theta_new))
        adapted, clamps = ad.adapt_observation(obs_new, params, 0.0, rotation_on=1.0)
        assert int(clamps) == 0
        np.testing.assert_allclose(adapted[3:9], tilted_rot6(theta_base), atol=ROTATION_ATOL)
        tilt = ad.observation_tilt(adapted)
        np.testing.assert_allclose(tilt, [0.0, theta_base], atol=ROTATION_ATOL)


def _tcp_ik(m: mujoco.MjModel, d: mujoco.MjData, pos: np.ndarray, rot: np.ndarray):
    """Damped least squares on the ``tcp`` site, C MuJoCo, until it sits at (pos, rot)."""
    ids = scene_ids(m)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(200):
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        r = d.site_xmat[ids.tcp_site].reshape(3, 3)
        err = np.concatenate(
            [
                pos - d.site_xpos[ids.tcp_site],
                0.5 * sum(np.cross(r[:, i], rot[:, i]) for i in range(3)),
            ]
        )
        if np.max(np.abs(err)) < 1e-12:
            break
        mujoco.mj_jacSite(m, d, jacp, jacr, ids.tcp_site)
        jac = np.concatenate([jacp, jacr])[:, ids.arm_dof]
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-8 * np.eye(6), err)
        d.qpos[ids.arm_qpos] += dq
    mujoco.mj_kinematics(m, d)
    return ids


def _c_observation(m: mujoco.MjModel, d: mujoco.MjData, ids) -> np.ndarray:
    r = d.site_xmat[ids.tcp_site].reshape(3, 3)
    return observation(d.site_xpos[ids.flange_site], rot6=np.concatenate([r[:, 0], r[:, 1]]))


def test_adapted_flange_height_matches_the_base_gripper_in_c_mujoco():
    m0 = envs.make_model("franka", "G0")
    d0 = mujoco.MjData(m0)
    mujoco.mj_resetDataKeyframe(m0, d0, 0)
    mujoco.mj_kinematics(m0, d0)
    ids0 = scene_ids(m0)
    tcp_pos = d0.site_xpos[ids0.tcp_site].copy() + np.array([0.05, 0.02, -0.3])
    tcp_rot = d0.site_xmat[ids0.tcp_site].reshape(3, 3).copy()
    _tcp_ik(m0, d0, tcp_pos, tcp_rot)
    obs_base = _c_observation(m0, d0, ids0)
    for name in ("G1", "G4", "G5"):
        m = envs.make_model("franka", name)
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        ids = _tcp_ik(m, d, tcp_pos, tcp_rot)
        np.testing.assert_allclose(d.site_xpos[ids.tcp_site], tcp_pos, atol=1e-9)
        obs_new = _c_observation(m, d, ids)
        # The flange differs by the TCP offsets: the naive observation is off by -dd.
        assert abs(obs_new[2] - obs_base[2] - (GRIPPERS[name].tcp_offset - G0.tcp_offset)) < IK_TOL
        adapted, _ = ad.adapt_observation(obs_new, params_for(name), 0.0, rotation_on=1.0)
        assert abs(float(adapted[2]) - obs_base[2]) < IK_TOL, name
        np.testing.assert_allclose(adapted[:2], obs_base[:2], atol=IK_TOL)
        np.testing.assert_allclose(adapted[3:9], obs_base[3:9], atol=IK_TOL)


# --- action mapping ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["G1", "G4", "G5"])
def test_action_chunk_maps_back_by_the_rotation_procedure(name):
    params = params_for(name)
    rng = np.random.default_rng(1)
    actions = rng.uniform(ACTION_LOW, ACTION_HIGH, (8, 7)).astype(np.float32)
    actions[:, 3:5] = np.linspace(0.02, 0.06, 8)[:, None] * np.array([0.2, 1.0])
    theta_new = np.array([0.01, 0.1], np.float32)
    out, clamps = ad.unadapt_actions(jnp.asarray(actions), theta_new, params, rotation_on=1.0)
    out = np.asarray(out)
    np.testing.assert_array_equal(out[:, [0, 1, 2, 5]], actions[:, [0, 1, 2, 5]])
    np.testing.assert_allclose(
        out[:, 6], np.asarray(ad.unadapt_width(actions[:, 6], params)), atol=ROUND_TRIP_ATOL
    )
    # Chained over the chunk, the new robot's cumulative tilt is the adapted angle.
    theta_base, _ = ad.observe_angle(theta_new, params)
    targets, target_clamps = ad.adapted_cumulative_angles(theta_base, actions[:, 3:5], params)
    assert int(clamps) == 0 == int(target_clamps)
    np.testing.assert_allclose(np.cumsum(out[:, 3:5], axis=0), targets, atol=ROTATION_ATOL)
    off, _ = ad.unadapt_actions(jnp.asarray(actions), theta_new, params, rotation_on=0.0)
    np.testing.assert_array_equal(np.asarray(off)[:, 3:6], actions[:, 3:6])


# --- the stateful hook ------------------------------------------------------------------------


def test_stateful_hook_carries_its_state_through_masked_steps_only():
    schedule = cosine_schedule(CFG.num_train_timesteps)
    mask = jnp.array([False, True, False, True])

    def hook(i, chunk, context, step, state):
        return chunk * 0.5, state + jnp.stack([1, i])

    def run(mask):
        return ddim_sample(
            lambda x, t: 0.1 * x,
            schedule,
            jnp.ones((4, 2)),
            jax.random.PRNGKey(0),
            num_inference_steps=4,
            hook=hook,
            hook_mask=mask,
            hook_state=jnp.zeros(2, jnp.int32),
        )

    _, state = jax.jit(run)(mask)
    np.testing.assert_array_equal(state, [2, 1 + 3])
    plain = ddim_sample(
        lambda x, t: 0.1 * x,
        schedule,
        jnp.ones((4, 2)),
        jax.random.PRNGKey(0),
        num_inference_steps=4,
        hook=lambda i, c, ctx, step: c * 0.5,
        hook_mask=mask,
    )
    np.testing.assert_allclose(plain, jax.jit(run)(mask)[0], atol=1e-7)


# --- the constrained DDIM ---------------------------------------------------------------------

TRACES: list[int] = []


def _predict(params, normalizer, obs, key, switch, context):
    TRACES.append(1)
    return constrained.constrained_predict(CFG, params, normalizer, obs, key, switch, context)


PREDICT = jax.jit(jax.vmap(_predict, in_axes=(None, None, 0, 0, 0, 0)))


def _context(rotation_on: float) -> constrained.InferenceContext:
    surface = safety.make_surface(
        platform_top=PLATFORM_TOP,
        platform_center=PLATFORM_CENTER,
        platform_half=PLATFORM_HALF,
        margin=MARGIN,
    )
    return constrained.make_context(
        params_for(NEW.name),
        fingertip_offset=NEW.fingertip_offset,
        surface=surface,
        rotation_on=rotation_on,
        eps_safe=EPS_SAFE,
    )


# (flange xy, surface under it, tool tilt about y, rotation mapping on): the fingertip starts
# 5 mm above surface + eps_safe, so a chunk may sink at most 5 mm in total.
CASES = (
    ((0.40, -0.15), 0.0, 0.0, 0.0),  # over the table, never near the platform
    ((0.50, 0.15), PLATFORM_TOP, 0.2, 1.0),  # over the platform, tilted, pour-style mapping
)
KEYS_PER_CASE = 2


@pytest.fixture(scope="module")
def setup():
    params = policy.init_params(CFG, jax.random.PRNGKey(0))
    normalizer = nz.PolicyNormalizer(
        obs=nz.Normalizer(low=-jnp.ones(22), high=jnp.ones(22)),
        action=nz.Normalizer(low=jnp.asarray(ACTION_LOW), high=jnp.asarray(ACTION_HIGH)),
    )
    obs, contexts, keys = [], [], []
    for c, (xy, surface, tilt, rot_on) in enumerate(CASES):
        tip = surface + EPS_SAFE + 0.005
        row = observation((*xy, tip + NEW.fingertip_offset), rot6=tilted_rot6(tilt))
        for k in range(KEYS_PER_CASE):
            obs.append(np.stack([row, row]))
            contexts.append(_context(rot_on))
            keys.append(jax.random.PRNGKey(100 * c + k))
    n = len(obs)
    names = list(me.DIFFUSION_METHODS)
    # Element (method m, episode e) at index m * n + e.
    switches = [me.method_switch(name, K) for name in names for _ in range(n)]
    batch = dict(
        obs=jnp.asarray(np.concatenate([obs] * len(names))),
        keys=jnp.concatenate([jnp.stack(keys)] * len(names)),
        contexts=jax.tree_util.tree_map(lambda *x: jnp.stack(x), *(contexts * len(names))),
    )
    actions, stats = PREDICT(
        params,
        normalizer,
        batch["obs"],
        batch["keys"],
        me.stack_switches(switches),
        batch["contexts"],
    )
    # The same program again, methods in reverse order: no retrace, same answers.
    rev = switches[::-1]
    order = np.arange(len(switches))[::-1]
    actions_rev, _ = PREDICT(
        params,
        normalizer,
        batch["obs"][order],
        batch["keys"][order],
        me.stack_switches(rev),
        jax.tree_util.tree_map(lambda x: x[order], batch["contexts"]),
    )

    def per_method(tree):
        return {
            name: jax.tree_util.tree_map(lambda x, m=m: np.asarray(x[m * n : (m + 1) * n]), tree)
            for m, name in enumerate(names)
        }

    return dict(
        params=params,
        normalizer=normalizer,
        obs=np.asarray(obs),
        keys=jnp.stack(keys),
        contexts=jax.tree_util.tree_map(lambda *x: jnp.stack(x), *contexts),
        actions=per_method(actions),
        stats=per_method(stats),
        actions_rev=np.asarray(actions_rev)[order],
        actions_all=np.asarray(actions),
    )


def test_all_diffusion_methods_share_one_trace(setup):
    assert len(TRACES) == 1, f"{len(TRACES)} traces for {len(me.DIFFUSION_METHODS)} methods"
    np.testing.assert_allclose(setup["actions_rev"], setup["actions_all"], atol=CROSS_PROGRAM_ATOL)


def test_dp_equals_plain_predict_action(setup):
    plain = jax.jit(
        jax.vmap(functools.partial(policy.predict_action, CFG), in_axes=(None, None, 0, 0))
    )(setup["params"], setup["normalizer"], jnp.asarray(setup["obs"]), setup["keys"])
    np.testing.assert_allclose(setup["actions"]["dp"], plain, atol=CROSS_PROGRAM_ATOL)
    stats = setup["stats"]["dp"]
    assert np.all(stats.num_projections == 0) and np.all(stats.num_guidance_steps == 0)


def _fingertip_margin(actions: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """[N, Ta] fingertip height minus (surface + eps_safe), recomputed here in numpy."""
    executed = actions[:, START : START + TA]
    now = obs[:, -1]
    tip = now[:, None, 2] - NEW.fingertip_offset + np.cumsum(executed[..., 2], axis=1)
    xy = now[:, None, :2] + np.concatenate(
        [np.zeros_like(executed[:, :1, :2]), np.cumsum(executed[..., :2], axis=1)], axis=1
    )
    ends = numpy_surface(xy)
    return tip - (np.maximum(ends[:, :-1], ends[:, 1:]) + EPS_SAFE)


def test_projection_keeps_the_new_fingertips_above_the_surface(setup):
    obs = setup["obs"]
    raw = _fingertip_margin(setup["actions"]["dp_adapt"], obs)
    assert np.all(raw.min(axis=1) < -0.01), "the raw chunks must dive into the surface"
    for name in ("dp_proj", "dp_ap", "dp_ap_posthoc", "dp_ap_all"):
        actions, stats = setup["actions"][name], setup["stats"][name]
        margin = _fingertip_margin(actions, obs)
        assert margin.min() >= -SAFETY_TOL, (name, margin.min())
        assert np.all(stats.final_safety_violation <= SAFETY_TOL)
        assert np.all(stats.qp_infeasible == 0) and np.all(stats.qp_fallbacks == 0)
        executed = actions[:, START : START + TA, :3]
        assert np.all(executed >= ACTION_LOW[:3] - SAFETY_TOL)
        assert np.all(executed <= ACTION_HIGH[:3] + SAFETY_TOL)
    counts = {n: setup["stats"][n].num_projections for n in me.DIFFUSION_METHODS}
    for name, expected in (("dp_ap", 5), ("dp_proj", 5), ("dp_ap_posthoc", 1), ("dp_ap_all", K)):
        np.testing.assert_array_equal(counts[name], expected)
    for name in ("dp", "dp_adapt", "dp_guided"):
        np.testing.assert_array_equal(counts[name], 0)


def test_posthoc_projects_only_the_final_sample(setup):
    """dp_ap_posthoc == the QP applied to dp_adapt's final chunk (same key, same obs)."""
    base, posthoc = setup["actions"]["dp_adapt"], setup["actions"]["dp_ap_posthoc"]
    executed = slice(START, START + TA)
    outside = np.ones(CFG.horizon, bool)
    outside[executed] = False
    np.testing.assert_allclose(posthoc[:, outside], base[:, outside], atol=CROSS_PROGRAM_ATOL)
    np.testing.assert_allclose(posthoc[..., 6], base[..., 6], atol=CROSS_PROGRAM_ATOL)
    # Without the rotation mapping the displacements are the base frame's: project them here.
    rot_on = np.asarray(setup["contexts"].rotation_on) > 0.5

    def project(actions, obs, context):
        problem = context.safety_problem(actions, obs, setup["normalizer"])
        return proj.project_chunk(problem).actions

    expected = jax.jit(jax.vmap(project))(
        jnp.asarray(base[:, executed]), jnp.asarray(setup["obs"][:, -1]), setup["contexts"]
    )
    expected = np.asarray(expected)
    np.testing.assert_allclose(
        posthoc[~rot_on, executed, :6], expected[~rot_on], atol=CROSS_PROGRAM_ATOL
    )
    # With it the tilt dims are mapped afterwards; dx, dy, dz are the same in both frames.
    np.testing.assert_allclose(posthoc[:, executed, :3], expected[..., :3], atol=CROSS_PROGRAM_ATOL)
    assert np.all(setup["stats"]["dp_ap_posthoc"].action_clamps == 0)
    assert np.all(setup["stats"]["dp_ap_posthoc"].obs_clamps == 0)


def test_guidance_reduces_the_constraint_penalty(setup):
    stats = setup["stats"]
    guided = stats["dp_guided"]
    np.testing.assert_array_equal(guided.num_guidance_steps, 5)
    for baseline in ("dp", "dp_adapt"):
        before = stats[baseline].final_penalty
        assert np.all(before > 0)
        assert np.all(guided.final_penalty < 0.1 * before), (guided.final_penalty, before)


def test_constrained_predict_rejects_mismatched_shapes(setup):
    switch = me.method_switch("dp_ap", K)
    context = _context(0.0)
    with pytest.raises(ValueError, match="obs_history"):
        constrained.constrained_predict(
            CFG,
            setup["params"],
            setup["normalizer"],
            jnp.zeros((3, 22)),
            jax.random.PRNGKey(0),
            switch,
            context,
        )
    with pytest.raises(ValueError, match="project_mask"):
        constrained.constrained_predict(
            CFG,
            setup["params"],
            setup["normalizer"],
            jnp.zeros((2, 22)),
            jax.random.PRNGKey(0),
            me.method_switch("dp_ap", 4, k_proj=2),
            context,
        )


def test_bc_runs_through_the_same_entry_point_without_steps():
    config = CFG.replace(kind="bc")
    params = policy.init_params(config, jax.random.PRNGKey(0))
    normalizer = nz.PolicyNormalizer(
        obs=nz.Normalizer(low=-jnp.ones(22), high=jnp.ones(22)),
        action=nz.Normalizer(low=jnp.asarray(ACTION_LOW), high=jnp.asarray(ACTION_HIGH)),
    )
    row = observation((0.4, -0.15, 0.2 + NEW.fingertip_offset))
    obs = jnp.asarray(np.stack([row, row]))
    key = jax.random.PRNGKey(0)
    actions, stats = jax.jit(constrained.constrained_predict, static_argnums=0)(
        config, params, normalizer, obs, key, me.method_switch("bc", K), _context(0.0)
    )
    plain = policy.predict_action(config, params, normalizer, obs, key)
    np.testing.assert_allclose(actions, plain, atol=CROSS_PROGRAM_ATOL)
    assert int(stats.num_projections) == 0 and int(stats.num_guidance_steps) == 0


def test_safety_rows_start_from_the_commanded_height():
    """Actions increment the controller's target: the QP's fingertip path starts there."""
    obs = np.zeros(CFG.obs_dim, np.float32)
    obs[ObsLayout().flange_z] = 0.30
    actions = np.zeros((TA, CFG.action_dim), np.float32)
    normalizer = nz.fit_policy(
        np.zeros((4, CFG.obs_dim)), np.tile(np.linspace(-0.05, 0.05, 4)[:, None], (1, 7))
    )
    measured = _context(0.0).safety_problem(actions, obs, normalizer)
    lagging = _context(0.0).replace(command_dz=-0.012).safety_problem(actions, obs, normalizer)
    np.testing.assert_allclose(measured.z0, 0.30 - NEW.fingertip_offset, atol=1e-6)
    np.testing.assert_allclose(lagging.z0, measured.z0 - 0.012, atol=1e-6)


def test_case3_platform_shift_reaches_the_contexts():
    """A pick_place platform 0.13 m above the demonstrations' (case 3: 0.22 vs 0.09 m) is
    the adapting methods' task-requirement shift h (docs/design.md section 7); push has none."""
    import envs
    from dpadapt_jax import rollout as ro

    high = envs.load("pick_place", robot="kuka", gripper=["G5", "G6"], platform_h=0.22)
    assert high.platform_shift == pytest.approx(0.13)
    contexts = ro.gripper_contexts(high)
    np.testing.assert_allclose(
        np.asarray(contexts.adaptation.platform_shift), [0.13, 0.13], atol=1e-6
    )
    assert envs.load("pick_place", gripper="G0").platform_shift == 0.0
    assert envs.load("push", gripper="G0").platform_shift == 0.0
