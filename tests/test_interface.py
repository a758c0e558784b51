"""The policy interface (`dpadapt_jax.interface`): a user's policy in the benchmark's loop.

The shipped Flax denoiser re-wrapped as a user's level-2 policy predicts what the shipped
path predicts and gives the sweep the same cell; the level-1 example (ridge regression)
solves its normal equations and runs through the sweep with the post-hoc projection; an
actor is projected exactly where the final step's switch says so; and bad policies are
refused with one line before anything compiles. (The sweep-level comparison with the
shipped policy's cell is in tests/test_same_cells.py, beside the smoke sweep's other users.)
"""

import csv
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import run_main

from benchmarks import report
from benchmarks.common import shipped_policy
from benchmarks.examples import denoiser, linear
from dpadapt_jax import adaptation as ad
from dpadapt_jax import constrained, interface, safety
from dpadapt_jax import data as dd
from dpadapt_jax import methods as me
from dpadapt_jax import normalizer as nz
from dpadapt_jax.checkpoint import load_policy
from envs.grippers import get_gripper
from envs.tasks.layout import ObsLayout

REPO = Path(__file__).resolve().parents[1]
STATE_POLICY = REPO / shipped_policy("pick_place")  # the one the sweep runs by default
LAYOUT = ObsLayout.for_task()


def g1_context(grasped=0.0):
    """An episode context of G1 (long fingers) on the open table."""
    base, new = get_gripper("G0"), get_gripper("G1")
    params = ad.adaptation_params(base, new, grasp_width_base=0.04, grasp_width_new=0.04)
    return constrained.make_context(
        params,
        fingertip_offset=new.fingertip_offset,
        surface=safety.make_surface(table_z=0.0),
        grasped=grasped,
    )


def history(normalizer, seed=0):
    """A plausible [To, Do] history: the normalizer's mid-range, jittered."""
    low, high = np.asarray(normalizer.obs.low), np.asarray(normalizer.obs.high)
    rng = np.random.default_rng(seed)
    return jnp.asarray(low + (high - low) * rng.uniform(0.3, 0.7, (2, low.size)), jnp.float32)


def test_the_denoiser_example_predicts_what_the_shipped_policy_does():
    config, params, normalizer = load_policy(STATE_POLICY)
    bundle = denoiser.factory("pick_place")
    assert isinstance(bundle.policy, interface.DenoisingPolicy)
    obs = history(normalizer)
    for method in ("dp", "dp_ap"):
        switch = me.method_switch(method, config.num_inference_steps)
        want, want_stats = constrained.constrained_predict(
            config, params, normalizer, obs, jax.random.key(3), switch, g1_context(), layout=LAYOUT
        )
        got, got_stats = constrained.constrained_predict(
            bundle.policy,
            bundle.params,
            bundle.normalizer,
            obs,
            jax.random.key(3),
            switch,
            g1_context(),
            layout=LAYOUT,
        )
        np.testing.assert_allclose(got, want, atol=1e-6)
        assert int(got_stats.num_projections) == int(want_stats.num_projections)
        assert int(got_stats.num_projections) == (5 if method == "dp_ap" else 0)


def test_the_linear_example_solves_its_ridge_normal_equations():
    bundle = linear.factory("pick_place", ridge="1e-3")
    dataset = dd.load_dataset(REPO / "results" / "datasets" / "pick_place_g0")
    norm = bundle.normalizer
    rows = dd.window_indices(dataset.episode_ends, 16, 1, 7)
    x = np.asarray(nz.normalize(norm.obs, jnp.asarray(dataset.obs)))[rows[:, :2]]
    x = np.concatenate([x.reshape(len(rows), -1), np.ones((len(rows), 1))], axis=1)
    y = np.asarray(nz.normalize(norm.action, jnp.asarray(dataset.action)))[rows]
    y = y.reshape(len(rows), -1)
    w = np.asarray(bundle.params["w"], np.float64)
    # the gradient of |xW - y|^2 / n + 1e-3 |W|^2 vanishes at the solution
    residual = x.T @ (x @ w - y) / len(rows) + 1e-3 * w
    assert np.max(np.abs(residual)) < 1e-4
    # and it predicts the windows better than their mean does
    err = np.mean((x @ w - y) ** 2)
    assert err < 0.5 * np.mean((y - y.mean(axis=0)) ** 2)
    # the actor gives the same chunk as the formula, in data units
    obs = jnp.asarray(dataset.obs[rows[100, :2]])
    chunk = linear.act(bundle.params, obs, jax.random.key(0), g1_context())
    want = nz.unnormalize(norm.action, jnp.clip((x[100] @ w).reshape(16, 7), -1, 1))
    np.testing.assert_allclose(chunk, want, atol=1e-5)


