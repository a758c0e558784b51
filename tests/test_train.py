"""Dataset format, windows, normalizer; training the tiny policies (diffusion, BC); resume."""

import hashlib
import json
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import run_time_env

from dpadapt_jax import checkpoint
from dpadapt_jax import normalizer as nz
from dpadapt_jax.config import policy_config, train_config
from dpadapt_jax.data import (
    load_dataset,
    save_dataset,
    two_mode_line_dataset,
    window_indices,
)
from dpadapt_jax.policy import executed_actions, predict_action, sample_normalized_chunk
from dpadapt_jax.train import make_train_state, read_log, train

OBS, ACTION, ENDS, META = two_mode_line_dataset()
DIFFUSION = policy_config("tiny", obs_dim=OBS.shape[1], action_dim=ACTION.shape[1])
BC = DIFFUSION.replace(kind="bc")
TRAIN = train_config("tiny")

# The tiny denoiser after 400 steps: its loss falls by > 10x, and its chunks stay within
# 0.1 m (mean abs) of the demonstrated ones, where the two modes are 0.57 m apart in y at the
# end of the executed steps. BC, a regression on unimodal-given-obs data, does better.
LOSS_DROP = 0.1
DIFFUSION_CHUNK_TOL = 0.1
BC_CHUNK_TOL = 0.05
NORMALIZER_TOL = 1e-6  # float32 round trip of values of order 1


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return save_dataset(tmp_path_factory.mktemp("data") / "lines", OBS, ACTION, ENDS, META)


# `train` in a subprocess with XLA's optimization passes on (`conftest.run_time_env`): a
# training run is hundreds of steps of one program, the case the suite's unoptimized backend
# makes slow. Both runs of the resume test go through it, so they compare one backend's bits.
_TRAIN_IN_SUBPROCESS = """
import json, sys
from dpadapt_jax.config import PolicyConfig, TrainConfig
from dpadapt_jax.train import train
policy, run, data, out = sys.argv[1:]
train(PolicyConfig.from_dict(json.loads(policy)), TrainConfig.from_dict(json.loads(run)),
      data, out, progress=False)
"""


