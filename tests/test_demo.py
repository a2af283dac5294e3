"""``limt demo``: the whole pipeline (record play, filter, lerobot-train, train-online, evaluation, report) as a
one-method, one-seed experiment with the ``tiny`` preset, then reruns that skip what is complete and redo only
what a lost file or a changed setting touches.

Every phase runs for real (PyBullet, LeRobot's trainer, the online loop) at seconds-sized budgets and one
torch thread.
"""

from __future__ import annotations

import json
import re
import time

import pytest

from limt_lerobot.runs.demo import DemoError, demo_args, preset_path, run_demo


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    t0 = time.perf_counter()
    report = run_demo("tiny", out)
    return out, report, time.perf_counter() - t0


def _stamps(out) -> dict:
    return {p: p.stat().st_mtime_ns for p in out.glob("**/*") if p.is_file() and "results" not in p.parts}


def test_demo_runs_the_pipeline_and_writes_the_experiments_report(tiny_run):
    out, report, seconds = tiny_run
    text = report.read_text()
    assert report == out / "results.md" and "1 of 1 runs finished" in text
    # the paper's table for the one method, beside the random policy measured the same way
    for name in ("random policy", "LIMT"):
        assert re.search(rf"^\| {name} \| .*±.* \| 1 \|$", text, re.M), name
    # success after every epoch, epoch 0 being the pretrained checkpoint
    assert "| method | epoch 0 | epoch 1 | epoch 2 |" in text
    assert re.search(r"^\| LIMT \| [\d.]+ ± 0\.0 \| [\d.]+ ± 0\.0 \| [\d.]+ ± 0\.0 \|$", text, re.M)
    assert (out / "success_by_task.png").stat().st_size > 1000 and "](success_by_task.png)" in text
    # the data it recorded, with the commands a user would type
    assert re.search(r"offline data: `.*data/play` \(\d+ episodes, \d+ frames\)", text)
    state = json.loads((out / "data_state.json").read_text())
    commands = [c for ph in state["phases"].values() for c in ph.get("commands", [])]
    assert any(c.startswith("limt-dataset record-play --out=") for c in commands)
    assert any(c.startswith("limt-dataset filter --src=") for c in commands)
    # the run: LeRobot's pretraining checkpoint, the online phase with the preset's online-only settings
    result = json.loads((out / "results" / "LIMT" / "seed0.json").read_text())
    assert (
        result["epochs"] == 2 and result["pretrain"]["kind"] == "lerobot-train" and result["data_fingerprint"]
    )
    assert [h["epoch"] for h in result["history"]] == [0, 1, 2] and result["final"]["split"] == "val"
    run = out / "runs" / "LIMT" / "seed0"
    step = json.loads(
        (run / "pretrain/train/checkpoints/last/training_state/training_step.json").read_text()
    )["step"]
    assert step == 8
    pretrained = json.loads(
        (run / "pretrain/train/checkpoints/last/pretrained_model/config.json").read_text()
    )
    assert pretrained["cache_dataset"]
    online = json.loads((run / "online/train_online_config.json").read_text())["policy"]
    assert online["online_frozen"] == ["tokenizer", "world_model"]
    assert online["actor_critic"]["learning_rate"] == 3e-4  # online_overrides: the online phase only
    print(f"tiny demo: {seconds:.0f}s")


def test_rerun_skips_every_complete_phase(tiny_run):
    out, _, _ = tiny_run
    before = _stamps(out)
    t0 = time.perf_counter()
    run_demo("tiny", out)
    assert time.perf_counter() - t0 < 30
    assert {p: s for p, s in _stamps(out).items() if p in before and "runs" in p.parts} == {
        p: s for p, s in before.items() if "runs" in p.parts
    }


def test_a_lost_result_and_changed_settings(tiny_run):
    from limt_lerobot.runs.experiment import report
    from limt_lerobot.runs.experiment.resolve import load_experiment

    out, _, _ = tiny_run
    result = out / "results" / "LIMT" / "seed0.json"
    online = out / "runs" / "LIMT" / "seed0" / "online" / "metrics.json"
    kept = online.stat().st_mtime_ns
    result.unlink()  # as after a kill between the online phase and its record: only the record is redone
    run_demo("tiny", out)
    assert result.is_file() and online.stat().st_mtime_ns == kept
    # another budget on finished runs is refused; other recording settings make the runs stale
    with pytest.raises(ValueError, match="finished under the budget"):
        run_demo("tiny", out, ["--budget.eval_episodes=2"])
    exp = load_experiment(preset_path("tiny"), out, ["--record.episodes=9"])
    assert report.finished(exp, exp.methods[0], 0) is None
    same = load_experiment(preset_path("tiny"), out)
    assert report.finished(same, same.methods[0], 0) is not None


def test_presets_are_experiment_files():
    from limt_lerobot.runs.experiment.resolve import load_experiment

    default = load_experiment(preset_path("default"))
    assert [m.name for m in default.methods] == ["LIMT"] and default.seeds == [0]
    assert default.record.episodes == 200 and default.budget["eval_episodes"] == 20  # the paper's protocol
    assert default.budget["eval_steps"] == 50 and default.offline.name == "play"
    calvin = load_experiment(preset_path("calvin"))
    assert calvin.env["type"] == "calvin" and calvin.method("LIMT").pretrain["steps"] == 1845
    assert calvin.method("LIMT").online_overrides == {
        "online_frozen": ["tokenizer", "world_model"],
        "actor_critic": {"learning_rate": 1e-4},
    }
    with pytest.raises(DemoError, match="known presets: calvin, default, tiny"):
        preset_path("no_such_preset")
    path, out, rest = demo_args(["--preset", "tiny", "--out=o", "--seeds=[3]"])
    assert path.name == "demo_tiny.json" and out.name == "o" and rest == ["--seeds=[3]"]


def test_limt_demo_command_and_the_scripted_demo(monkeypatch, tmp_path, capsys):
    from limt_lerobot import cli
    from limt_lerobot.envs import scripted_demo

    seen = []
    monkeypatch.setattr(scripted_demo, "main", lambda argv: seen.append(argv))
    assert cli.main(["scripted-demo", "--out", str(tmp_path), "--trials", "1"]) == 0
    assert seen == [["--out", str(tmp_path), "--trials", "1"]]
    assert cli.main(["demo", "--preset", "no_such_preset", "--out", str(tmp_path)]) == 2
    assert "known presets" in capsys.readouterr().err