def dive(params, obs_history, key, context):
    """An actor that drives the flange 5 cm down every step: through the table soon."""
    chunk = jnp.zeros((16, 7), jnp.float32)
    return chunk.at[:, 2].set(-0.05 * params["gain"])


def dive_bundle(normalizer, chunk_fn=dive, obs_dim=None):
    spec = interface.PolicySpec(obs_dim=obs_dim or normalizer.obs.low.shape[0])
    policy = interface.ActPolicy(spec, chunk_fn, name="dive")
    return interface.PolicyBundle(policy, {"gain": jnp.float32(1.0)}, normalizer)


def test_an_actor_is_projected_once_where_the_final_step_projects():
    _, _, normalizer = load_policy(STATE_POLICY)
    bundle = dive_bundle(normalizer)
    obs = history(normalizer).at[:, LAYOUT.flange_z].set(0.25)  # 25 cm up: 3 steps to the table
    results = {}
    for method in ("dp", "dp_adapt", "dp_ap_posthoc"):
        switch = me.method_switch(method, 10)
        results[method] = constrained.constrained_predict(
            bundle.policy,
            bundle.params,
            normalizer,
            obs,
            jax.random.key(0),
            switch,
            g1_context(),
            layout=LAYOUT,
        )
    for method in ("dp", "dp_adapt"):
        chunk, stats = results[method]
        assert int(stats.num_projections) == 0 and float(stats.final_safety_violation) > 0.05
    chunk, stats = results["dp_ap_posthoc"]
    assert int(stats.num_projections) == 1
    assert float(stats.final_safety_violation) < 1e-3
    assert float(jnp.sum(chunk[1:9, 2])) > -0.25  # the projected steps stop above the table
    # the unexecuted steps are the actor's own
    np.testing.assert_allclose(chunk[9:, 2], results["dp"][0][9:, 2])


def wrong_shape(params, obs_history, key, context):
    return jnp.zeros((8, 7), jnp.float32)


def wrong_dtype(params, obs_history, key, context):
    return jnp.zeros((16, 7), jnp.int32)


def test_check_bundle_names_what_is_wrong():
    _, _, normalizer = load_policy(STATE_POLICY)
    obs_dim = normalizer.obs.low.shape[0]
    constrained.check_bundle(dive_bundle(normalizer), obs_dim=obs_dim)  # a good one passes
    cases = {
        "not a PolicyBundle": ("a string", "the factory returned str, not a PolicyBundle"),
        "wrong shape": (dive_bundle(normalizer, wrong_shape), "returned a chunk of shape (8, 7)"),
        "wrong dtype": (dive_bundle(normalizer, wrong_dtype), "and dtype int32"),
        "other task": (dive_bundle(normalizer, obs_dim=obs_dim + 1), "spec.obs_dim="),
        "no normalizer": (
            interface.PolicyBundle(dive_bundle(normalizer).policy, {"gain": 1.0}, None),
            "bundle.normalizer is NoneType",
        ),
    }
    for name, (bundle, message) in cases.items():
        with pytest.raises(ValueError, match="x") as err:
            constrained.check_bundle(bundle, obs_dim=obs_dim, what="x")
        assert message in str(err.value), (name, str(err.value))
    with pytest.raises(ValueError, match="spec.horizon=4 is out of range"):
        interface.PolicySpec(obs_dim=10, horizon=4)


def bundle_of_wrong_shape(task):
    _, _, normalizer = load_policy(REPO / "results" / "policies" / task / "diffusion")
    return dive_bundle(normalizer, wrong_shape)


def raising_factory(task):
    raise RuntimeError("no weights here\nsecond line")


