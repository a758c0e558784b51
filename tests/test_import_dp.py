"""benchmarks.export_dp and benchmarks.import_dp: a shipped policy out to Diffusion Policy's
format and back is the same policy (its weights to float32 rounding, its chunks to 1e-5; its
sweep cell exactly: tests/test_same_cells.py),
through .npz everywhere and through torch's .ckpt where torch is installed; bad input is one
line and exit 2 with nothing written."""

from pathlib import Path

import jax
import numpy as np
import pytest

from benchmarks import export_dp, import_dp
from dpadapt_jax import constrained
from dpadapt_jax import methods as me
from dpadapt_jax.checkpoint import load_policy

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "results" / "policies" / "pick_place" / "diffusion"


def round_trip(tmp_path, suffix):
    exported = tmp_path / f"policy{suffix}"
    assert export_dp.main([str(SHIPPED), "--out", str(exported)]) == 0
    back = tmp_path / f"imported{suffix.replace('.', '_')}"
    assert import_dp.main([str(exported), "--task", "pick_place", "--out", str(back)]) == 0
    return exported, back


def assert_same_policy(path):
    config, params, normalizer = load_policy(SHIPPED)
    config2, params2, normalizer2 = load_policy(path)
    assert config2 == config
    for a, b in zip(
        jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(params2), strict=True
    ):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-6, rtol=0)
    for a, b in zip(
        jax.tree_util.tree_leaves(normalizer), jax.tree_util.tree_leaves(normalizer2), strict=True
    ):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-6)
    return config, params, normalizer, params2, normalizer2


def test_npz_round_trip_is_the_same_policy(tmp_path):
    _, back = round_trip(tmp_path, ".npz")
    config, params, normalizer, params2, normalizer2 = assert_same_policy(back)
    from test_interface import LAYOUT, g1_context, history

    switch = me.method_switch("dp_ap", config.num_inference_steps)
    obs = history(normalizer)
    chunks = [
        constrained.constrained_predict(
            config, p, n, obs, jax.random.key(1), switch, g1_context(), layout=LAYOUT
        )[0]
        for p, n in ((params, normalizer), (params2, normalizer2))
    ]
    np.testing.assert_allclose(chunks[1], chunks[0], atol=1e-5)


def test_torch_checkpoint_round_trip(tmp_path):
    torch = pytest.importorskip("torch")
    exported, back = round_trip(tmp_path, ".ckpt")
    payload = torch.load(exported, weights_only=True)  # DP's workspace layout, no pickles
    assert set(payload["state_dicts"]) == {"model", "ema_model"}
    assert payload["cfg"]["policy"]["noise_scheduler"]["beta_schedule"] == "squaredcos_cap_v2"
    assert "model.final_conv.1.weight" in payload["state_dicts"]["ema_model"]
    assert_same_policy(back)
    # a bare state dict: its shapes come from the flags
    bare = tmp_path / "bare.pt"
    torch.save(payload["state_dicts"]["model"], bare)
    argv = [str(bare), "--task", "pick_place", "--out", str(tmp_path / "bare")]
    assert (
        import_dp.main([*argv, "--horizon", "16", "--n-obs-steps", "2", "--n-action-steps", "8"])
        == 0
    )
    assert_same_policy(tmp_path / "bare")


class Opaque:  # pickled into a checkpoint: only --allow-pickle reads it
    pass


def test_a_pickled_checkpoint_needs_allow_pickle(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    exported, _ = round_trip(tmp_path, ".ckpt")
    payload = torch.load(exported, weights_only=True)
    payload["pickles"] = Opaque()
    pickled = tmp_path / "pickled.ckpt"
    torch.save(payload, pickled)
    argv = [str(pickled), "--task", "pick_place", "--out", str(tmp_path / "p")]
    with pytest.raises(SystemExit) as exit_:
        import_dp.main(argv)
    assert exit_.value.code == 2 and "--allow-pickle" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()
    assert import_dp.main([*argv, "--allow-pickle"]) == 0


def bare_npz(tmp_path):
    exported = tmp_path / "full.npz"
    assert export_dp.main([str(SHIPPED), "--out", str(exported)]) == 0
    with np.load(exported) as f:
        arrays = {k: f[k] for k in f.files if not k.startswith("cfg.")}
    np.savez(tmp_path / "bare.npz", **arrays)
    return tmp_path / "bare.npz", exported


@pytest.mark.parametrize(
    "case",
    ["no file", "suffix", "no config", "other task", "not empty", "bad weights", "bad export"],
)
def test_bad_input_exits_2_with_one_line(case, tmp_path, capsys):
    bare, full = bare_npz(tmp_path)
    (tmp_path / "full_dir").mkdir()
    (tmp_path / "full_dir" / "x").write_text("x")
    out = tmp_path / "out"
    cases = {
        "no file": ([str(tmp_path / "nope.ckpt")], "is not a file"),
        "suffix": ([str(tmp_path / "full_dir" / "x")], "expected .ckpt, .pt, .pth or .npz"),
        "no config": ([str(bare)], "--n-obs-steps is needed: the checkpoint has no config"),
        "other task": ([str(full), "--task", "pour"], "that is not pour's"),
        "not empty": ([str(full), "--out", str(tmp_path / "full_dir")], "is not empty"),
        "bad weights": ([str(full), "--weights", "best"], "--weights 'best' is unknown"),
    }
    if case == "bad export":
        with pytest.raises(SystemExit) as exit_:
            export_dp.main(
                [
                    str(REPO / "results" / "policies" / "pick_place" / "dp3"),
                    "--out",
                    str(tmp_path / "x.npz"),
                ]
            )
        assert exit_.value.code == 2
        assert "is a point-cloud policy, expected a state one" in capsys.readouterr().err
        return
    argv, message = cases[case]
    if "--task" not in argv:
        argv = [*argv, "--task", "pick_place"]
    if "--out" not in argv:
        argv = [*argv, "--out", str(out)]
    with pytest.raises(SystemExit) as exit_:
        import_dp.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and message in err, err
    assert not out.exists()
