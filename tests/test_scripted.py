"""The scripted controller on the play table (real PyBullet, a few short episodes)."""

from __future__ import annotations

import numpy as np
import pytest

from limt_lerobot.envs.playtable import PlayTableEnv
from limt_lerobot.envs.scripted import ScriptedController
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.registry import TARGET_TASKS

MAX_STEPS = 120  # generous: the controller needs about 10-45 steps per target task


@pytest.fixture(scope="module")
def env():
    e = PlayTableEnv(terminate_on_success=False)
    yield e
    e.close()


def _run(env, ctrl, task, obs, max_steps=MAX_STEPS):
    """Steps to the first success of ``task`` (None if none), checking every action on the way."""
    ctrl.reset(task)
    for t in range(max_steps):
        a = ctrl.act(obs)
        assert a.shape == (7,) and a.dtype == np.float32
        assert np.all(np.abs(a[:6]) <= 1.0) and a[6] in (-1.0, 1.0)
        obs, _, _, _, info = env.step(a)
        if info["is_success"]:
            return t + 1, obs
    return None, obs


@pytest.mark.parametrize("task", TARGET_TASKS)
def test_scripted_controller_completes_each_target_task(env, task):
    ctrl = ScriptedController(seed=0)
    for seed in (0, 1):
        obs, _ = env.reset(seed=100 + seed, options={"task": task})
        steps, _ = _run(env, ctrl, task, obs)
        assert steps is not None, f"{task} failed from seed {100 + seed}"
        assert steps <= 80, f"{task} took {steps} steps"


@pytest.mark.parametrize(
    "task", ["turn_off_lightbulb", "turn_off_led", "push_red_block_left", "push_pink_block_right"]
)
def test_scripted_controller_completes_other_play_tasks(env, task):
    obs, _ = env.reset(seed=7, options={"task": task})
    steps, _ = _run(env, ScriptedController(seed=0), task, obs)
    assert steps is not None, task


def test_scripted_controller_with_action_noise(env):
    obs, _ = env.reset(seed=3, options={"task": "open_drawer"})
    steps, _ = _run(env, ScriptedController(noise_std=0.2, seed=1), "open_drawer", obs)
    assert steps is not None


def test_chained_tasks_replan_from_the_current_state(env):
    """Open then close the drawer, press the button twice (LED on then off), as play recording does."""
    ctrl = ScriptedController(seed=0)
    obs, _ = env.reset(seed=4, options={"task": "open_drawer"})
    led = obs["scene_obs"][S.LED]
    presses = ("turn_off_led", "turn_on_led") if led else ("turn_on_led", "turn_off_led")
    for task in ("open_drawer", "close_drawer") + presses:
        if task != "open_drawer":
            env.set_task(task)
        steps, obs = _run(env, ctrl, task, obs)
        assert steps is not None, task
        for _ in range(60):  # finish the plan (retreat) so the next task starts from rest
            if ctrl.done:
                break
            obs, *_ = env.step(ctrl.act(obs))
        assert ctrl.done
    assert obs["scene_obs"][S.LED] == led


def test_done_and_bad_inputs():
    ctrl = ScriptedController()
    with pytest.raises(RuntimeError, match="reset"):
        ctrl.act({"robot_obs": np.zeros(15), "scene_obs": np.zeros(24)})
    with pytest.raises(ValueError, match="bake_a_cake.*open_drawer"):
        ctrl.reset("bake_a_cake")
    with pytest.raises(ValueError, match="noise_std"):
        ScriptedController(noise_std=-1.0)
    ctrl.reset("open_drawer")
    assert not ctrl.done
