"""The play table env (real PyBullet, tiny budgets)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from limt_lerobot.envs import PLAYTABLE_GYM_ID
from limt_lerobot.envs.playtable import PlayTableEnv
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.registry import PLAY_TASKS, TARGET_TASKS, get_task
from limt_lerobot.tasks.rules import ContactRule


@pytest.fixture(scope="module")
def env():
    e = PlayTableEnv(terminate_on_success=False)
    yield e
    e.close()


def _zero():
    return np.array([0, 0, 0, 0, 0, 0, 1], np.float32)


def test_env_checker_passes():
    e = gym.make(PLAYTABLE_GYM_ID, disable_env_checker=True).unwrapped
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warnings either
            check_env(e)
    finally:
        e.close()


def test_registered_with_default_and_overridden_episode_length():
    e = gym.make(PLAYTABLE_GYM_ID)
    assert e.spec.max_episode_steps == 360
    e.close()
    e = gym.make(PLAYTABLE_GYM_ID, max_episode_steps=50, task="turn_on_led")
    assert e.spec.max_episode_steps == 50
    e.reset(seed=0)
    assert e.get_wrapper_attr("task_name") == "turn_on_led"
    e.close()


def test_observation_shapes_dtypes_and_layouts(env):
    obs, info = env.reset(seed=3)
    assert set(obs) == {"pixels", "agent_pos", "robot_obs", "scene_obs"}
    assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
    for key, dim in (("agent_pos", 7), ("robot_obs", 15), ("scene_obs", 24)):
        assert obs[key].shape == (dim,) and obs[key].dtype == np.float32
    r, s = obs["robot_obs"], obs["scene_obs"]
    np.testing.assert_array_equal(obs["agent_pos"], r[:7])
    # robot near CALVIN's neutral pose, gripper open, pointing down
    assert np.linalg.norm(r[S.TCP_POS] - np.array(S.NEUTRAL_ROBOT_OBS[:3])) < 0.1
    assert abs(abs(r[3]) - np.pi) < 0.2 and abs(r[4]) < 0.2 and abs(r[5] - np.pi / 2) < 0.3
    assert abs(r[S.GRIPPER_WIDTH] - 0.08) < 1e-3 and r[S.GRIPPER_ACTION] == 1.0
    np.testing.assert_allclose(r[S.ARM_JOINTS], S.NEUTRAL_ROBOT_OBS[7:14], atol=0.05)
    # scene: joints in range, lights consistent, blocks resting on the desk
    for name, idx in (("slider", S.SLIDER), ("drawer", S.DRAWER), ("button", S.BUTTON), ("switch", S.SWITCH)):
        lo, hi = S.JOINT_RANGES[name]
        assert lo - 1e-4 <= s[idx] <= hi + 1e-4
    assert s[S.LIGHTBULB] == float(s[S.SWITCH] > S.SWITCH_THRESHOLD)
    assert s[S.LED] in (0.0, 1.0)
    for block in S.BLOCKS:
        pose = s[S.BLOCK_SLICES[block]]
        assert abs(pose[2] - (S.DESK_TOP_Z + S.BLOCK_SIZES[block][2] / 2)) < 0.005
    assert np.array_equal(env.render(), obs["pixels"])
    assert info == {"is_success": False, "task": env.task_name}


def test_image_size_200():
    e = PlayTableEnv(image_size=200)
    try:
        obs, _ = e.reset(seed=0)
        assert obs["pixels"].shape == (200, 200, 3)
        assert e.observation_space["pixels"].shape == (200, 200, 3)
    finally:
        e.close()


def test_joint_ranges_and_directions_match_scene_d(env):
    env.reset(seed=0)
    sc = env.scene
    p = sc.p
    ranges = {
        "base__slide": "slider",
        "base__drawer": "drawer",
        "base__button": "button",
        "base__switch": "switch",
    }
    directions = {
        "slider": S.SLIDER_HANDLE[1],
        "drawer": S.DRAWER_HANDLE[1],
        "button": S.BUTTON_TOP[1],
        "switch": S.SWITCH_HANDLE[1],
    }
    for j in sc.fixture_joints:
        info = p.getJointInfo(sc.desk, j)
        name = ranges[info[1].decode()]
        assert (info[8], info[9]) == pytest.approx(S.JOINT_RANGES[name])
        # the link moves along the contact point's direction, one metre per metre of joint
        p.resetJointState(sc.desk, j, 0.0)
        a = np.array(p.getLinkState(sc.desk, j, computeForwardKinematics=True)[4])
        p.resetJointState(sc.desk, j, 0.01)
        b = np.array(p.getLinkState(sc.desk, j, computeForwardKinematics=True)[4])
        np.testing.assert_allclose((b - a) / 0.01, directions[name], atol=1e-6)
    # scene D's URDF limits x 0.8 (calvin_env's scene D); slider 0 = right, larger = left (-x from
    # the robot, which faces +y)
    assert S.JOINT_RANGES == {
        "slider": (0.0, 0.28),
        "drawer": (0.0, 0.22),
        "button": (0.0, 0.02),
        "switch": (0.0, 0.088),
    }
    assert S.SLIDER_HANDLE[1][0] < 0


@pytest.mark.parametrize("task", TARGET_TASKS)
def test_reset_with_each_target_task_is_feasible(env, task):
    for seed in (0, 1):
        obs, info = env.reset(seed=seed, options={"task": task})
        assert get_task(task).feasible(obs["scene_obs"])
        assert info == {"is_success": False, "task": task}
        assert env.task_description in get_task(task).train_instructions
        assert env.task == env.task_description


def test_play_task_resets_are_feasible(env):
    for task in PLAY_TASKS:
        obs, info = env.reset(seed=5, options={"task": task})
        assert get_task(task).feasible(obs["scene_obs"]), task
        assert not info["is_success"]


def _drawn_scene(sample) -> np.ndarray:
    """The scene_obs (24,) of a start draw that ``PlayTableEnv._sample_scene`` returns (before physics)."""
    fixtures, led, blocks = sample
    s = np.zeros(S.SCENE_OBS_DIM)
    s[[S.SLIDER, S.DRAWER, S.BUTTON, S.SWITCH]] = fixtures
    s[S.LIGHTBULB], s[S.LED] = float(fixtures[3] > S.SWITCH_THRESHOLD), led
    for name, (pos, euler) in zip(S.BLOCKS, blocks):
        s[S.BLOCK_SLICES[name]] = (*pos, *euler)
    return s


def test_rule_start_draws_make_every_play_task_feasible(env):
    """The env's start draw shaped by a task's rule is feasible at once; the uniform draw alone (a rule that
    changes nothing) often is not, so the rule's ``start_draw`` is what makes resets feasible."""
    rng = np.random.default_rng(0)
    for name in PLAY_TASKS:
        task = get_task(name)
        for _ in range(20):
            s = _drawn_scene(env._sample_scene(task.rule, rng))
            assert task.feasible(s) and not task.success(s, s), name
        uniform = [_drawn_scene(env._sample_scene(ContactRule(), rng)) for _ in range(40)]
        assert not all(task.feasible(s) for s in uniform), name


