"""The CALVIN backend: ``--env.type=calvin`` registers, fails with install instructions without calvin_env
(also through ``limt eval``), and its wrapper maps a PlayTableSimEnv-like sim to the play table's API.

calvin_env is not installed here: the wrapper runs against a fake sim that follows calvin_env's documented
interface (``reset(robot_obs, scene_obs)``, ``step(action) -> (obs, 0, False, info)``, blocks named
``block_<colour>`` in the scene yaml's order).
"""

from __future__ import annotations

import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig

import lerobot_policy_limt  # noqa: F401  (registers the env configs)
from limt_lerobot.envs import calvin as calvin_mod
from limt_lerobot.envs.calvin import CALVIN_TASKS, CalvinEnv, CalvinNotInstalledError
from limt_lerobot.tasks import TARGET_TASKS, get_task

INSTALL_PHRASES = ("git clone --recursive https://github.com/mees/calvin_env.git", "pip install -e tacto",
                   "pip install -e .", "data/", "--env.data_path", "--env.type=limt_playtable")


@pytest.fixture
def no_calvin(monkeypatch):
    """calvin_env absent, whatever this machine has."""
    monkeypatch.setattr(calvin_mod, "calvin_available", lambda: False)


# ------------------------------------------------------------------------------------------------ the config
def test_calvin_config_registers_like_the_play_table():
    from lerobot_policy_limt.env_calvin import CalvinEnvConfig

    cls = EnvConfig.get_choice_class("calvin")
    assert cls is CalvinEnvConfig
    cfg, play = cls(), EnvConfig.get_choice_class("limt_playtable")()
    assert cfg.type == "calvin" and cfg.gym_id == "limt/Calvin-v0"
    assert cfg.features == play.features and cfg.features_map == play.features_map
    assert cfg.features["pixels"].shape == (64, 64, 3) and cfg.features["agent_pos"].shape == (7,)
    assert cls(task="multi").task_names() == TARGET_TASKS
    assert cls(task="open_drawer,turn_off_led").task_names() == ("open_drawer", "turn_off_led")
    with pytest.raises(ValueError, match="unknown CALVIN task"):
        cls(task="push_red_block_left")  # its rule is play-table geometry
    kw = cls(data_path="/x/data").gym_kwargs_for("close_drawer")
    assert kw["task"] == "close_drawer" and kw["data_path"] == "/x/data" and kw["instruction_split"] == "val"
    # the same env processors (image and scene keys renamed to the dataset contract's)
    pre, _ = cfg.get_env_processors()
    obs = pre({"observation.image": 1, "observation.scene_obs": 2, "observation.state": 3})
    assert {"observation.images.static", "observation.scene_state", "observation.state"} <= set(obs)
    assert "observation.image" not in obs and "observation.scene_obs" not in obs


def _check_install_message(exc: BaseException) -> None:
    text = str(exc)
    for phrase in INSTALL_PHRASES:
        assert phrase in text, phrase
    assert exc.__cause__ is None and (exc.__context__ is None or exc.__suppress_context__)


def test_making_it_without_calvin_env_says_how_to_install(no_calvin):
    import gymnasium as gym

    cfg = EnvConfig.get_choice_class("calvin")(task="multi")
    with pytest.raises(CalvinNotInstalledError) as info:
        cfg.create_envs(2)
    _check_install_message(info.value)
    with pytest.raises(CalvinNotInstalledError):
        CalvinEnv()
    with pytest.raises(CalvinNotInstalledError):
        gym.make("limt/Calvin-v0")
    with pytest.raises(CalvinNotInstalledError):
        calvin_mod.make_calvin_env(task="open_drawer")


