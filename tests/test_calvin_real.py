"""The CALVIN backend against CALVIN's own simulator (calvin_env, installed by ``make calvin``).

Skipped, with the reason, where calvin_env is not installed. Each test builds scene D once per module
(about 3 s) and steps it on the CPU (about 40 steps/s at 64x64), so the module stays within a few minutes.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from limt_lerobot.envs import calvin as calvin_mod

pytestmark = pytest.mark.skipif(
    not calvin_mod.calvin_available(), reason="calvin_env is not installed (make calvin installs it)"
)

from limt_lerobot.tasks import calvin_language  # noqa: E402
from limt_lerobot.tasks import scene as S  # noqa: E402
from limt_lerobot.tasks.geometry import CALVIN_D, PLAYTABLE  # noqa: E402
from limt_lerobot.tasks.registry import TARGET_TASKS, calvin_instructions_of, get_task, task_index  # noqa: E402
from limt_lerobot.tasks.rewards import reward_np  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = calvin_mod.CalvinEnv(
        task="open_drawer", image_size=64, instruction_split="test", terminate_on_success=False
    )
    yield e
    e.close()


def _expert(task: str, noise: float = 0.0, seed: int = 0):
    from dataset_tools.scripted_play import play_backend

    ctrl = play_backend("calvin").make_controller(noise, seed)
    ctrl.reset(task)
    return ctrl


# ------------------------------------------------------------------------------------------------ the env
def test_observations_resets_instructions_and_block_order(env):
    assert set(env.observation_space.spaces) == {"pixels", "agent_pos", "robot_obs", "scene_obs"}
    for task in calvin_mod.CALVIN_TASKS:
        obs, info = env.reset(seed=3, options={"task": task})
        assert info == {"is_success": False, "task": task} and env.task_name == task
        assert env.task_description == calvin_language.val_instruction(task)  # CALVIN's validation directive
        assert (
            obs["pixels"].shape == (64, 64, 3)
            and obs["pixels"].dtype == np.uint8
            and obs["pixels"].std() > 10
        )
        assert (
            obs["agent_pos"].shape == (7,)
            and obs["robot_obs"].shape == (15,)
            and obs["scene_obs"].shape == (24,)
        )
        np.testing.assert_allclose(obs["robot_obs"][:3], S.NEUTRAL_ROBOT_OBS[:3], atol=0.01)
        s = obs["scene_obs"]
        assert get_task(task).feasible(s, "calvin_d") and not get_task(task).success(s, s)
        assert s[S.LIGHTBULB] == float(s[S.SWITCH] > S.SWITCH_THRESHOLD)
    # the project's block order (red, blue, pink) read from the sim's own bodies
    import pybullet as p

    for name, sl in S.BLOCK_SLICES.items():
        body = next(o for o in env.sim.scene.movable_objects if o.name == f"block_{name}")
        pos = p.getBasePositionAndOrientation(body.uid, physicsClientId=env.sim.cid)[0]
        np.testing.assert_allclose(obs["scene_obs"][sl][:3], pos, atol=1e-4)
    # seeded resets repeat; training instructions are CALVIN's, without the validation directive
    a, _ = env.reset(seed=11, options={"task": "close_drawer"})
    b, _ = env.reset(seed=11)
    np.testing.assert_allclose(a["scene_obs"], b["scene_obs"], atol=1e-6)
    env.instruction_split = "train"
    texts = {
        env.reset(seed=i, options={"task": "turn_on_led"})[0] is not None and env.task_description
        for i in range(8)
    }
    env.instruction_split = "val"
    assert texts <= set(calvin_language.train_instructions("turn_on_led")) and len(texts) > 1


def test_binary_gripper_bad_actions_and_task_switching(env):
    env.reset(seed=0, options={"task": "open_drawer"})
    env.step(np.array([0, 0, 0, 0, 0, 0, 0.3]))
    assert env.sim.robot.gripper_action == 1
    obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, -0.2]))
    assert env.sim.robot.gripper_action == -1 and obs["robot_obs"][S.GRIPPER_ACTION] == -1
    with pytest.raises(ValueError, match="7 finite numbers"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="contact information"):
        env.reset(options={"task": "lift_red_block_table"})
    # the expert opens the drawer; after a switch to close_drawer success is measured from the switch
    obs, _ = env.reset(seed=1, options={"task": "open_drawer"})
    ctrl = _expert("open_drawer")
    for _ in range(150):
        obs, r, term, _, info = env.step(ctrl.act(obs))
        if info["is_success"]:
            break
    assert info["is_success"] and r == 1.0
    env.set_task("close_drawer")
    obs, r, _, _, info = env.step(np.zeros(7) + np.array([0, 0, 0, 0, 0, 0, 1]))
    assert not info["is_success"] and info["task"] == "close_drawer" and r == 0.0


def test_registry_agrees_with_calvin_oracle_on_scripted_rollouts(env):
    """Every transition of expert rollouts (one per target task, successes included), all backend tasks."""
    oracle = calvin_mod.calvin_oracle()
    names = set(calvin_mod.CALVIN_TASKS)
    compared, positives = 0, {t: 0 for t in names}
    for i, task in enumerate(TARGET_TASKS):
        obs, _ = env.reset(seed=100 + i, options={"task": task})
        start, start_info = obs["scene_obs"].copy(), env.start_sim_info
        ctrl = _expert(task, noise=0.1, seed=i)
        for _ in range(160):
            obs, *_ = env.step(ctrl.act(obs))
            said = oracle.get_task_info_for_set(start_info, env.sim_info, names)
            for name in names:
                ours = get_task(name).success(start, obs["scene_obs"])
                assert ours == (name in said), (name, task, start[:6], obs["scene_obs"][:6])
                positives[name] += ours
                compared += 1
            if ctrl.done:
                break
    assert compared > 1000 and all(positives[t] > 0 for t in TARGET_TASKS), positives


# ------------------------------------------------------------------------------------------------ geometry
def _ray(sim, a, b):
    import pybullet as p

    hit = p.rayTest(a, b, physicsClientId=sim.cid)[0]
    return (hit[1], np.asarray(hit[3])) if hit[0] >= 0 else (None, None)


def _link(sim, name: str) -> int:
    import pybullet as p

    uid = sim.scene.fixed_objects[0].uid
    return next(
        j
        for j in range(p.getNumJoints(uid, physicsClientId=sim.cid))
        if p.getJointInfo(uid, j, physicsClientId=sim.cid)[12].decode() == name
    )


def _drive_tcp(env, target, steps: int = 40) -> np.ndarray:
    """Move the TCP to ``target`` (hand down, gripper closed) through a point above it; returns proprio (7,)."""
    target = np.asarray(target, float)
    for point, n in ((target + (0, 0, 0.12), steps), (target, steps)):
        for _ in range(n):
            obs, *_ = env.sim.step((tuple(point), tuple(S.EULER_DOWN), -1))
    return np.asarray(obs["robot_obs"][:7], np.float32)


def test_calvin_geometry_matches_the_sim_and_zeroes_the_distance_term(env):
    env.reset(seed=0, options={"task": "open_drawer"})
    sim = env.sim
    zero = np.zeros(24)
    zero[6:24] = env._scene_obs[6:24]  # blocks where they are; every joint at 0
    sim.reset(robot_obs=np.asarray(S.NEUTRAL_ROBOT_OBS), scene_obs=env._to_calvin_order(zero))
    import pybullet as p

    # the fingertips' reach below the TCP, from the robot's own links
    r = sim.robot.robot_uid
    tcp = p.getLinkState(r, sim.robot.tcp_link_id, physicsClientId=sim.cid)[4][2]
    tips = min(
        p.getAABB(r, j, physicsClientId=sim.cid)[0][2]
        for j in range(p.getNumJoints(r, physicsClientId=sim.cid))
        if b"finger" in p.getJointInfo(r, j, physicsClientId=sim.cid)[12]
    )
    reach = tcp - tips
    assert 0.012 < reach < 0.025
    # drawer: the contact point lies in the gap between the handle bar (towards -y) and the drawer's face
    d = np.asarray(CALVIN_D.drawer_handle.point)
    drawer = _link(sim, "drawer_link")
    link, hit = _ray(sim, d - (0, 0, reach - 0.005), d - (0, 0.06, reach - 0.005))
    assert link == drawer and 0.01 < d[1] - hit[1] < 0.035
    link, hit = _ray(sim, d - (0, 0, reach - 0.005), d + (0, 0.06, -(reach - 0.005)))
    assert link == drawer and 0.01 < hit[1] - d[1] < 0.035
    # button: the fingertips touch its top
    b = np.asarray(CALVIN_D.button_top.point)
    link, hit = _ray(sim, b + (0, 0, 0.1), b - (0, 0, 0.1))
    assert link == _link(sim, "button_link") and abs((b[2] - reach) - hit[2]) < 0.006
    # switch: its bar's front face is just in front of the fingertips' reach (+y)
    w = np.asarray(CALVIN_D.switch_handle.point)
    link, hit = _ray(sim, w - (0, 0, reach - 0.01), w + (0, 0.06, -(reach - 0.01)))
    assert link == _link(sim, "switch_link") and 0.005 < hit[1] - w[1] < 0.03
    # the TCP driven there: the distance term of R is near zero with CALVIN's geometry, not with the play table's
    scene = env._to_project_order(sim.get_obs()["scene_obs"])
    for task, point in (("open_drawer", d), ("turn_on_led", b), ("turn_on_lightbulb", w)):
        proprio = _drive_tcp(env, point)
        scene = env._to_project_order(sim.get_obs()["scene_obs"])
        dist = {
            g.name: 1.0 - float(reward_np(task_index(task), proprio, scene, scene, g.name))
            for g in (CALVIN_D, PLAYTABLE)
        }
        assert dist["calvin_d"] < 0.03 and dist["playtable"] > 0.04, (task, dist)


# ------------------------------------------------------------------------------------------------ the pipeline
def test_record_in_calvin_d_round_trips_through_convert_calvin(tmp_path):
    from dataset_tools.calvin_format import CalvinSplit
    from dataset_tools.convert_calvin import convert_calvin
    from dataset_tools.record_play import record_calvin_split
    from limt_lerobot.data import read_columns, read_limt_meta

    raw = tmp_path / "calvin_raw"
    rec = record_calvin_split(raw, episodes=2, seed=4, image_size=96, sequence_length=120, progress=False)
    split = CalvinSplit(raw)
    assert rec.episodes >= 2 and len(split.windows) == rec.episodes
    assert all(w.instruction in calvin_language.CALVIN_TRAIN[w.task] for w in split.windows)
    frame = split.read_frame(split.windows[0].start)
    assert (
        frame["rgb_static"].shape == (96, 96, 3) and frame["rgb_static"].std() > 10
    )  # rendered by calvin_env
    out = tmp_path / "converted"
    conv = convert_calvin(raw, out, image_size=64, progress=False)
    meta = read_limt_meta(out)
    assert conv.episodes == rec.episodes and meta["reward_geometry"] == "calvin_d"
    assert meta["source"]["calvin_split"] == "training"
    cols = read_columns(out, ["next.reward", "observation.task_id"])
    assert np.isfinite(cols["next.reward"]).all()


def test_record_play_lerobot_in_calvin_d(tmp_path):
    from dataset_tools.record_play import record_play
    from limt_lerobot.data import episode_table, read_limt_meta

    out = tmp_path / "play_calvin"
    summary = record_play(out, episodes=2, seed=2, sequence_length=100, progress=False, env="calvin")
    meta = read_limt_meta(out)
    assert (
        summary.episodes == 2 and meta["reward_geometry"] == "calvin_d" and meta["source"]["type"] == "calvin"
    )
    assert read_limt_meta(out.parent / f"{out.name}-play")["reward_geometry"] == "calvin_d"
    rows = episode_table(out)
    assert all(r["task_name"] in calvin_mod.CALVIN_PLAY_TASKS for r in rows)
    # a policy trained on it has seen CALVIN's training directives and nothing of the play table's lists, and
    # evaluating it on CALVIN's validation directives (the test set) is held out
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from limt_lerobot.data.instructions import check_unseen, dataset_instructions

    bank = dataset_instructions(LeRobotDatasetMetadata("local/play_calvin", root=out))
    assert bank and set(bank) <= set(calvin_mod.CALVIN_PLAY_TASKS)
    for task, texts in bank.items():
        assert set(texts) <= set(calvin_language.CALVIN_TRAIN[task]), task
    test = {t: calvin_instructions_of(t, "test") for t in calvin_mod.CALVIN_TASKS if t != "multi"}
    assert check_unseen(test, calvin_language.CALVIN_TRAIN, "CALVIN test", allow_seen=False) == []


def test_limt_eval_lerobot_eval_and_train_online_run_in_calvin_d(tiny_ckpt, tmp_path):
    from lerobot.configs.default import EvalConfig
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.scripts.lerobot_eval import eval_main

    from dataset_tools.record_play import record_play
    from limt_lerobot import cli
    from limt_lerobot.data import read_limt_meta
    from limt_lerobot.factory import load_policy_config

    out = tmp_path / "eval"
    assert (
        cli.main(
            [
                "eval",
                f"--policy.path={tiny_ckpt}",
                "--env.type=calvin",
                "--tasks=[open_drawer,turn_on_led]",
                "--episodes_per_task=1",
                "--steps=4",
                "--task_switching=[turn_on_led,open_drawer]",
                "--switch_steps=2",
                "--torch_threads=1",
                "--progress=false",
                f"--output_dir={out}",
            ]
        )
        == 0
    )
    doc = json.loads((out / "eval.json").read_text())
    assert set(doc["eval"]["per_task"]) == {"open_drawer", "turn_on_led"}
    switching = doc["task_switching"]
    assert (out / "task_switching.png").is_file() and set(switching["segment_success"]) == {
        "0:turn_on_led",
        "1:open_drawer",
    }
    # each segment gets the val instruction of its task: the first development one, never CALVIN's test directive
    assert [g["instruction"] for g in switching["episodes"][0]] == [
        calvin_instructions_of("turn_on_led", "val")[0],
        calvin_instructions_of("open_drawer", "val")[0],
    ]

    env = EnvConfig.get_choice_class("calvin")(task="turn_on_led", episode_length=3)
    cfg = EvalPipelineConfig(
        env=env,
        eval=EvalConfig(n_episodes=1, batch_size=1, use_async_envs=False),
        policy=load_policy_config(tiny_ckpt),
        output_dir=tmp_path / "lerobot_eval",
    )
    eval_main(cfg)
    info = json.loads((tmp_path / "lerobot_eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1

    data = tmp_path / "calvin_play"
    record_play(data, episodes=2, seed=1, sequence_length=80, progress=False, env="calvin")
    online = tmp_path / "online"
    assert (
        cli.main(
            [
                "train-online",
                f"--policy.path={tiny_ckpt}",
                "--env.type=calvin",
                f"--dataset.root={data}",
                "--tasks=[open_drawer,turn_on_led]",
                "--n_rollout=2",
                "--episode_steps=4",
                "--epochs=1",
                "--steps_per_epoch=1",
                "--batch_size=2",
                "--eval_episodes=1",
                "--envs_per_task=1",
                "--eval_steps=3",
                "--torch_threads=1",
                "--progress=false",
                f"--output_dir={online}",
            ]
        )
        == 0
    )
    chunk = next((online / "online_buffer").rglob("meta/limt.json"))
    assert read_limt_meta(chunk.parent.parent)["reward_geometry"] == "calvin_d"


def test_a_wrong_assets_path_is_one_message(tmp_path, capsys):
    from limt_lerobot import cli

    rc = cli.main(
        [
            "eval",
            "--env.type=calvin",
            f"--env.data_path={tmp_path / 'nope'}",
            "--tasks=[open_drawer]",
            "--episodes_per_task=1",
            "--steps=1",
            "--progress=false",
            f"--output_dir={tmp_path / 'eval'}",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and str(tmp_path / "nope") in err and "--env.data_path" in err


def test_any_lerobot_policy_trains_on_calvin_d_and_evaluates_there(tmp_path, monkeypatch):
    """CALVIN D serves every LeRobot policy, not only LIMT: ACT (no pretrained backbone, nothing downloaded) trains
    20 steps with lerobot-train on a CALVIN-D recording and lerobot-eval runs it in --env.type=calvin, the task's
    instruction reaching the policy as observation["task"] (the field LeRobot's VLAs read)."""
    import sys
    from pathlib import Path

    from factories import run
    from lerobot.configs.default import EvalConfig
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.scripts.lerobot_eval import eval_main

    from dataset_tools.record_play import record_play
    from limt_lerobot.factory import load_policy_config

    data = tmp_path / "calvin_act"
    record_play(data, episodes=2, seed=4, sequence_length=80, progress=False, env="calvin")
    out = tmp_path / "act"
    act = [
        "--policy.chunk_size=5",
        "--policy.n_action_steps=5",
        "--policy.dim_model=32",
        "--policy.n_heads=2",
    ]
    act += ["--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1"]
    run(
        [
            str(Path(sys.executable).parent / "lerobot-train"),
            "--policy.type=act",
            "--policy.pretrained_backbone_weights=null",
            "--policy.use_vae=false",
            *act,
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            "--dataset.repo_id=local/calvin_act",
            f"--dataset.root={data}",
            "--steps=20",
            "--batch_size=4",
            "--num_workers=0",
            "--save_freq=20",
            "--log_freq=10",
            "--env_eval_freq=0",
            "--wandb.enable=false",
            f"--output_dir={out}",
        ]
    )
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    seen: list = []
    original = ACTPolicy.select_action

    def spy(self, batch, *a, **kw):
        seen.append(batch.get("task"))
        return original(self, batch, *a, **kw)

    monkeypatch.setattr(ACTPolicy, "select_action", spy)
    env = EnvConfig.get_choice_class("calvin")(task="open_drawer", episode_length=4, instruction_split="test")
    cfg = EvalPipelineConfig(
        env=env,
        eval=EvalConfig(n_episodes=1, batch_size=1, use_async_envs=False),
        policy=load_policy_config(ckpt),
        output_dir=tmp_path / "act_eval",
    )
    cfg.policy.pretrained_path = ckpt
    eval_main(cfg)
    info = json.loads((tmp_path / "act_eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert seen and all(t == [calvin_language.val_instruction("open_drawer")] for t in seen), seen[:2]