def test_instruction_options_and_validation_split():
    e = PlayTableEnv(task="open_drawer", instruction_split="val")
    try:
        e.reset(seed=0)
        assert e.task_description == get_task("open_drawer").val_instruction
        e.reset(seed=0, options={"instruction": "open it"})
        assert e.task_description == "open it"
    finally:
        e.close()


def test_unknown_task_raises_value_error_naming_it(env):
    with pytest.raises(ValueError, match="bake_a_cake.*open_drawer"):
        PlayTableEnv(task="bake_a_cake")
    with pytest.raises(ValueError, match="bake_a_cake.*open_drawer"):
        env.reset(seed=0, options={"task": "bake_a_cake"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="bake_a_cake.*open_drawer"):
        env.set_task("bake_a_cake")


@pytest.mark.parametrize(
    "bad", [np.zeros(6), np.zeros((7, 1)), [0, 0, 0, np.nan, 0, 0, 1], [0, 0, np.inf, 0, 0, 0, 1], "forward"]
)
def test_malformed_action_raises_value_error_naming_it(env, bad):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action") as err:
        env.step(bad)
    assert repr(bad) in str(err.value)


def _count(img, rgb_lo, rgb_hi):
    lo, hi = np.array(rgb_lo), np.array(rgb_hi)
    return int(np.all((img >= lo) & (img <= hi), axis=-1).sum())


def test_led_toggles_on_each_press_and_lightbulb_follows_switch(env):
    env.reset(seed=0, options={"task": "turn_on_led"})
    sc = env.scene
    p = sc.p
    slide, drawer, button, switch = sc.fixture_joints
    led0 = env._scene_obs[S.LED]
    assert led0 == 0.0
    seq = [(0.015, 1), (0.02, 1), (0.0, 1), (0.012, 0), (0.0, 0), (0.016, 1)]  # (button depth, LED after)
    for depth, led in seq:
        p.resetJointState(sc.desk, button, depth)
        _, scene = sc.read()
        assert scene[S.LED] == led, (depth, scene[S.LED])
    for q, bulb in ((0.07, 1), (0.05, 1), (0.03, 0), (0.0, 0), (0.088, 1)):
        p.resetJointState(sc.desk, switch, q)
        _, scene = sc.read()
        assert scene[S.LIGHTBULB] == bulb, (q, scene[S.LIGHTBULB])


def test_lights_are_visible_in_the_64px_image(env):
    env.reset(seed=0)
    sc = env.scene
    sc.set_lights(0, 0)
    off = sc.render()
    sc.set_lights(1, 1)
    on = sc.render()
    green = ((0, 150, 0), (90, 255, 90))
    yellow = ((150, 150, 0), (255, 255, 90))
    assert _count(off, *green) == 0 and _count(on, *green) >= 3
    assert _count(off, *yellow) == 0 and _count(on, *yellow) >= 3


def test_actions_move_the_tcp_like_calvin(env):
    obs, _ = env.reset(seed=0)
    x0 = obs["robot_obs"][0]
    for _ in range(5):
        obs, *_ = env.step(np.array([1, 0, 0, 0, 0, 0, 1], np.float32))
    for _ in range(10):
        obs, *_ = env.step(_zero())
    assert obs["robot_obs"][0] - x0 == pytest.approx(5 * S.MAX_REL_POS, abs=0.006)
    obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, -0.3], np.float32))
    assert obs["robot_obs"][S.GRIPPER_ACTION] == -1.0