def test_limt_eval_routes_calvin_like_the_play_table(no_calvin, tmp_path, capsys):
    from limt_lerobot import cli

    with pytest.raises(CalvinNotInstalledError) as info:
        cli._main(["eval", "--env.type=calvin", "--episodes_per_task=1", "--steps=2", "--progress=false",
                   f"--output_dir={tmp_path}"])
    _check_install_message(info.value)
    # the command itself prints the instructions and exits 2, without a traceback
    rc = cli.main(["eval", "--env.type=calvin", "--episodes_per_task=1", "--steps=2", "--progress=false",
                   f"--output_dir={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    for phrase in INSTALL_PHRASES:
        assert phrase in err, phrase


# ------------------------------------------------------------------------------------------------ the wrapper
class _Obj:
    def __init__(self, name):
        self.name = name


class _Scene:
    movable_objects = [_Obj("block_pink"), _Obj("block_blue"), _Obj("block_red")]  # not the project's order
    surfaces = None


class FakeSim:
    """calvin_env's PlayTableSimEnv interface; the drawer follows the y action (5 mm per step at 1)."""

    def __init__(self):
        self.scene = _Scene()
        self.actions: list[np.ndarray] = []
        self.closed = False

    def reset(self, robot_obs=None, scene_obs=None):
        self.robot, self.state = np.array(robot_obs, float), np.array(scene_obs, float)
        return self._obs()

    def step(self, action):
        assert action[6] in (-1, 1)  # calvin_env's assert
        self.actions.append(np.array(action))
        self.state[1] = np.clip(self.state[1] - 0.005 * action[1], 0.0, 0.22)
        return self._obs(), 0, False, {}

    def _obs(self):
        return {"rgb_obs": {"rgb_static": np.full((200, 200, 3), 9, np.uint8)}, "robot_obs": self.robot.copy(),
                "scene_obs": self.state.copy(), "depth_obs": {}}

    def close(self):
        self.closed = True


def test_wrapper_maps_observations_and_resets_feasibly():
    env = CalvinEnv(task="open_drawer", sim=FakeSim(), instruction_split="val")
    assert set(env.observation_space.spaces) == {"pixels", "agent_pos", "robot_obs", "scene_obs"}
    for task in CALVIN_TASKS:
        obs, info = env.reset(seed=3, options={"task": task})
        assert info == {"is_success": False, "task": task} and env.task_name == task
        assert env.task_description == get_task(task).val_instruction
        assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
        assert obs["agent_pos"].shape == (7,) and obs["robot_obs"].shape == (15,) and obs["scene_obs"].shape == (24,)
        assert get_task(task).feasible(obs["scene_obs"])
        s = obs["scene_obs"]
        assert s[4] == float(s[3] > 0.044)  # the lightbulb agrees with the switch
    # blocks: CALVIN's order in the sim, red / blue / pink in the observation
    sim = env.sim
    np.testing.assert_allclose(obs["scene_obs"][6:12], sim.state[18:24], atol=1e-6)  # red is the sim's third
    np.testing.assert_allclose(obs["scene_obs"][18:24], sim.state[6:12], atol=1e-6)  # pink is its first
    # seeded resets repeat
    a, _ = env.reset(seed=11, options={"task": "close_drawer"})
    b, _ = env.reset(seed=11)
    np.testing.assert_array_equal(a["scene_obs"], b["scene_obs"])
    env.close()
    assert sim.closed


def test_wrapper_steps_binarise_the_gripper_and_detect_success():
    sim = FakeSim()
    env = CalvinEnv(task="open_drawer", sim=sim)
    obs, _ = env.reset(seed=0)
    start = obs["scene_obs"][1]
    _, r, term, trunc, info = env.step(np.array([0, 0, 0, 0, 0, 0, 0.3]))
    assert sim.actions[-1][6] == 1.0 and r == 0.0 and not term and not info["is_success"]
    env.step(np.array([0, 0, 0, 0, 0, 0, -0.2]))
    assert sim.actions[-1][6] == -1.0
    with pytest.raises(ValueError):
        env.step(np.zeros(6))
    steps = 0
    while True:
        obs, r, term, trunc, info = env.step(np.array([0, -1, 0, 0, 0, 0, 1.0]))  # pull: the drawer opens
        steps += 1
        if term or steps > 60:
            break
    assert term and r == 1.0 and info["is_success"] and obs["scene_obs"][1] - start > 0.12
    # a task switch measures success from the state at the switch
    env.set_task("close_drawer")
    _, r, term, _, info = env.step(np.zeros(7))
    assert not info["is_success"] and info["task"] == "close_drawer"


def test_start_scene_sampler_is_feasible_for_every_task():
    rng = np.random.default_rng(0)
    for task in CALVIN_TASKS:
        for _ in range(20):
            s = calvin_mod.sample_start_scene(get_task(task), rng)
            assert get_task(task).feasible(s), task
            blocks = s[6:24].reshape(3, 6)[:, :2]
            gaps = [np.linalg.norm(blocks[i] - blocks[j]) for i in range(3) for j in range(i + 1, 3)]
            assert min(gaps) >= calvin_mod.MIN_BLOCK_GAP - 1e-9
