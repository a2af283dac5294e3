"""The CALVIN backend without calvin_env: ``--env.type=calvin`` registers, fails with install instructions
(also through ``limt eval``), names a wrong assets path, and its start-state sampler is feasible. The wrapper
against calvin_env itself: tests/test_calvin_real.py."""

from __future__ import annotations

import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig

import lerobot_policy_limt  # noqa: F401  (registers the env configs)
from limt_lerobot.envs import calvin as calvin_mod
from limt_lerobot.envs.calvin import CALVIN_TASKS, CalvinEnv, CalvinNotInstalledError
from limt_lerobot.tasks.registry import TARGET_TASKS, get_task

INSTALL_PHRASES = (
    "git clone --recursive https://github.com/mees/calvin_env.git",
    "pip install -e tacto",
    "pip install -e .",
    "data/",
    "--env.data_path",
    "--env.type=limt_playtable",
)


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
    with pytest.raises(ValueError, match="unknown CALVIN task.*contact information"):
        cls(task="lift_red_block_table")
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
        cli._main(
            [
                "eval",
                "--env.type=calvin",
                "--episodes_per_task=1",
                "--steps=2",
                "--progress=false",
                f"--output_dir={tmp_path}",
            ]
        )
    _check_install_message(info.value)
    # the command itself prints the instructions and exits 2, without a traceback
    rc = cli.main(
        [
            "eval",
            "--env.type=calvin",
            "--episodes_per_task=1",
            "--steps=2",
            "--progress=false",
            f"--output_dir={tmp_path}",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    for phrase in INSTALL_PHRASES:
        assert phrase in err, phrase


# ------------------------------------------------------------------------------------------------ the wrapper
# The wrapper itself runs against calvin_env in tests/test_calvin_real.py.
def test_start_scene_sampler_is_feasible_for_every_task():
    rng = np.random.default_rng(0)
    for task in CALVIN_TASKS:
        for _ in range(20):
            s = calvin_mod.sample_start_scene(get_task(task), rng)
            assert get_task(task).feasible(s, "calvin_d"), task
            blocks = s[6:24].reshape(3, 6)[:, :2]
            gaps = [np.linalg.norm(blocks[i] - blocks[j]) for i in range(3) for j in range(i + 1, 3)]
            assert min(gaps) >= calvin_mod.MIN_BLOCK_GAP - 1e-9


def test_a_wrong_assets_path_is_named(tmp_path):
    with pytest.raises(calvin_mod.CalvinAssetsError, match="does not exist"):
        calvin_mod.check_data_path(tmp_path / "nowhere")
    (tmp_path / "data" / "franka_panda").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"lacks calvin_table_D, blocks"):
        calvin_mod.check_data_path(tmp_path / "data")


def test_calvin_instructions_are_calvins_and_held_out():
    from limt_lerobot.tasks import calvin_language as C
    from limt_lerobot.tasks.registry import task_of_instruction

    for task in CALVIN_TASKS:
        train, val = C.train_instructions(task), C.val_instruction(task)
        assert train == C.CALVIN_TRAIN[task] and val not in train and len(train) >= 8
        assert all(task_of_instruction(t) == task for t in (*train, val))


def test_record_play_in_calvin_without_calvin_env_says_how_to_install(no_calvin, tmp_path, capsys):
    from dataset_tools import cli

    rc = cli.main(
        [
            "record-play",
            "--env",
            "calvin",
            "--out",
            str(tmp_path / "d"),
            "--episodes",
            "1",
            "--progress=false",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "make calvin" in err
    for phrase in INSTALL_PHRASES:
        assert phrase in err, phrase
    assert not (tmp_path / "d").exists()


def test_make_calvin_names_what_is_missing(tmp_path):
    import subprocess
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "install_calvin.sh"

    def run(src):
        return subprocess.run(["bash", str(script), str(src)], capture_output=True, text=True, timeout=60)

    r = run(tmp_path / "nowhere")
    assert r.returncode == 1 and "does not exist" in r.stderr
    clone = tmp_path / "calvin_env"
    (clone / "calvin_env").mkdir(parents=True)
    (clone / "setup.py").write_text("")
    r = run(clone)
    assert r.returncode == 1 and "not a complete calvin_env checkout" in r.stderr
    assert "conf/config_data_collection.yaml" in r.stderr and "data/calvin_table_D/" in r.stderr
    for rel in ("conf/config_data_collection.yaml", "conf/tasks/new_playtable_tasks.yaml"):
        (clone / rel).parent.mkdir(parents=True, exist_ok=True)
        (clone / rel).write_text("")
    for rel in ("data/calvin_table_D", "data/franka_panda"):
        (clone / rel).mkdir(parents=True)
    r = run(clone)
    assert r.returncode == 1 and "not a git repository" in r.stderr
    r = run(tmp_path / "notes.txt")
    assert r.returncode == 1
