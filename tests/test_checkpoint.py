"""Checkpoints: bit-exact round trips, policy loading, and clear errors on mismatched configs."""

import functools

import jax
import numpy as np
import pytest

from dpadapt_jax import checkpoint
from dpadapt_jax import normalizer as nz
from dpadapt_jax.config import policy_config, train_config
from dpadapt_jax.data import save_dataset, two_mode_line_dataset
from dpadapt_jax.train import make_train_state, read_log, train

OBS, ACTION, ENDS, META = two_mode_line_dataset()
DIFFUSION = policy_config("tiny", obs_dim=OBS.shape[1], action_dim=ACTION.shape[1])
BC = DIFFUSION.replace(kind="bc")
TRAIN = train_config("tiny")
STEPS = 5  # a few BC updates give non-trivial weights, EMA and Adam moments


def assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    jax.tree.map(np.testing.assert_array_equal, a, b)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return save_dataset(tmp_path_factory.mktemp("data") / "lines", OBS, ACTION, ENDS, META)


@pytest.fixture(scope="module")
def bc_run(dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "bc"
    return out, train(BC, TRAIN, dataset_dir, out, steps=STEPS, progress=False)


def _target(policy, trainer):
    return jax.eval_shape(functools.partial(make_train_state, policy, trainer))


def test_trained_state_round_trips_bit_exactly(bc_run):
    out, state = bc_run
    assert checkpoint.latest_step(out) == STEPS
    restored, norm, meta = checkpoint.restore_latest(out, _target(BC, TRAIN), BC, TRAIN)
    assert_trees_equal(restored, state)
    assert_trees_equal(norm, nz.fit_policy(OBS, ACTION))
    assert meta["policy_config"] == BC.to_dict() and meta["dataset"]["task"] == META["task"]
    config, params, norm2 = checkpoint.load_policy(out)
    assert config == BC
    assert_trees_equal(params, state.ema_params)
    assert_trees_equal(norm2, norm)


def test_exported_policy_loads_the_same_and_is_smaller(bc_run, tmp_path):
    out, state = bc_run
    dest = tmp_path / "policy"
    assert checkpoint.export_policy(out, dest) == STEPS
    config, params, norm = checkpoint.load_policy(dest)
    assert config == BC
    assert_trees_equal(params, state.ema_params)
    assert_trees_equal(norm, nz.fit_policy(OBS, ACTION))
    meta = checkpoint.read_meta(dest)
    assert meta["exported_from_step"] == STEPS
    assert not meta["dataset"]["path"].startswith("/")  # no machine folders in shipped files
    assert not list(dest.rglob("commit_success.txt"))

    def size(d):
        return sum(f.stat().st_size for f in d.rglob("*") if f.is_file())

    assert size(dest) < 0.6 * size(checkpoint.checkpoint_dir(out))
    with pytest.raises(ValueError, match="already holds"):
        checkpoint.export_policy(out, dest)


def test_diffusion_state_round_trips_bit_exactly(tmp_path):
    state = make_train_state(DIFFUSION, TRAIN)
    norm = nz.fit_policy(OBS, ACTION)
    checkpoint.save(tmp_path, state, DIFFUSION, TRAIN, norm, {"sha256": "x"})
    restored, norm2, _ = checkpoint.restore(tmp_path, _target(DIFFUSION, TRAIN), DIFFUSION, TRAIN)
    assert_trees_equal(restored, state)
    assert_trees_equal(norm2, norm)
    assert checkpoint.restore_latest(tmp_path / "empty", state, DIFFUSION, TRAIN) is None
    with pytest.raises(ValueError, match="no checkpoint"):
        checkpoint.load_policy(tmp_path / "empty")
    assert not (tmp_path / "empty").exists()  # readers create nothing


def test_mismatched_policy_config_names_the_fields(bc_run):
    out, _ = bc_run
    wrong = BC.replace(obs_dim=4, bc_hidden_dims=(32,))
    with pytest.raises(ValueError, match="obs_dim: checkpoint 3, given 4") as err:
        checkpoint.load_policy(out, wrong)
    assert "bc_hidden_dims" in str(err.value) and "horizon" not in str(err.value)
    with pytest.raises(ValueError, match="kind: checkpoint 'bc', given 'diffusion'"):
        checkpoint.load_policy(out, DIFFUSION)
    # Inference-only fields may differ; the given config is returned.
    config, _, _ = checkpoint.load_policy(out, BC.replace(num_inference_steps=4))
    assert config.num_inference_steps == 4


def test_resuming_with_other_configs_or_data_fails_before_writing(bc_run, dataset_dir, tmp_path):
    out, _ = bc_run
    log_before = read_log(out)
    with pytest.raises(ValueError, match="bc_hidden_dims"):
        train(BC.replace(bc_hidden_dims=(32,)), TRAIN, dataset_dir, out, progress=False)
    with pytest.raises(ValueError, match="learning_rate: checkpoint 0.003, given 0.01"):
        train(BC, TRAIN.replace(learning_rate=1e-2), dataset_dir, out, progress=False)
    other = save_dataset(tmp_path / "other", OBS + 1.0, ACTION, ENDS, META)
    with pytest.raises(ValueError, match="trained on dataset"):
        train(BC, TRAIN, other, out, progress=False)
    assert read_log(out) == log_before and checkpoint.latest_step(out) == STEPS
    # Bookkeeping fields do not change the weights, so they may differ on resume.
    state = train(BC, TRAIN.replace(log_every=1), dataset_dir, out, steps=STEPS, progress=False)
    assert int(state.step) == STEPS
