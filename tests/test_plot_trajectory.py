"""benchmarks.tools.plot_trajectory: one short push episode under dp and dp_ap, and bad input.

A tiny push policy is trained for 20 steps (its actions mean little: the test checks the
plumbing): one episode of MAX_STEPS control steps with both methods, the figure, the series
files (T + 1 rows: the reset state, then one per step), the TCP height against MuJoCo's tcp
site, the video (only where MuJoCo can render here), and the bad-input battery (exit code
2, one line on stderr, nothing written).
"""

import csv
import json
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from benchmarks.tools import plot_trajectory as pt
from dpadapt_jax.projection import ProjectionSettings
from envs.tasks.outcomes import OUTCOMES

REPO = Path(__file__).resolve().parents[1]
MAX_STEPS = 8
METHODS = ("dp", "dp_ap")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_main(argv):
    try:
        return pt.main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


@pytest.fixture(scope="module")
def policy(tiny_push_policy):
    return tiny_push_policy


@pytest.fixture(scope="module")
def gl():
    """(MUJOCO_GL value that renders here, None) or (None, why not)."""
    try:
        return pt.choose_gl_backend(), None
    except ValueError as err:
        return None, str(err)


@pytest.fixture(scope="module")
def episode(policy, gl, tmp_path_factory):
    out = tmp_path_factory.mktemp("plots") / "figures"  # created by the run
    png, video = out / "push_G1.png", out / "push_G1.mp4"
    argv = ["--task", "push", "--gripper", "G1", "--methods", ",".join(METHODS)]
    argv += ["--policy", policy, "--max-steps", MAX_STEPS, "--out", png]
    if gl[0] is not None:
        argv += ["--video", video]
    captured = {}
    real = pt.run_episode

    def spy(args, plan):
        captured.update(real(args, plan))
        return captured

    t0 = time.perf_counter()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pt, "run_episode", spy)
        assert run_main(argv) == 0
    print(f"\nplot_trajectory push, {MAX_STEPS} steps: {time.perf_counter() - t0:.1f} s")
    series = json.loads(png.with_suffix(".json").read_text())
    with png.with_suffix(".csv").open() as f:
        rows = list(csv.reader(f))
    return dict(png=png, video=video, series=series, rows=rows, ep=captured)


def test_figure_is_a_png(episode):
    data = episode["png"].read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000


def test_json_series_per_method(episode):
    doc = episode["series"]
    assert list(doc["methods"]) == list(METHODS)
    assert doc["max_steps"] == MAX_STEPS and doc["height"] == "tcp" and doc["tilt_axis"] == "x"
    assert doc["rotation_map"] == "off"  # push tilts nothing: the task's default
    np.testing.assert_allclose(doc["time_s"], np.arange(MAX_STEPS + 1) * 0.1, atol=1e-9)
    bound = ProjectionSettings().eps_safe + doc["fingertip_offset"] - doc["tcp_offset"]
    for name, s in doc["methods"].items():
        assert s["outcome"] in OUTCOMES, name
        assert 1 <= s["length"] <= MAX_STEPS, name
        for key in ("height_m", "bound_m", "surface_m", "theta_x_deg", "theta_y_deg"):
            values = np.asarray(s[key])
            assert values.shape == (MAX_STEPS + 1,) and np.all(np.isfinite(values)), (name, key)
        height = np.asarray(s["height_m"])
        assert np.all((height > -0.05) & (height < 1.0)), name
        assert np.all(np.abs(s["theta_x_deg"]) < 90) and np.all(np.abs(s["theta_y_deg"]) < 90)
        # push: the table only, so the bound is eps_safe + pad_height / 2 at the TCP.
        np.testing.assert_allclose(s["surface_m"], 0.0, atol=1e-7)
        np.testing.assert_allclose(s["bound_m"], bound, atol=1e-6)
        # t = 0 is the reset state, one control step (at most a few cm) before t = 1.
        assert abs(height[1] - height[0]) < 0.03, name
    first = [doc["methods"][m] for m in METHODS]
    for key in ("height_m", "theta_x_deg", "theta_y_deg"):  # the same initial state
        assert len({s[key][0] for s in first}) == 1, key


def test_csv_has_one_row_per_step(episode):
    header, *rows = episode["rows"]
    cols = ("height_m", "bound_m", "theta_x_deg", "theta_y_deg", "live")
    assert header == ["time_s"] + [f"{m}_{c}" for m in METHODS for c in cols]
    assert len(rows) == MAX_STEPS + 1
    values = np.asarray(rows, dtype=float)
    assert np.all(np.isfinite(values))
    doc = episode["series"]
    for i, m in enumerate(METHODS):
        np.testing.assert_allclose(values[:, 1 + 5 * i], doc["methods"][m]["height_m"], atol=2e-6)
        live = values[:, 5 + 5 * i]
        assert live.sum() == doc["methods"][m]["length"] + 1  # t = 0 .. the deciding step