def test_set_task_changes_instruction_and_success_baseline(env):
    env.reset(seed=0, options={"task": "open_drawer"})
    sc = env.scene
    drawer = sc.fixture_joints[1]
    sc.p.resetJointState(sc.desk, drawer, 0.2)
    _, _, terminated, _, info = env.step(_zero())
    assert info["is_success"] and info["task"] == "open_drawer"
    env.set_task("close_drawer", instruction="shut it")
    assert env.task_description == "shut it" and env.task_name == "close_drawer"
    _, _, _, _, info = env.step(_zero())
    assert not info["is_success"] and info["task"] == "close_drawer"  # measured from the switch (0.2)
    sc.p.resetJointState(sc.desk, drawer, 0.05)
    _, reward, _, _, info = env.step(_zero())
    assert info["is_success"] and reward == 1.0
    env.set_task("open_drawer")
    assert env.task_description in get_task("open_drawer").train_instructions


def test_terminates_on_success_by_default():
    e = PlayTableEnv(task="open_drawer")
    try:
        e.reset(seed=0)
        e.scene.p.resetJointState(e.scene.desk, e.scene.fixture_joints[1], 0.2)
        _, reward, terminated, truncated, info = e.step(_zero())
        assert terminated and not truncated and reward == 1.0 and info["is_success"]
    finally:
        e.close()


def test_reset_is_deterministic_given_seed(env):
    a, _ = env.reset(seed=11, options={"task": "move_slider_left"})
    b, _ = env.reset(seed=11, options={"task": "move_slider_left"})
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    c, _ = env.reset(seed=12)
    assert not np.array_equal(a["scene_obs"], c["scene_obs"])


