"""benchmarks.perf.contacts: the active-contact and constraint-row counts
(`envs.physics.active_counts`, both backends) are C MuJoCo's ``ncon`` and ``nefc`` on the
same states (the shipped demonstrations' grasps included), and its phases cover the expert's
path."""

from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from benchmarks.perf import contacts as ct
from dpadapt_jax.data import load_dataset
from envs import physics

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("backend", ["jax", "warp"])
def test_counts_are_c_mujocos_on_the_demonstrations_states(backend):
    if backend == "warp" and not physics.warp_available():
        pytest.skip("warp-lang is not installed")
    data = load_dataset(REPO / "results" / "datasets" / "pick_place_g0_states")
    env = envs.load("pick_place", "franka", ["G0"])
    m = env.mj_models[0]
    mx = mjx.put_model(m, impl=backend)
    count = jax.jit(lambda d: physics.active_counts(mjx.forward(mx, d)))
    d = mujoco.MjData(m)
    sizes = physics.WarpSizes()
    template = (
        mjx.make_data(mx)
        if backend == "jax"
        else mjx.make_data(m, impl="warp", naconmax=sizes.contacts, njmax=sizes.rows)
    )
    seen = set()
    for i in range(0, data.episode_ends[0], 3):  # the first demonstration, every 3rd step
        d.qpos[:], d.qvel[:] = data.qpos[i], data.qvel[i]
        mujoco.mj_forward(m, d)
        dx = template.replace(qpos=jax.numpy.asarray(d.qpos), qvel=jax.numpy.asarray(d.qvel))
        contacts, rows = (int(x) for x in count(dx))
        assert (contacts, rows) == (d.ncon, d.nefc), i
        seen.add(d.ncon)
    assert len(seen) >= 3 and max(seen) >= 8  # the free object, the grasp, the placing


def test_phases_cover_the_expert_path():
    assert [ct.phase_of("pick_place", t) for t in (0, 15, 16, 26, 31, 68, 69)] == [
        "approach",
        "approach",
        "descend",
        "close",
        "lift",
        "retreat",
        "after",
    ]
    assert ct.phase_of("push", 5) == "all"
    contacts = np.array([[[1, 2]] * 20, [[3, 4]] * 20])
    done = np.zeros((2, 20), bool)
    done[1, 10:] = True
    summary = ct.summarize("pick_place", contacts, contacts + 10, done)
    assert summary["approach"]["contacts_max"] == 4 and summary["descend"]["contacts_max"] == 2
