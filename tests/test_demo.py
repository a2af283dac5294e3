"""``limt demo``: the whole pipeline (record play, filter, lerobot-train, train-online, evaluation, report) with
the ``tiny`` preset, then reruns that skip what is complete and redo only what a changed setting touches.

Every phase runs for real (PyBullet, LeRobot's trainer, the online loop) at seconds-sized budgets and one
torch thread; about two minutes on one core.
"""

from __future__ import annotations

import json
import re
import time

import pytest

from limt_lerobot.runs import demo
from limt_lerobot.runs.demo import PHASES, POLICIES, DemoError, load_preset, run_demo


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    t0 = time.perf_counter()
    report = run_demo(load_preset("tiny"), out)
    return out, report, time.perf_counter() - t0


def _phase_seconds(out) -> dict:
    state = json.loads((out / demo.STATE_FILE).read_text())
    return {n: state["phases"][n].get("finished") for n in PHASES}


def test_demo_runs_the_pipeline_and_writes_the_report(tiny_run):
    out, report, seconds = tiny_run
    preset = load_preset("tiny")
    text = report.read_text()
    assert report == out / "report.md"
    # the success table: one row per task and the multi-task mean, for the three policies
    assert "| task | random policy | pretrained (offline) | final (after online) |" in text
    for task in preset.task_list:
        assert re.search(rf"^\| {task} \| \d\.\d\d \| \d\.\d\d \| \d\.\d\d \|$", text, re.M), task
    rate = r"\*\*\d\.\d{3}\*\*"
    assert re.search(rf"^\| \*\*multi-task\*\* \| {rate} \| {rate} \| {rate} \|$", text, re.M)
    # a wall time per phase, the plot, the commands
    for name in PHASES:
        assert re.search(rf"^\| {name} \| .* \| \d+(m\d\d)?s \| `", text, re.M), name
    assert (
        out / "success_curves.png"
    ).stat().st_size > 1000 and "![success curves](success_curves.png)" in text
    for cmd in (
        "limt-dataset record-play",
        "limt-dataset filter",
        "lerobot-train --config_path=",
        "limt train-online",
        "limt eval",
    ):
        assert cmd in text, cmd
    # the same evaluation for the three policies and every epoch between (the curve's points): validation
    # instructions, same seed and rollouts
    assert preset.online_eval_episodes == 0 and preset.epochs == 2
    evals = {n: json.loads((out / "eval" / f"{n}.json").read_text()) for n in (*POLICIES, "epoch_1")}
    assert {e["seed"] for e in evals.values()} == {evals["random"]["seed"]}
    for e in evals.values():
        assert e["split"] == "val" and e["episodes_per_task"] == preset.eval_episodes
        assert set(e["per_task"]) == set(preset.task_list)
    assert evals["pretrained"]["path"].endswith("pretrain/checkpoints/last/pretrained_model")  # lerobot-train
    assert evals["final"]["path"].endswith("online/checkpoints/last/pretrained_model")
    assert "/online/checkpoints/" in evals["epoch_1"]["path"] and "last" not in evals["epoch_1"]["path"]
    assert "the policy after that epoch under the evaluation above" in text
    # the phases' own outputs
    step = json.loads((out / "pretrain/checkpoints/last/training_state/training_step.json").read_text())[
        "step"
    ]
    assert step == preset.train_steps
    metrics = json.loads((out / "online" / "metrics.json").read_text())
    assert [h["epoch"] for h in metrics["history"]] == list(range(preset.epochs + 1))
    assert (out / "logs" / "pretrain.log").stat().st_size > 0
    # cpu.json's in-memory dataset: the pretraining loader read one frame per sample
    assert json.loads((out / "pretrain/checkpoints/last/pretrained_model/config.json").read_text())[
        "cache_dataset"
    ]
    assert json.loads((out / "online" / "train_online_config.json").read_text())["policy"][
        "online_frozen"
    ] == ["tokenizer", "world_model"]
    print(f"tiny demo: {seconds:.0f}s")


def test_rerun_skips_every_complete_phase(tiny_run, capsys):
    out, _, _ = tiny_run
    before = _phase_seconds(out)
    t0 = time.perf_counter()
    run_demo(load_preset("tiny"), out)
    assert time.perf_counter() - t0 < 30  # no phase ran again (only the report is rewritten)
    said = capsys.readouterr().out
    for name in PHASES:
        assert f"{name}: complete, skipped" in said, name
    assert _phase_seconds(out) == before


def test_a_lost_output_and_a_changed_setting_redo_only_what_they_touch(tiny_run, capsys):
    out, _, _ = tiny_run
    before = _phase_seconds(out)
    # an evaluation file lost (as after a kill): only it is recomputed
    (out / "eval" / "final.json").unlink()
    random_mtime = (out / "eval" / "random.json").stat().st_mtime
    run_demo(load_preset("tiny"), out)
    assert (out / "eval" / "final.json").is_file()
    assert (out / "eval" / "random.json").stat().st_mtime == random_mtime
    # more evaluation rollouts: the evaluation is redone, the phases before it are not
    capsys.readouterr()
    report = run_demo(load_preset("tiny", {"eval_episodes": 2}), out)
    said = capsys.readouterr().out
    for name in ("record", "filter", "pretrain", "online"):
        assert f"{name}: complete, skipped" in said, name
    assert "evaluate: settings changed" in said
    after = _phase_seconds(out)
    assert {n: after[n] for n in PHASES[:-1]} == {n: before[n] for n in PHASES[:-1]}  # all but evaluate
    assert json.loads((out / "eval" / "random.json").read_text())["episodes_per_task"] == 2
    assert "2 rollouts per task" in report.read_text()


def test_presets_load_validate_and_override():
    default = load_preset("default")
    assert default.name == "default" and default.train_config == "configs/cpu.json"
    assert default.tokenizer_steps + default.world_model_steps + default.filtered_steps < default.train_steps
    assert default.eval_episodes == 20 and default.eval_steps == 50  # the paper's evaluation protocol
    assert load_preset("tiny", {"epochs": 2}).epochs == 2
    with pytest.raises(DemoError, match="known presets"):
        load_preset("no_such_preset")
    with pytest.raises(DemoError, match="unknown preset keys"):
        load_preset("tiny", {"epoch": 2})
    with pytest.raises(DemoError, match="n_rollout must be >= 1"):
        load_preset("tiny", {"n_rollout": 0})


def test_limt_demo_command_and_the_scripted_demo(monkeypatch, tmp_path, capsys):
    from limt_lerobot import cli
    from limt_lerobot.envs import scripted_demo

    seen = []
    monkeypatch.setattr(scripted_demo, "main", lambda argv: seen.append(argv))
    assert cli.main(["scripted-demo", "--out", str(tmp_path), "--trials", "1"]) == 0
    assert seen == [["--out", str(tmp_path), "--trials", "1"]]
    cfg = demo.parse_demo_args(["--preset=tiny", "--seed=3", f"--out={tmp_path}", "--tasks=[open_drawer]"])
    assert cfg.preset() == load_preset("tiny", {"seed": 3, "tasks": ["open_drawer"]}) and cfg.out == tmp_path
    assert cli.main(["demo", "--preset", "no_such_preset", "--out", str(tmp_path)]) == 2
    assert "known presets" in capsys.readouterr().err