def test_lerobot_env_config_make_env_and_success_info():
    """lerobot-eval's env creation path: make_env(cfg, n_envs=2), the env processors, success info."""
    pytest.importorskip("lerobot")
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import preprocess_observation

    from lerobot_policy_limt.env_playtable import IMAGE_KEY, SCENE_KEY, PlayTableEnvConfig
    from limt_lerobot.envs.scripted import ScriptedController

    cfg = PlayTableEnvConfig(task="turn_on_led", episode_length=60)
    assert cfg.gym_id == PLAYTABLE_GYM_ID and cfg.package_name == "limt_lerobot.envs"
    assert cfg.features["pixels"].shape == (64, 64, 3) and cfg.features_map["pixels"] == IMAGE_KEY
    assert PlayTableEnvConfig(task="multi").task_names() == TARGET_TASKS
    with pytest.raises(ValueError, match="bake_a_cake"):
        PlayTableEnvConfig(task="open_drawer,bake_a_cake")
    envs = make_env(cfg, n_envs=2)
    vec = envs["limt_playtable"][0]
    try:
        assert vec.call("_max_episode_steps")[0] == 60
        assert list(vec.call("task_description")) == [get_task("turn_on_led").val_instruction] * 2
        obs, _ = vec.reset(seed=0)
        pre, _ = cfg.get_env_processors()
        batch = pre(preprocess_observation(obs))
        assert batch[IMAGE_KEY].shape == (2, 3, 64, 64) and batch[SCENE_KEY].shape == (2, 24)
        assert batch["observation.state"].shape == (2, 7)
        ctrls = [ScriptedController() for _ in range(2)]
        for c in ctrls:
            c.reset("turn_on_led")
        succeeded = np.zeros(2, bool)
        for _ in range(40):
            actions = np.stack([c.act({k: v[i] for k, v in obs.items()}) for i, c in enumerate(ctrls)])
            obs, reward, terminated, truncated, info = vec.step(actions)
            if "final_info" in info:  # the episode ended on success, then reset in the same step
                ended = info["_final_info"]
                succeeded |= ended & info["final_info"]["is_success"] & terminated
                for i in np.flatnonzero(ended):
                    ctrls[i].reset("turn_on_led")
            if succeeded.all():
                break
        assert succeeded.all()
    finally:
        vec.close()


def test_dev_and_test_splits_draw_their_own_instructions():
    task = get_task("close_drawer")
    for split, texts in (("dev", task.dev_instructions), ("test", task.test_instructions)):
        e = PlayTableEnv(task="close_drawer", instruction_split=split)
        try:
            seen = set()
            for seed in range(12):
                e.reset(seed=seed)
                seen.add(e.task_description)
            assert seen == set(texts), (split, seen)
        finally:
            e.close()
    with pytest.raises(ValueError, match="must be one of train, dev, test, val"):
        PlayTableEnv(task="close_drawer", instruction_split="held_out")


def test_reset_to_a_recorded_state_replays_its_future():
    """``reset(options={"robot_obs", "scene_obs"})`` puts the world in a recorded state (CALVIN's reset): the
    scene exactly, the arm to within a millimetre, and the same actions then lead to nearly the same future."""
    rng = np.random.default_rng(0)
    first, second = PlayTableEnv(task="turn_on_lightbulb"), PlayTableEnv(task="turn_on_lightbulb")
    try:
        obs, _ = first.reset(seed=3)
        drift = np.array([0.8, -0.6, 0.4, 0, 0, 0, 1], np.float32)  # a steady reach, with noise on top
        actions = np.clip(drift + rng.uniform(-0.3, 0.3, (8, 7)), -1, 1).astype(np.float32)
        trace = [obs]
        for a in actions:
            trace.append(first.step(a)[0])
        k = 3
        state = {"robot_obs": trace[k]["robot_obs"], "scene_obs": trace[k]["scene_obs"]}
        restored, _ = second.reset(options=state)
        np.testing.assert_allclose(restored["scene_obs"], trace[k]["scene_obs"], atol=1e-6)
        np.testing.assert_allclose(restored["robot_obs"][:6], trace[k]["robot_obs"][:6], atol=1e-3)
        assert restored["pixels"].shape == trace[k]["pixels"].shape
        moved = np.linalg.norm(trace[-1]["robot_obs"][:3] - trace[k]["robot_obs"][:3])
        for a in actions[k:]:
            replayed = second.step(a)[0]
        recorded = trace[-1]
        assert moved > 0.05  # the arm travelled, so the match below is not a standstill
        # the controller's target, which leads the arm by up to max_target_lead, is not part of the state: the
        # replayed arm starts from rest and lags the recording by about that lead
        lag = np.linalg.norm(replayed["robot_obs"][:3] - recorded["robot_obs"][:3])
        assert lag < 0.25 * moved, (lag, moved)
        np.testing.assert_allclose(replayed["scene_obs"][:6], recorded["scene_obs"][:6], atol=1e-3)
        with pytest.raises(ValueError, match="pass both"):
            second.reset(options={"robot_obs": trace[0]["robot_obs"]})
        with pytest.raises(ValueError, match="must hold 15 values"):
            second.reset(options={"robot_obs": trace[0]["robot_obs"][:7], "scene_obs": trace[0]["scene_obs"]})
    finally:
        first.close()
        second.close()
