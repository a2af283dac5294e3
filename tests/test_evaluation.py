"""Evaluation: per-task / multi-task success with validation instructions (vectorised), the random baseline,
task switching and its figure, ``limt eval``, ``lerobot-eval`` on a LIMT checkpoint, the success curves.

The scripted controller stands in for a good policy where a success must be seen (turn_on_led takes it
about 12 steps); the tiny LIMT of test_online checks the policy path.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from factories import make_tiny_policy

from limt_lerobot.tasks.registry import get_task, task_of_instruction

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class ScriptedActor:
    """The scripted controller as an Actor: one controller per env, (re)started whenever its instruction's task
    changes (so task switching restarts it too)."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.ctrl, self.task = {}, {}

    def act(self, raw_obs, instructions):
        from limt_lerobot.envs.scripted import ScriptedController

        out = []
        for i, text in enumerate(instructions):
            task = task_of_instruction(text)
            if self.task.get(i) != task:
                self.ctrl[i] = ScriptedController(noise_std=0.0, seed=i)
                self.ctrl[i].reset(task)
                self.task[i] = task
            out.append(self.ctrl[i].act({k: v[i] for k, v in raw_obs.items()}))
        return np.stack(out).astype(np.float32)


@pytest.fixture(scope="module")
def env_cfg():
    from lerobot.envs.configs import EnvConfig

    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    return EnvConfig.get_choice_class("limt_playtable")()


def test_success_detected_within_T_with_validation_instructions(env_cfg):
    from limt_lerobot.evaluation.rollouts import RandomActor, TaskEnvs, evaluate

    with TaskEnvs(env_cfg, ("turn_on_led",), 2, split="val", max_steps=15) as envs:
        assert envs.n_envs == 2
        good = evaluate(ScriptedActor(), envs, episodes_per_task=2, steps=15, seed=3, progress=False)
        rand = evaluate(RandomActor(0), envs, episodes_per_task=2, steps=15, seed=3, progress=False)
        again = evaluate(RandomActor(0), envs, episodes_per_task=2, steps=15, seed=3, progress=False)
    assert good.per_task == {"turn_on_led": 1.0} and good.multi_task == 1.0
    assert 5 <= good.steps_to_success["turn_on_led"] <= 15
    assert good.split == "val" and good.successes == {"turn_on_led": [True, True]}
    assert rand.multi_task <= good.multi_task
    assert rand.successes == again.successes  # fixed seeds: the same start states and actions
    json.dumps(good.as_dict())


def test_policy_and_random_baseline_per_task(env_cfg):
    from limt_lerobot.evaluation.rollouts import PolicyActor, RandomActor, TaskEnvs, evaluate

    policy = make_tiny_policy()
    tasks = ("open_drawer", "turn_on_led")
    seen = []

    class Spy(PolicyActor):
        def act(self, raw_obs, instructions):
            seen.append(list(instructions))
            return super().act(raw_obs, instructions)

    with TaskEnvs(env_cfg, tasks, 2, split="val", max_steps=3) as envs:
        res = evaluate(Spy(policy, envs.env_cfg), envs, episodes_per_task=2, steps=3, seed=0, progress=False)
        base = evaluate(RandomActor(1), envs, episodes_per_task=2, steps=3, seed=0, progress=False)
    for r in (res, base):
        assert set(r.per_task) == set(tasks) and all(0.0 <= v <= 1.0 for v in r.per_task.values())
        assert r.multi_task == pytest.approx(np.mean(list(r.per_task.values())))
        assert all(len(v) == 2 for v in r.successes.values()) and r.episodes_per_task == 2
    # one batched policy call per step for all tasks' envs, each with its task's validation instruction
    assert len(seen) == 3 and seen[0] == [get_task(t).val_instruction for t in tasks for _ in range(2)]


def test_given_instructions_are_cycled_and_scored_per_wording(env_cfg, tmp_path):
    from limt_lerobot.evaluation.instruction_sets import load_instructions
    from limt_lerobot.evaluation.rollouts import TaskEnvs, evaluate

    led = get_task("turn_on_led")
    texts = [
        led.test_instructions[1],
        led.train_instructions[2],
    ]  # the scripted actor reads the task from them
    seen = []

    class Spy(ScriptedActor):
        def act(self, raw_obs, instructions):
            seen.append(list(instructions))
            return super().act(raw_obs, instructions)

    with TaskEnvs(env_cfg, ("turn_on_led",), 2, split="test", max_steps=15) as envs:
        res = evaluate(Spy(), envs, 3, 15, seed=3, progress=False, instructions={"turn_on_led": texts})
        test = evaluate(ScriptedActor(), envs, 4, 15, seed=3, progress=False)
    assert res.split == "given" and all(x == texts for x in seen)  # rollout k of the task gets text k % 2
    assert res.by_instruction == {"turn_on_led": {texts[0]: 1.0, texts[1]: 1.0}}
    assert test.split == "test" and set(test.by_instruction["turn_on_led"]) <= set(
        get_task("turn_on_led").test_instructions
    )
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"open_the_drawer": ["open it"]}))
    with pytest.raises(ValueError, match="unknown task 'open_the_drawer'"):
        load_instructions(bad)
    bad.write_text(json.dumps({"open_drawer": []}))
    with pytest.raises(ValueError, match="non-empty list"):
        load_instructions(bad)


