"""The unroll core's contract (`envs.unroll`) and the task facts the method code reads.

Nothing here compiles: the core checks its arguments and answers from its program cache
before tracing, and the task facts are plain numbers of the scenes. The core's episodes are
tested through its actors (test_tasks, test_experts, test_rollout, the sweep tests).
"""

import jax.numpy as jnp
import pytest

import envs
from dpadapt_jax.rollout import gripper_contexts
from envs import props
from envs.tasks import ALL_TASKS, config_fields, task_class
from envs.tasks.pick_place import OBJECT_FACTS
from envs.tasks.pour import POST_WIDTH
from envs.unroll import Actor, compile_rollout, make_scripted_rollout, scripted_actor


@pytest.fixture(scope="module")
def env():
    return envs.load("pick_place", gripper=["G0"])


def _idle_actor(key="idle"):
    def init(shared, inputs, state, rng):
        return ()

    def plan(shared, inputs, state, history, i, carry):
        return jnp.zeros((2, 7)), carry

    return Actor(key=key, chunk=2, history=1, init=init, plan=plan)


def test_bad_arguments_are_refused_before_tracing(env):
    with pytest.raises(ValueError, match="n_chunks=0"):
        compile_rollout(env, _idle_actor(), 0)
    with pytest.raises(ValueError, match=r"record=\['speed'\] is unknown"):
        compile_rollout(env, _idle_actor(), 2, record=("obs", "speed"))
    run = make_scripted_rollout(env, n_steps=5)
    with pytest.raises(ValueError, match=r"replay has shape \(1, 4, 7\)"):
        run(jnp.zeros((1, 2), jnp.uint32), jnp.zeros(1, jnp.int32), jnp.zeros((1, 4, 7)), None)


def test_one_program_cache_keyed_by_env_actor_and_sizes(env):
    first = compile_rollout(env, _idle_actor(), 3, record=("obs",))
    same_env = envs.load("pick_place", gripper=["G0"])  # equal signature, another object
    assert compile_rollout(same_env, _idle_actor(), 3, record=("obs",)) is first
    assert compile_rollout(env, _idle_actor(), 4, record=("obs",)) is not first
    assert compile_rollout(env, _idle_actor("other"), 3, record=("obs",)) is not first
    assert compile_rollout(env, _idle_actor(), 3, record=("obs", "qpos")) is not first
    assert first.n_steps == 6 and first.traces() == 0  # nothing compiled yet
    assert scripted_actor(env, 5).chunk == 5


def test_each_task_answers_for_its_objects_grasp_and_surfaces():
    for name in ALL_TASKS:
        cls = task_class(name)
        assert cls.objects, name
        assert ("object" in config_fields(name)) == (len(cls.objects) > 1), name
    pick = envs.load("pick_place", gripper="G0", object="banana", platform_h=0.22)
    assert pick.grasp_width == pytest.approx(OBJECT_FACTS["banana"][2])
    assert pick.platform_shift == pytest.approx(0.13)  # case 3: 0.22 m against 0.09 m
    surface = pick.surface_model()
    assert surface.platform_top == 0.22 and surface.platform_half == props.PLATFORM_HALF
    assert surface.platform_center == pick.config.platform_xy
    push = envs.load("push", gripper="G0")
    assert push.surface_model().platform_top is None and push.platform_shift == 0.0
    assert push.grasp_width == pytest.approx(props.BLOCK_SIZE) and not push.adapts_rotation
    pour = envs.load("pour", gripper="G0")
    assert pour.grasp_width == POST_WIDTH and pour.adapts_rotation
    # pour's tilt map is a config field: off, the adapting methods leave the tilt unmapped
    flat = envs.load("pour", gripper="G2", tilt_map=False)
    assert not flat.adapts_rotation
    assert float(gripper_contexts(flat).rotation_on[0]) == 0.0
    assert float(gripper_contexts(envs.load("pour", gripper="G2")).rotation_on[0]) == 1.0
    with pytest.raises(ValueError, match="tilt_map 1: allowed true, false"):
        envs.load("pour", gripper="G0", tilt_map=1)
    assert pour.surface_model().platform_center == pour.config.object_xy  # under the teapot
    assert pour.obs_layout.obs_dim == 25 and pick.obs_layout.obs_dim == 22