LINEAR = "benchmarks.examples.linear:factory"
POLICY_BAD_INPUT = {
    "no colon": (["--policy", "benchmarks.examples.linear"], "expected MODULE:FACTORY"),
    "no module": (["--policy", "no_such_module:factory"], "cannot be imported"),
    "no factory": (["--policy", "benchmarks.examples.linear:nope"], "has no 'nope'"),
    "not callable": (["--policy", "benchmarks.examples.linear:HORIZON"], "not a callable"),
    "argument without policy": (["--policy-arg", "ridge=1"], "without --policy"),
    "malformed argument": (["--policy", LINEAR, "--policy-arg", "ridge"], "expected KEY=VALUE"),
    "both policies": (
        ["--policy", LINEAR, "--checkpoint", str(STATE_POLICY)],
        "--policy and --checkpoint",
    ),
    "factory raises": (["--policy", "test_interface:raising_factory"], "RuntimeError: no weight"),
    "factory rejects": (
        ["--policy", LINEAR, "--policy-arg", "ridge=-1"],
        "ridge='-1' is out of range",
    ),
    "wrong chunk": (["--policy", "test_interface:bundle_of_wrong_shape"], "shape (8, 7)"),
    "actor inside the steps": (
        ["--policy", LINEAR, "--methods", "dp,dp_ap"],
        "--methods dp_ap: --policy 'benchmarks.examples.linear:factory' is a level-1 policy",
    ),
}


@pytest.mark.parametrize("case", list(POLICY_BAD_INPUT))
def test_a_bad_policy_exits_2_with_one_line_and_writes_nothing(case, tmp_path, capsys):
    template, message = POLICY_BAD_INPUT[case]
    out = tmp_path / "out" / "sweep.csv"
    argv = ["--config", "smoke", *template, "--out", out]
    if "--methods" not in template:
        argv += ["--methods", "dp,oracle"]
    assert run_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_the_linear_example_runs_through_the_sweep(tmp_path, capsys):
    out = tmp_path / "linear.csv"
    argv = ["--config", "smoke", "--policy", LINEAR, "--policy-arg", "ridge=1e-3"]
    argv += ["--grippers", "G0,G1", "--methods", "dp,dp_adapt,dp_ap_posthoc"]
    argv += ["--out", out, "--quiet"]
    assert run_main(argv) == 0
    rows = read(out)
    assert [r["method"] for r in rows] == [m for m in argv[9].split(",") for _ in "01"]
    for r in rows:
        assert int(r["episodes"]) == 3
        counted = int(r["successes"]) + sum(int(r[f]) for f in report.OUTCOME_FIELDS)
        assert counted == 3
        if r["method"].startswith("dp"):
            assert r["checkpoint"].startswith(f"policy:{LINEAR}(ridge=1e-3)@results/datasets/")
        assert (r["qp_max_violation"] != "") == (r["method"] == "dp_ap_posthoc")
    capsys.readouterr()
    assert run_main([a for a in argv if a != "--quiet"]) == 0  # resumes: every cell is there
    assert "all 6 cells are in" in capsys.readouterr().err


def test_all_methods_keep_an_actors_rows_and_refuse_nothing():
    from benchmarks.sweep import _rows_for_level

    actor = dive_bundle(load_policy(STATE_POLICY)[2]).policy
    every = tuple(me.METHODS)
    kept = _rows_for_level(every, actor, True, "x:y")
    assert [m for m in kept if me.get_method(m).policy == "diffusion"] == [
        "dp",
        "dp_adapt",
        "dp_ap_posthoc",
    ]
    assert set(every) - set(kept) == {"dp_proj", "dp_ap", "dp_ap_all", "dp_guided"}
    denoiser_policy = denoiser.factory("pick_place").policy
    assert _rows_for_level(every, denoiser_policy, True, "x:y") == every


def test_the_readme_example_is_a_valid_policy(tmp_path, monkeypatch):
    text = (REPO / "README.md").read_text()
    section = text[text.index("A complete actor, to copy") :]
    code = section[section.index("```python\n") + 10 : section.index("```\n", 10)]
    (tmp_path / "my_policy.py").write_text(code)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(REPO)
    from benchmarks.common import open_external

    bundle = open_external("--policy", "my_policy:factory", {"hover": "0.25"}, "pick_place", 22)
    assert bundle.policy.name == "hover" and float(bundle.params["hover"]) == 0.25
    obs = jnp.zeros((2, 22), jnp.float32).at[:, 2].set(0.40)
    chunk = bundle.policy.chunk(bundle.params, bundle.normalizer, obs, jax.random.key(0), None)
    assert chunk.shape == (16, 7) and float(chunk[0, 2]) < -0.009  # above the hover: down