def test_tcp_height_matches_the_tcp_site(episode):
    ep = episode["ep"]
    env = ep["env"]
    model = env.mj_models[0]
    data = mujoco.MjData(model)
    for b in range(len(METHODS)):
        for t in range(MAX_STEPS + 1):
            data.qpos[:] = ep["qpos"][b, t]
            mujoco.mj_forward(model, data)
            # The observation comes from the kinematics of the last substep's start (5 ms
            # before qpos), hence the millimetre tolerance.
            assert abs(data.site_xpos[env.ids.tcp_site][2] - ep["height"][b, t]) < 2e-3, (b, t)


def test_video_or_frame_strip(episode, gl):
    if gl[0] is None:
        pytest.skip(f"MuJoCo cannot render on this machine: {gl[1]}")
    video, strip = episode["video"], pt.strip_path(episode["video"])
    try:
        import imageio  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        assert strip.read_bytes().startswith(PNG_MAGIC) and not video.exists()
    else:
        assert video.stat().st_size > 1000 and not strip.exists()


# argv with placeholders {policy} (the push policy), {empty} (a folder without checkpoint),
# {file} (a regular file), {nowhere}; the message expected on stderr.
BAD_INPUT = {
    "unknown task": (["--task", "fly"], "unknown --task 'fly'"),
    "unknown robot": (["--robot", "ur5"], "unknown --robot 'ur5'"),
    "unknown gripper": (["--gripper", "G9"], "unknown --gripper 'G9'"),
    "gripper too heavy": (["--gripper", "G6"], "too heavy for franka"),
    "unknown method": (["--methods", "dp,magic"], "unknown method 'magic'"),
    "bc method": (["--methods", "dp,bc"], "'bc' is not a diffusion method"),
    "oracle method": (["--methods", "oracle"], "'oracle' is not a diffusion method"),
    "no method": (["--methods", ","], "names no method"),
    "method twice": (["--methods", "dp,dp"], "names a method twice"),
    "bad episode": (["--episode", "-1"], "--episode=-1"),
    "bad seed": (["--seed", "-1"], "--seed=-1 is out of range"),
    "bad max steps": (["--max-steps", "0"], "max_steps=0"),
    "not an int": (["--seed", "one"], "invalid int value"),
    "unknown option": (["--option", "colour=red"], "--option: unknown push option(s)"),
    "bad option": (["--option", "servo=fast"], "--option: servo='fast' is unknown"),
    "max steps as option": (["--option", "max_steps=9"], "give it as --max-steps"),
    "unknown height": (["--height", "elbow"], "unknown --height"),
    "unknown tilt axis": (["--tilt-axis", "z"], "unknown --tilt-axis"),
    "unknown rotation map": (["--rotation-map", "maybe"], "--rotation-map 'maybe'"),
    "missing policy": (["--policy", "{nowhere}"], "does not exist"),
    "no checkpoint": (["--policy", "{empty}"], "no checkpoint"),
    "policy of another task": (["--task", "pour"], "was trained on task 'push', not 'pour'"),
    "out not png": (["--out", "{out}/plot.jpg"], "must end with .png"),
    "unwritable out": (["--out", "{file}/plot.png"], "cannot be written"),
    "video not mp4": (["--video", "{out}/clip.avi"], "must end with .mp4"),
    "unwritable video": (["--video", "{file}/clip.mp4"], "cannot be written"),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, policy, tmp_path, capsys):
    empty, file = tmp_path / "empty", tmp_path / "file"
    empty.mkdir()
    file.write_text("not a folder")
    out = tmp_path / "out"
    places = {
        "policy": policy,
        "empty": empty,
        "file": file,
        "nowhere": tmp_path / "no",
        "out": out,
    }
    template, message = BAD_INPUT[case]
    argv = [a.format(**places) for a in template]
    defaults = {"--policy": policy, "--out": out / "plot.png", "--max-steps": MAX_STEPS}
    argv += [str(x) for flag, v in defaults.items() if flag not in argv for x in (flag, v)]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert run_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before and not out.exists()
    assert file.read_text() == "not a folder" and not any(empty.iterdir())


def test_no_gl_exits_2_naming_mujoco_gl_before_the_episode(policy, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "disable")  # MuJoCo's switch for "no OpenGL"
    monkeypatch.setattr(pt, "run_episode", lambda *a: pytest.fail("the episode ran"))
    out = tmp_path / "out"
    argv = ["--policy", policy, "--out", out / "plot.png", "--video", out / "clip.mp4"]
    assert run_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "MUJOCO_GL=disable" in err, err
    assert not out.exists()


def test_pour_with_the_pot_sideways_plots_the_tilt_about_x():
    assert pt.validate(pt._parser().parse_args(["--task", "pour"]))["tilt_axis"] == "x"
    args = pt._parser().parse_args(["--task", "pour", "--option", "object_yaw=0"])
    assert pt.validate(args)["tilt_axis"] == "y"  # the spout along +x: the tilt is about y


def test_default_paths_follow_task_and_gripper():
    assert pt.DEFAULT_OUT.format(task="pour", gripper="G3") == "out/trajectory_pour_G3.png"
    args = pt._parser().parse_args(["--task", "pour"])
    assert pt.validate(args)["policy"] == Path("results/policies/pour/diffusion_default_cubic")