def train_in_subprocess(policy_config, train_config, data_dir, out):
    """`train(...)` in a subprocess; the final TrainState, restored from its checkpoint."""
    argv = [json.dumps(policy_config.to_dict()), json.dumps(train_config.to_dict())]
    done = subprocess.run(
        [sys.executable, "-c", _TRAIN_IN_SUBPROCESS, *argv, str(data_dir), str(out)],
        env=run_time_env("train"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    target = make_train_state(policy_config, train_config)
    state, _, _ = checkpoint.restore(out, target, policy_config, train_config)
    return state


@pytest.fixture(scope="module")
def diffusion_run(dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "diffusion"
    return out, train_in_subprocess(DIFFUSION, TRAIN, dataset_dir, out)


def test_configs_validate_naming_the_field_and_presets_are_named():
    with pytest.raises(ValueError, match=r"horizon=8 is out of range: allowed integers >= 9"):
        DIFFUSION.replace(horizon=8)
    with pytest.raises(ValueError, match="down_dims=.*multiples of n_groups=8"):
        DIFFUSION.replace(down_dims=(30, 64))
    with pytest.raises(ValueError, match="warmup_steps=400 .*below total_steps"):
        TRAIN.replace(warmup_steps=400)
    with pytest.raises(ValueError, match="preset 'huge'; known: tiny, small, default"):
        train_config("huge")
    assert DIFFUSION.replace(num_inference_steps=4).num_inference_steps == 4
    assert type(DIFFUSION).from_dict(json.loads(json.dumps(DIFFUSION.to_dict()))) == DIFFUSION
    default = policy_config("default", obs_dim=20, action_dim=7)
    assert default.down_dims == (128, 256, 384) and train_config("default").learning_rate == 1e-4


def test_dataset_round_trip_and_corruption_is_a_clear_error(dataset_dir, tmp_path):
    data = load_dataset(dataset_dir)
    np.testing.assert_array_equal(data.obs, OBS)
    np.testing.assert_array_equal(data.episode_ends, ENDS)
    assert data.meta["task"] == META["task"] and data.meta["num_steps"] == OBS.shape[0]
    assert sorted(p.name for p in dataset_dir.iterdir()) == ["dataset.npz", "meta.json"]

    bad = shutil.copytree(dataset_dir, tmp_path / "bad")
    raw = (bad / "dataset.npz").read_bytes()
    (bad / "dataset.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="sha256"):
        load_dataset(bad)
    # A well-hashed file with wrong content still fails, naming the array.
    save_dataset(bad, OBS, ACTION, ENDS, META)
    np.savez(
        bad / "dataset.npz",
        **{"data/obs": OBS.astype(np.float64), "data/action": ACTION, "meta/episode_ends": ENDS},
    )
    meta = json.loads((bad / "meta.json").read_text())
    meta["dataset_sha256"] = hashlib.sha256((bad / "dataset.npz").read_bytes()).hexdigest()
    (bad / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="data/obs has dtype float64"):
        load_dataset(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_dataset(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="strictly increasing"):
        save_dataset(tmp_path / "x", OBS, ACTION, ENDS[::-1].copy(), META)
    with pytest.raises(ValueError, match="lacks required keys"):
        save_dataset(tmp_path / "y", OBS, ACTION, ENDS, {"task": "t"})
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_windows_follow_sequence_sampler_padding():
    ends = np.array([5, 12], np.int64)  # episodes of 5 and 7 steps
    horizon, before, after = 4, 1, 2
    got = window_indices(ends, horizon, before, after)
    want = []  # reference: build each padded window explicitly
    for start, end in ((0, 5), (5, 12)):
        steps = list(range(start, end))
        padded = [steps[0]] * before + steps + [steps[-1]] * after
        want += [padded[i : i + horizon] for i in range(len(padded) - horizon + 1)]
    np.testing.assert_array_equal(got, np.array(want))
    assert got.dtype == np.int32
    with pytest.raises(ValueError, match="long enough"):
        window_indices(np.array([2]), 16, 0, 0)


def test_normalizer_maps_to_unit_range_and_back_with_constant_dims():
    data = np.array([[0.0, 5.0, -1.0], [2.0, 5.0, 3.0], [1.0, 5.0, 0.0]], np.float32)
    norm = nz.fit(data)
    y = nz.normalize(norm, data)
    np.testing.assert_allclose(y[:, 0], [-1.0, 1.0, 0.0], atol=NORMALIZER_TOL)
    np.testing.assert_array_equal(y[:, 1], 0.0)  # a constant dimension maps to 0
    np.testing.assert_array_equal(nz.unnormalize(norm, jnp.full((2, 3), 0.7))[:, 1], 5.0)
    np.testing.assert_allclose(nz.unnormalize(norm, y), data, atol=NORMALIZER_TOL)
    pair = nz.fit_policy(data, data[:, :2])
    again = nz.from_dict(nz.to_dict(pair))
    for a, b in zip(jax.tree.leaves(pair), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="lacks"):
        nz.from_dict({"obs_low": data[0]})


def _eval_windows():
    """Unpadded windows: (obs history [W, To, Do], demonstrated chunk [W, H, Da], mode [W])."""
    rows = window_indices(ENDS, DIFFUSION.horizon, 0, 0)[::3]
    return OBS[rows[:, : DIFFUSION.n_obs_steps]], ACTION[rows], OBS[rows[:, 0], 2]


def _predict_all(config, params, norm, obs):
    keys = jax.random.split(jax.random.key(7), obs.shape[0])
    batched = jax.vmap(predict_action, in_axes=(None, None, None, 0, 0))
    return np.asarray(jax.jit(batched, static_argnums=0)(config, params, norm, obs, keys))


def test_diffusion_policy_learns_both_modes(diffusion_run):
    out, state = diffusion_run
    losses = [r["loss"] for r in read_log(out)]
    assert len(losses) == TRAIN.total_steps // TRAIN.log_every
    assert losses[-1] < LOSS_DROP * losses[0]
    config, params, norm = checkpoint.load_policy(out)
    assert config == DIFFUSION
    obs, chunks, modes = _eval_windows()
    pred = _predict_all(config, params, norm, obs)
    assert pred.shape == chunks.shape
    assert np.mean(np.abs(pred - chunks)) < DIFFUSION_CHUNK_TOL
    executed = executed_actions(config, pred)
    assert executed.shape == (pred.shape[0], config.n_action_steps, 2)
    np.testing.assert_array_equal(executed, pred[:, 1:9])
    # Every chunk heads the way of its episode's mode (+45 or -45 deg).
    dy = executed[:, -1, 1] - obs[:, -1, 1]
    np.testing.assert_array_equal(np.sign(dy), modes)


def test_bc_policy_trains_and_rejects_hooks(dataset_dir, tmp_path):
    state = train(BC, TRAIN, dataset_dir, tmp_path / "bc", progress=False)
    losses = [r["loss"] for r in read_log(tmp_path / "bc")]
    assert losses[-1] < LOSS_DROP * losses[0]
    config, params, norm = checkpoint.load_policy(tmp_path / "bc")
    jax.tree.map(np.testing.assert_array_equal, params, state.ema_params)
    obs, chunks, _ = _eval_windows()
    assert np.mean(np.abs(_predict_all(config, params, norm, obs) - chunks)) < BC_CHUNK_TOL
    with pytest.raises(ValueError, match="hook"):
        sample_normalized_chunk(
            config, params, jnp.zeros(6), jax.random.key(0), hook=lambda i, c, ctx, s: c
        )


def test_resume_from_mid_checkpoint_equals_uninterrupted_run(diffusion_run, dataset_dir, tmp_path):
    full_out, full = diffusion_run
    half = TRAIN.total_steps // 2
    assert half % TRAIN.checkpoint_every == 0
    # A run killed after its mid checkpoint: that checkpoint, and a log that ran ahead of it
    # and ends in a line torn mid-write.
    out = tmp_path / "killed"
    shutil.copytree(full_out / "checkpoints" / str(half), out / "checkpoints" / str(half))
    shutil.copy(full_out / "log.jsonl", out / "log.jsonl")
    with open(out / "log.jsonl", "a") as f:
        f.write('{"step": 999, "loss"')
    assert checkpoint.latest_step(out) == half
    resumed = train_in_subprocess(DIFFUSION, TRAIN, dataset_dir, out)  # a fresh process
    assert int(resumed.step) == int(full.step) == TRAIN.total_steps
    jax.tree.map(np.testing.assert_array_equal, resumed, full)  # bit-exact, optimizer included

    def timeless(log):
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in log]

    assert timeless(read_log(out)) == timeless(read_log(full_out))  # no duplicate, no torn line


def test_tilt_noise_scale_touches_only_the_tilt_entries():
    from dpadapt_jax.train import tilt_noise_scale

    low = -np.ones(22, np.float32)
    high = np.ones(22, np.float32)
    low[8] = high[8] = 0.5  # a constant dimension normalizes to 0 whatever it is: no noise
    norm = nz.PolicyNormalizer(obs=nz.Normalizer(low, high), action=nz.Normalizer(low, high))
    assert tilt_noise_scale(norm, 3, 0.0) is None
    scale = tilt_noise_scale(norm, 3, 1.0)
    assert np.flatnonzero(scale).tolist() == [5]  # R[2, 0]; R[2, 1] (index 8) is constant here
    assert scale[5] == pytest.approx(2.0 * np.sin(np.radians(1.0)) / 2.0)


def test_tilt_noise_off_is_the_step_without_it_and_on_changes_it(dataset_dir):
    """A zero noise scale gives the bits of no noise (the key streams are the same); a
    nonzero one changes the update. A checkpoint written before the field existed resumes."""
    from dpadapt_jax.data import load_dataset
    from dpadapt_jax.train import make_train_data, make_train_state, train_step

    dataset = load_dataset(dataset_dir)
    norm = nz.fit_policy(dataset.obs, dataset.action)
    plain = make_train_data(DIFFUSION, dataset, norm)
    zero = np.zeros(dataset.obs_dim, np.float32)
    loud = zero.copy()
    loud[0] = 0.5
    state = make_train_state(DIFFUSION, TRAIN)
    _, loss_plain = train_step(DIFFUSION, TRAIN, state, plain)
    state = make_train_state(DIFFUSION, TRAIN)
    _, loss_zero = train_step(
        DIFFUSION, TRAIN, state, make_train_data(DIFFUSION, dataset, norm, obs_noise=zero)
    )
    state = make_train_state(DIFFUSION, TRAIN)
    _, loss_loud = train_step(
        DIFFUSION, TRAIN, state, make_train_data(DIFFUSION, dataset, norm, obs_noise=loud)
    )
    assert float(loss_zero) == float(loss_plain)
    assert float(loss_loud) != float(loss_plain)
    meta = {"train_config": {k: v for k, v in TRAIN.to_dict().items() if k != "tilt_noise_deg"}}
    checkpoint.check_train_config(meta, TRAIN)  # absent: it held the default, 0
    with pytest.raises(ValueError, match="tilt_noise_deg"):
        checkpoint.check_train_config(meta, TRAIN.replace(tilt_noise_deg=1.0))