def test_task_switching_writes_strip_and_gif(env_cfg, tmp_path):
    from limt_lerobot.evaluation.switching import task_switching

    res = task_switching(
        ScriptedActor(),
        env_cfg,
        ("turn_on_led", "turn_off_led"),
        steps_per_task=15,
        seed=5,
        out=tmp_path / "switch.png",
    )
    assert res["segment_success"] == {"0:turn_on_led": 1.0, "1:turn_off_led": 1.0}
    seg = res["episodes"][0]
    assert [s["task"] for s in seg] == ["turn_on_led", "turn_off_led"] and all(s["feasible"] for s in seg)
    assert seg[1]["instruction"] == get_task("turn_off_led").val_instruction
    from PIL import Image

    img = Image.open(tmp_path / "switch.png")
    assert img.width >= 5 * 64 and img.height >= 2 * 64
    gif = task_switching(ScriptedActor(), env_cfg, steps_per_task=2, seed=5, out=tmp_path / "switch.gif")
    assert gif["sequence"] == ["turn_on_lightbulb", "move_slider_left", "move_slider_right"]
    frames = Image.open(tmp_path / "switch.gif")
    assert frames.n_frames >= 3  # (PIL merges identical consecutive frames)


def test_limt_eval_command(tiny_ckpt, tmp_path):
    from limt_lerobot import cli

    out = tmp_path / "eval"
    rc = cli.main(
        [
            "eval",
            f"--policy.path={tiny_ckpt}",
            "--env.type=limt_playtable",
            "--tasks=[turn_on_led]",
            "--instructions=test",
            "--episodes_per_task=1",
            "--steps=2",
            "--random_baseline=true",
            "--task_switching=[turn_on_led,turn_off_led]",
            "--switch_steps=2",
            "--torch_threads=1",
            "--progress=false",
            f"--output_dir={out}",
        ]
    )
    assert rc == 0
    doc = json.loads((out / "eval.json").read_text())
    assert doc["policy_type"] == "limt" and set(doc["eval"]["per_task"]) == {"turn_on_led"}
    assert doc["instructions"] == "test" and doc["eval"]["split"] == "test"
    assert set(doc["eval"]["by_instruction"]["turn_on_led"]) <= set(get_task("turn_on_led").test_instructions)
    assert set(doc["random_baseline"]["per_task"]) == {"turn_on_led"}
    assert (out / "task_switching.png").is_file() and doc["task_switching"]["figure"].endswith(
        "task_switching.png"
    )


def test_lerobot_eval_runs_a_limt_checkpoint(tiny_ckpt, tmp_path):
    """``lerobot-eval --policy.path=CKPT --env.type=limt_playtable`` (its eval_main, in process)."""
    from lerobot.configs.default import EvalConfig
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.scripts.lerobot_eval import eval_main

    from limt_lerobot.factory import load_policy_config

    env = EnvConfig.get_choice_class("limt_playtable")(task="turn_on_led", episode_length=3)
    cfg = EvalPipelineConfig(
        env=env,
        eval=EvalConfig(n_episodes=1, batch_size=1, use_async_envs=False),
        policy=load_policy_config(tiny_ckpt),
        output_dir=tmp_path / "lerobot_eval",
    )
    eval_main(cfg)
    info = json.loads((tmp_path / "lerobot_eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and "pc_success" in info["overall"]


def test_success_curves_and_tsne(tmp_path):
    from limt_lerobot.evaluation.viz import plot_instruction_tsne, plot_success_curves

    hist = [
        {
            "epoch": e,
            "eval": {"per_task": {"open_drawer": e / 4, "turn_on_led": e / 8}, "multi_task": 3 * e / 16},
        }
        for e in range(4)
    ]
    png = plot_success_curves(hist, tmp_path / "curves.png", baseline={"per_task": {}, "multi_task": 0.05})
    assert png.stat().st_size > 1000
    rng = np.random.default_rng(0)
    emb = np.concatenate([rng.normal(0, 1, (6, 8)) + 5, rng.normal(0, 1, (6, 8)) - 5])
    labels = ["open_drawer"] * 6 + ["turn_on_led"] * 6
    assert plot_instruction_tsne(
        emb, labels, tmp_path / "tsne.png", markers=[i % 6 == 0 for i in range(12)]
    ).is_file()


def test_limt_command_dispatch(capsys):
    from limt_lerobot import cli

    assert cli.main(["--help"]) == 0 and "train-online" in capsys.readouterr().out
    assert cli.main(["no-such-command"]) == 2
    capsys.readouterr()
    for command, fields in (
        ("demo", ("--config_path", "--budget.epochs", "--record.episodes")),
        ("scripted-demo", ("--trials",)),
        ("experiment", ("--config_path", "--results_only", "--only_methods", "--methods")),
    ):
        with pytest.raises(SystemExit) as exc:  # draccus: --help lists every field
            cli.main([command, "--help"])
        said = capsys.readouterr().out
        assert exc.value.code == 0 and all(f in said for f in fields), (command, said[-2000:])
