"""``limt experiment``: 2 methods x 2 seeds end to end (LIMT pretrained with lerobot-train, MT-SAC:raw from scratch),
killed after its first finished run and resumed; finished runs are skipped; the results table and figures.

Tiny sizes: a dataset of 4 random rollouts of 6 steps, one epoch of 1 update per run, evaluation rollouts of 3 steps.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import tiny_limt_fields

from limt_lerobot.tasks.registry import get_task

TASKS = ["open_drawer", "turn_on_led"]
TINY_LIMT = tiny_limt_fields(
    tokenizer_attn_resolutions=[], tokenizer_steps=1, world_model_steps=1
)  # JSON-able
TINY_SAC = dict(conv_channels=[4, 4, 4, 8], hidden_layers=1, hidden_dim=16, instruction_encoder="task_id")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """4 random rollouts of the two tasks as a LeRobot dataset in the data contract (offline = filtered here)."""
    from factories import as_episodes, random_rollouts

    from limt_lerobot.online.buffer import OnlineBuffer

    buf = OnlineBuffer(tmp_path_factory.mktemp("exp_data") / "buf", n_max=100)
    return buf.append(as_episodes(random_rollouts())).root


def write_config(path: Path, data: Path, methods=None, **top) -> Path:
    cfg = {
        "name": "tiny",
        "output_dir": "out",
        "seeds": [0, 1],
        "tasks": TASKS,
        "data": {"offline": str(data), "filtered": str(data)},
        "env": {"type": "limt_playtable"},
        "budget": {
            "epochs": 1,
            "n_rollout": 2,
            "episode_steps": 4,
            "steps_per_epoch": 1,
            "batch_size": 4,
            "eval_episodes": 1,
            "eval_steps": 3,
            "envs_per_task": 1,
        },
        "run": {"torch_threads": 1, "progress": False},
        "figures": {"tsne": True, "imagined": "LIMT"},
        "methods": methods
        or [
            {"name": "LIMT", "type": "limt", "policy": TINY_LIMT, "pretrain": {"steps": 2, "batch_size": 2}},
            {"name": "MT-SAC:raw", "type": "mtsac", "policy": TINY_SAC},
        ],
        **top,
    }
    path.write_text(json.dumps(cfg, indent=1))
    return path


def _stamp(path: Path) -> tuple[int, bytes]:
    return path.stat().st_mtime_ns, path.read_bytes()


@pytest.fixture(scope="module")
def finished(tmp_path_factory, data_root):
    """The experiment started in a subprocess, SIGKILLed once its first run is done, then resumed in-process."""
    from limt_lerobot import cli

    root = tmp_path_factory.mktemp("experiment")
    cfg = write_config(root / "tiny.json", data_root, tier="b", eval_sets=["dev", "test"])
    out = root / "out"
    first = out / "results" / "LIMT" / "seed0.json"
    t0 = time.perf_counter()
    env = {**os.environ, "TQDM_DISABLE": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "limt_lerobot.cli", "experiment", f"--config_path={cfg}"],
        cwd=root,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        while not first.is_file():
            if proc.poll() is not None:
                raise AssertionError(
                    "limt experiment exited before its first run finished:\n"
                    + proc.stdout.read().decode(errors="replace")[-4000:]
                )
            if time.perf_counter() - t0 > 240:
                raise AssertionError("the first run did not finish within 240 s")
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed_first = _stamp(first)
    others_at_kill = sorted(p.relative_to(out).as_posix() for p in out.glob("results/*/seed*.json"))
    assert cli.main(["experiment", f"--config_path={cfg}"]) == 0
    return cfg, out, killed_first, others_at_kill, time.perf_counter() - t0


def test_experiment_end_to_end_with_kill_and_resume(finished):
    cfg, out, killed_first, others_at_kill, seconds = finished
    assert others_at_kill == ["results/LIMT/seed0.json"]  # killed right after the first run
    done = sorted(p.relative_to(out).as_posix() for p in out.glob("results/*/seed*.json"))
    assert done == [
        "results/LIMT/seed0.json",
        "results/LIMT/seed1.json",
        "results/MT-SAC_raw/seed0.json",
        "results/MT-SAC_raw/seed1.json",
    ]
    assert _stamp(out / "results" / "LIMT" / "seed0.json") == killed_first  # not redone after the kill

    for name in ("LIMT", "MT-SAC_raw"):
        for seed in (0, 1):
            d = json.loads((out / "results" / name / f"seed{seed}.json").read_text())
            assert d["seed"] == seed and d["epochs"] == 1 and d["updates"] == 1 and d["env_steps"] == 2 * 4
            assert set(d["final"]["per_task"]) == set(TASKS) and d["final"]["split"] == "val"
            assert [h["epoch"] for h in d["history"]] == [0, 1]
            assert d["tier"] == "b" and len(d["fingerprint"]) > 8
            # the final checkpoint on each instruction set, each report naming its set
            assert set(d["final_by_set"]) == {"val", "dev", "test"}
            for split, ev in d["final_by_set"].items():
                assert ev["split"] == split and set(ev["per_task"]) == set(TASKS)
                texts = {x for t in TASKS for x in ev["by_instruction"][t]}
                assert texts <= {x for t in TASKS for x in get_task(t).instructions_of(split)}
            assert [c["env_steps"] for c in d["curve"]] == [0, 8]
            assert (Path(d["checkpoint"]) / "model.safetensors").is_file()
    limt = json.loads((out / "results" / "LIMT" / "seed0.json").read_text())
    assert limt["pretrain"]["kind"] == "lerobot-train" and limt["pretrain"]["updates"] == 2
    assert limt["random_baseline"] is not None  # the first method's runs also evaluate a random policy
    sac = json.loads((out / "results" / "MT-SAC_raw" / "seed0.json").read_text())
    assert sac["pretrain"]["kind"] == "fresh"
    # the pretraining is LeRobot's: its checkpoint layout, its step count
    pre = out / "runs" / "LIMT" / "seed0" / "pretrain" / "train" / "checkpoints" / "last" / "pretrained_model"
    assert {"config.json", "model.safetensors", "train_config.json"} <= {p.name for p in pre.iterdir()}

    # results: the paper's table (methods x tasks + multi-task, mean +- std over the seeds) and the budget
    md = (out / "results.md").read_text()
    assert "| method | open drawer | LED on | **multi-task** | seeds |" in md
    for name in ("LIMT", "MT-SAC:raw", "random policy"):
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} |") and "±" in line)
        assert row.rstrip().endswith("| 2 |"), row
    assert "**8 env steps and 1 update per run**" in md
    assert "by instruction set" in md and "| method | dev | test | val |" in md
    doc = json.loads((out / "results.json").read_text())
    row = doc["table"]["LIMT"]
    finals = [json.loads((out / "results" / "LIMT" / f"seed{s}.json").read_text())["final"] for s in (0, 1)]
    assert row["multi_task"]["mean"] == pytest.approx(np.mean([f["multi_task"] for f in finals]))
    assert row["multi_task"]["std"] == pytest.approx(np.std([f["multi_task"] for f in finals], ddof=1))
    assert doc["curves"]["MT-SAC:raw"]["epochs"] == [0, 1]
    for fig in (
        "success_by_task.png",
        "tsne_instructions.png",
        "imagined_trajectories.png",
        "imagined_open_loop.png",
    ):
        assert (out / fig).stat().st_size > 5000, fig
        assert f"]({fig})" in md
    print(f"2 methods x 2 seeds, killed and resumed: {seconds:.0f}s")
    assert seconds < 180


def test_finished_runs_are_skipped(finished):
    from limt_lerobot import cli

    cfg, out, *_ = finished
    stamps = {p: _stamp(p) for p in out.glob("runs/**/*") if p.is_file()}
    t0 = time.perf_counter()
    assert cli.main(["experiment", f"--config_path={cfg}"]) == 0
    assert time.perf_counter() - t0 < 60
    assert {p: _stamp(p) for p in stamps} == stamps  # nothing under runs/ was touched: no run was redone
    assert "4 of 4 runs finished" in (out / "results.md").read_text()


def test_results_regenerate_from_the_result_files_alone(finished, tmp_path):
    """A fresh clone holds only the committed results folder: nothing is rerun, the table is the same."""
    import shutil

    from limt_lerobot import cli

    cfg, out, *_ = finished
    raw = json.loads(Path(cfg).read_text())
    shutil.copytree(out / "results", tmp_path / "committed")
    raw.update(output_dir=str(tmp_path / "clone_out"), results_dir=str(tmp_path / "committed"))
    raw["figures"] = {"tsne": False, "imagined": None}
    clone = tmp_path / "clone.json"
    clone.write_text(json.dumps(raw))
    assert cli.main(["experiment", f"--config_path={clone}"]) == 0
    assert not (tmp_path / "clone_out" / "runs").exists()
    table = lambda p: json.loads((p / "results.json").read_text())["table"]  # noqa: E731
    assert table(tmp_path / "clone_out") == table(out)
    # the committed folder gets its own results.md: the same tables, figure links that reach into output_dir
    md = (tmp_path / "clone_out" / "results.md").read_text()
    copy = (tmp_path / "committed" / "results.md").read_text()
    assert copy.split("## Figures")[0] == md.split("## Figures")[0]
    assert "| LIMT > MT-SAC:raw | 2 |" in md and "The paper's table beside ours" in md
    links = re.findall(r"!\[\w+\]\(([^)]+)\)", copy)
    assert links and all((tmp_path / "committed" / link).is_file() for link in links), links
    # and says where they are and how a clone draws them, which the output_dir's own copy needs not say
    assert f"`{tmp_path / 'clone_out'}/`, which is not committed" in copy and "--results_only=true" in copy
    assert "not committed" not in md

    # the main table on the test instructions: the final checkpoint's test evaluation, as each run recorded it
    raw.update(output_dir=str(tmp_path / "test_out"), table_set="test")
    clone.write_text(json.dumps(raw))
    assert cli.main(["experiment", f"--config_path={clone}"]) == 0
    got = table(tmp_path / "test_out")["LIMT"]["multi_task"]
    runs = [json.loads(p.read_text()) for p in sorted((tmp_path / "committed" / "LIMT").glob("seed*.json"))]
    want = [r["final_by_set"]["test"]["multi_task"] for r in runs]
    # each result names the commit of the code that made it (this checkout is a git clone)
    assert all(re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", r["code"]) for r in runs), [
        r.get("code") for r in runs
    ]
    # and the environment it ran in: package versions as installed here, the CPU torch's kernels were chosen for
    import torch

    for r in runs:
        env = r["environment"]
        assert env["packages"]["torch"] == torch.__version__.split("+")[0] and env["packages"]["lerobot"]
        assert env["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability() and env["cpu"]
        assert env["machine"]["arch"] and env["machine"]["os"]
    runs_table = (tmp_path / "test_out" / "results.md").read_text().split("## Runs")[1]
    torch_cell = f"torch {torch.__version__.split('+')[0]}, {torch.backends.cpu.get_cpu_capability()}"
    assert f"| {runs[0]['code'][:7]}" in runs_table and torch_cell in runs_table, runs_table
    assert got["n"] == len(runs) and got["mean"] == pytest.approx(float(np.mean(want)))
    assert (
        "the final checkpoint with the `test` instructions"
        in (tmp_path / "test_out" / "results.md").read_text()
    )


def test_code_version_is_the_commit_and_marks_changed_code(tmp_path):
    from limt_lerobot.runs.phases import code_version

    assert code_version(tmp_path) is None  # not a git checkout
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    for rel in ("limt_lerobot/a.py", "results/r.json"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("0\n")
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-qm", "first"], check=True)
    head = subprocess.run(
        [*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert code_version(tmp_path) == head
    (tmp_path / "results" / "r.json").write_text("1\n")  # a result or a doc is not the code
    (tmp_path / "notes.txt").write_text("untracked\n")
    assert code_version(tmp_path) == head
    (tmp_path / "limt_lerobot" / "a.py").write_text("1\n")
    assert code_version(tmp_path) == head + "+dirty"


def test_a_run_refuses_a_policy_plugin_from_another_checkout(tmp_path):
    """A second checkout on PYTHONPATH gets its own limt_lerobot but, through the editable install, the first
    checkout's lerobot_policy_limt: the recorded commit would describe neither. The run refuses, naming both."""
    from limt_lerobot.runs.phases import REPO_ROOT, check_one_checkout

    check_one_checkout()  # this checkout, as the tests import it: one checkout
    check_one_checkout(REPO_ROOT, REPO_ROOT / "policies" / "lerobot_policy_limt" / "__init__.py")
    other = tmp_path / "other_clone"
    (other / ".git").mkdir(parents=True)
    with pytest.raises(RuntimeError, match="mix two checkouts") as err:
        check_one_checkout(other, REPO_ROOT / "policies" / "lerobot_policy_limt" / "__init__.py")
    assert str(other / "policies") in str(err.value) and "PYTHONPATH" in str(err.value)
    check_one_checkout(
        tmp_path / "installed", "/site-packages/lerobot_policy_limt/__init__.py"
    )  # no checkout


def test_constraints_pin_the_packages_a_result_records():
    """constraints.txt (what make setup installs under) pins every package a result's ``environment`` names, at the
    version installed here: a run on this .venv is a run on the pinned environment."""
    import importlib.metadata as md

    from limt_lerobot.runs.phases import ENVIRONMENT_PACKAGES, REPO_ROOT, environment

    def norm(name):
        return name.lower().replace("_", "-")

    pins = {}
    for line in (REPO_ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, sep, version = line.partition("==")
            assert sep and version, f"constraints.txt: {line!r} is not NAME==VERSION"
            pins[norm(name)] = version.strip()
    assert {norm(n) for n in ENVIRONMENT_PACKAGES} <= set(pins), sorted(
        set(map(norm, ENVIRONMENT_PACKAGES)) - set(pins)
    )
    differ = {
        n: (md.version(n), pins[norm(n)]) for n in ENVIRONMENT_PACKAGES if md.version(n) != pins[norm(n)]
    }
    assert not differ, (
        f"installed and pinned versions differ (an upgrade or LIMT_UNPINNED=1: refresh constraints.txt): {differ}"
    )
    assert environment()["packages"] == {n: pins[norm(n)] for n in ENVIRONMENT_PACKAGES}


def test_the_imagined_figure_takes_the_first_seed_whose_checkpoint_is_here(finished, tmp_path):
    """Checkpoints live in outputs/ and results/ outlives them: with seed 0's checkpoint gone the figure comes from
    seed 1; with none left it is skipped and the tables are still written."""
    import shutil

    from limt_lerobot import cli

    cfg, out, *_ = finished
    raw = json.loads(Path(cfg).read_text())
    shutil.copytree(out / "results", tmp_path / "committed")
    shutil.copytree(
        out / "runs" / "LIMT" / "seed1", tmp_path / "out" / "runs" / "LIMT" / "seed1", symlinks=True
    )
    raw.update(output_dir=str(tmp_path / "out"), results_dir=str(tmp_path / "committed"))
    raw["figures"] = {"tsne": False, "imagined": "LIMT"}
    clone = tmp_path / "clone.json"
    clone.write_text(json.dumps(raw))
    assert cli.main(["experiment", f"--config_path={clone}"]) == 0
    assert (tmp_path / "out" / "imagined_trajectories.png").stat().st_size > 5000
    assert "](imagined_trajectories.png)" in (tmp_path / "out" / "results.md").read_text()

    shutil.rmtree(tmp_path / "out")
    assert cli.main(["experiment", f"--config_path={clone}"]) == 0
    assert not (tmp_path / "out" / "imagined_trajectories.png").exists()
    assert "imagined_trajectories.png" not in (tmp_path / "out" / "results.md").read_text()


def test_a_changed_budget_is_refused(finished, tmp_path):
    from limt_lerobot.runs.experiment.command import run_experiment

    cfg, out, *_ = finished
    raw = json.loads(Path(cfg).read_text())
    raw["budget"]["steps_per_epoch"] = 2
    raw["output_dir"] = str(out)
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="finished under the budget"):
        run_experiment(changed)


def test_a_selection_runs_only_the_named_methods_and_seeds(tmp_path, data_root):
    """``--methods`` / ``--seeds`` run a part of an experiment (one sitting's worth); the rest is left unrun. The part
    run here is MBRL-ST with ``cache_dataset`` end to end (lerobot-train from memory, then the online phase)."""
    from limt_lerobot import cli
    from limt_lerobot.runs.experiment.command import run_experiment

    methods = [
        {"name": "LIMT", "type": "limt", "policy": TINY_LIMT, "pretrain": {"steps": 2, "batch_size": 2}},
        {
            "name": "MBRL-ST",
            "type": "mbrl_st",
            "policy": {**TINY_LIMT, "cache_dataset": True},
            "pretrain": {"steps": 2, "batch_size": 4},
        },
        {"name": "MT-SAC:raw", "type": "mtsac", "policy": TINY_SAC},
    ]
    cfg = write_config(tmp_path / "sel.json", data_root, methods=methods)
    assert cli.main(["experiment", f"--config_path={cfg}", "--only_methods=MBRL-ST", "--only_seeds=1"]) == 0
    made = sorted(
        p.relative_to(tmp_path / "out").as_posix() for p in tmp_path.glob("out/results/*/seed*.json")
    )
    assert made == ["results/MBRL-ST/seed1.json"]
    assert sorted(p.name for p in (tmp_path / "out" / "runs").iterdir()) == ["MBRL-ST"]
    ckpt = tmp_path / "out" / "runs" / "MBRL-ST" / "seed1" / "pretrain" / "train" / "checkpoints" / "last"
    assert json.loads((ckpt / "pretrained_model" / "config.json").read_text())["cache_dataset"] is True
    result = json.loads((tmp_path / "out" / "results" / "MBRL-ST" / "seed1.json").read_text())
    assert result["updates"] == 1 and set(result["final"]["per_task"]) == set(TASKS)
    with pytest.raises(
        KeyError, match=r"not methods of 'tiny'; its methods: \['LIMT', 'MBRL-ST', 'MT-SAC:raw'\]"
    ):
        run_experiment(cfg, methods=["MT-SAC"])
    with pytest.raises(KeyError, match=r"\[7\] are not seeds"):
        run_experiment(cfg, seeds=[7])
    assert cli.main(["experiment", f"--config_path={cfg}", "--only_seeds=one"]) == 2


def test_experiment_logs_each_run_to_wandb(tmp_path, data_root, monkeypatch):
    """``limt experiment --wandb.enable=true``: each method x seed is one W&B run in its online folder, named
    EXPERIMENT/METHOD/seedK, with the online phase's figures and the final checkpoint's success on every
    instruction set (offline mode: the keys are in the run's records)."""
    from test_online import _wandb_logged

    from limt_lerobot import cli

    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = write_config(
        tmp_path / "w.json", data_root, methods=[{"name": "MT-SAC:raw", "type": "mtsac", "policy": TINY_SAC}]
    )
    args = [
        "experiment",
        f"--config_path={cfg}",
        "--only_seeds=0",
        "--wandb.enable=true",
        "--wandb.mode=offline",
    ]
    assert cli.main(args) == 0
    online = tmp_path / "out" / "runs" / "MT-SAC_raw" / "seed0" / "online"
    runs = sorted((online / "wandb").glob("offline-run-*"))
    run_id = (online / "wandb_run_id").read_text().strip()
    assert runs and all(r.name.endswith(run_id) for r in runs)
    logged = {}
    for r in runs:
        logged.update(_wandb_logged(r))
    assert "train/loss" in logged and "p_online" in logged and "env_steps" in logged
    sets = json.loads((tmp_path / "out" / "results" / "MT-SAC_raw" / "seed0.json").read_text())[
        "final_by_set"
    ]
    assert sets and {f"final/{s}/multi_task" for s in sets} <= set(logged)
    assert {f"final/{s}/{t}" for s in sets for t in TASKS} <= set(logged)


def test_config_errors_say_what_is_wrong(tmp_path, data_root):
    from limt_lerobot.runs.experiment.command import run_experiment
    from limt_lerobot.runs.experiment.resolve import load_experiment

    with pytest.raises(KeyError, match="not valid for MethodConfig"):
        load_experiment(write_config(tmp_path / "a.json", data_root, methods=[{"name": "X", "typo": 1}]))
    with pytest.raises(ValueError, match="table_set 'test' must be one of eval_sets"):
        load_experiment(write_config(tmp_path / "t.json", data_root, eval_sets=["dev"], table_set="test"))
    with pytest.raises(KeyError, match="base 'nope'"):
        load_experiment(write_config(tmp_path / "b.json", data_root, methods=[{"name": "X", "base": "nope"}]))
    with pytest.raises(KeyError, match="tokenizer_from"):
        load_experiment(
            write_config(
                tmp_path / "c.json",
                data_root,
                methods=[{"name": "S", "type": "mtsac", "tokenizer_from": "LIMT"}],
            )
        )
    with pytest.raises(KeyError, match="paper_rows.*name no method"):
        load_experiment(write_config(tmp_path / "p.json", data_root, paper_rows={"LIMT": "LIMT:paper"}))
    with pytest.raises(KeyError, match="not rows of the paper's table"):
        load_experiment(write_config(tmp_path / "q.json", data_root, paper_rows={"LIMT:x": "LIMT"}))
    missing = write_config(tmp_path / "d.json", tmp_path / "no_such_dataset")
    with pytest.raises(FileNotFoundError, match="limt-dataset record-play"):
        run_experiment(missing)
    # inheritance: LIMT:nlac is LIMT with the actor-critic on task ids
    exp = load_experiment(
        write_config(
            tmp_path / "e.json",
            data_root,
            methods=[
                {
                    "name": "LIMT",
                    "type": "limt",
                    "policy": {**TINY_LIMT, "instruction_encoder": "minilm"},
                    "pretrain": {"steps": 2},
                },
                {"name": "LIMT:nlac", "base": "LIMT", "overrides": {"actor_critic_instruction": "task_id"}},
                {"name": "MBRL-ST", "base": "LIMT", "type": "mbrl_st"},
                {"name": "A", "base": "LIMT", "overrides": {"language": {"snap": False}, "horizon": 3}},
                {"name": "B", "base": "A", "overrides": {"language": {"paraphrase_noise": 0.5}}},
            ],
        )
    )
    # a method's overrides go on its base's key by key, parts included: B keeps A's language.snap and horizon
    b = exp.method("B").policy
    assert b["language"]["snap"] is False and b["language"]["paraphrase_noise"] == 0.5 and b["horizon"] == 3
    nlac, st = exp.method("LIMT:nlac"), exp.method("MBRL-ST")
    assert nlac.type == "limt" and nlac.policy["language"]["actor_critic_encoder"] == "task_id"
    assert nlac.policy["language"]["encoder"] == "minilm" and nlac.pretrain == {
        "steps": 2,
        "dataset": "offline",
    }
    assert st.type == "mbrl_st" and st.policy["actor_critic"]["hidden_dim"] == TINY_LIMT["ac_width"]


def test_shipped_experiment_configs_load():
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.starts import policy_config

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    for name in ("cpu.json", "paper.json"):
        exp = load_experiment(root / name)
        assert {m.name for m in exp.methods} >= {
            "LIMT",
            "LIMT:nl",
            "LIMT:nlac",
            "MBRL-ST",
            "MT-SAC:raw",
            "MT-SAC:token",
            "LC-BC",
        }, name
        assert len(exp.seeds) >= 3
        for m in exp.methods:
            cfg = policy_config(m, exp, exp.seeds[0])
            assert cfg.type == m.type and tuple(cfg.target_tasks) == exp.tasks


def test_the_lever_table_reads_what_each_method_got():
    from limt_lerobot.runs.experiment.markdown import LEVER_COLUMNS, lever_lines, method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    cpu, paper = (load_experiment(root / n) for n in ("cpu.json", "paper.json"))
    lev = {m.name: method_levers(m, cpu) for m in cpu.methods}
    assert all(set(v) == set(LEVER_COLUMNS) for v in lev.values())
    # the confound issue 16 names: the cpu experiment's LIMT family reads the true scene state and clones
    # the play data; its MT-SAC does neither and starts fresh
    assert "scene probe" in lev["LIMT"]["privileged state"] and lev["LIMT"]["BC term"] == "weight 1"
    assert lev["LIMT:nl"]["instruction front-end"].startswith("world model task_id, actor-critic task_id")
    assert lev["MT-SAC:raw"]["privileged state"] == "none" and lev["MT-SAC:raw"]["BC term"] == "-"
    assert lev["MT-SAC:raw"]["pretraining"] == "fresh (no pretraining)"
    assert lev["MT-SAC:token"]["pretraining"].endswith("tokenizer of LIMT")
    # the paper's setting: no departure on any method
    for m in paper.methods:
        got = method_levers(m, paper)
        assert got["privileged state"] == "none", m.name
        if m.type in ("limt", "mbrl_st"):
            assert got["BC term"] == "-" and got["return normalisation"] == "none", m.name
            assert (
                "standardised" not in got["instruction front-end"]
                and "snap" not in got["instruction front-end"]
            )
    assert len(lever_lines(paper)) == len(paper.methods) + 2


def test_tsne_without_sklearn_separates_clusters(monkeypatch, tmp_path):
    import builtins

    from limt_lerobot.evaluation import viz

    real_import = builtins.__import__

    def no_sklearn(name, *args, **kwargs):
        if name.startswith("sklearn"):
            raise ImportError("no sklearn here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_sklearn)
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(3 * c, 0.3, (12, 16)) for c in range(4)])
    labels = np.repeat(np.arange(4), 12)
    y = viz.tsne_2d(x, perplexity=5.0)
    d = ((y[:, None] - y[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    assert (labels[d.argmin(1)] == labels).mean() > 0.95  # nearest neighbours in 2-d share the cluster
    out = viz.plot_instruction_tsne(x, [str(v) for v in labels], tmp_path / "t.png", markers=labels == 0)
    assert out.stat().st_size > 5000


def _departure_fields() -> list[str]:
    """The LIMTConfig options docs/departures.md lists (its first column, before the Baselines section)."""
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "departures.md").read_text()
    text = text.split("## Baselines")[0]
    names = []
    for line in text.splitlines():
        if line.startswith("| `"):
            names += re.findall(r"`([a-z_]+(?:\.[a-z_]+)?)`", line.split("|")[1])
    return names


def test_tier_a_has_no_departure_and_tier_b_shares_its_levers():
    """Issue 16's tiers: (a) every departure of docs/departures.md at the paper's value for the LIMT family;
    (b) the BC term, the instruction standardisation and pretraining given to every method that takes them;
    neither tier reads the simulator's true scene state; one budget per tier."""
    import dataclasses

    from limt_lerobot.runs.experiment.markdown import method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.starts import policy_config

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    a, b = (load_experiment(root / f"tier_{t}.json") for t in "ab")
    assert (a.tier, b.tier) == ("a", "b") and a.table_set == b.table_set == "test"
    # capacity (network sizes, batch sizes), budget and a speed-only option are what tier (a) may scale
    scaled = {"cache_dataset", "actor_critic.batch_size"}
    fields = [f for f in _departure_fields() if f not in scaled]
    assert len(fields) >= 15, fields
    paper = {m.name: policy_config(m, a, 0) for m in a.methods if m.type in ("limt", "mbrl_st")}
    default = type(paper["LIMT"])()

    def get(cfg, name):
        for part in name.split("."):
            cfg = getattr(cfg, part)
        return cfg

    for name, cfg in paper.items():
        for f in fields:
            assert get(cfg, f) == get(default, f), f"tier a, {name}: {f} = {get(cfg, f)!r}"
        assert dataclasses.asdict(cfg.planning) == dataclasses.asdict(default.planning)
    assert a.budget["n_max"] == 5000 and "lr_schedule" not in a.budget
    sac = policy_config(a.method("MT-SAC:raw"), a, 0)
    assert sac.bc_weight == 0 and not sac.standardize_instructions and a.method("MT-SAC:raw").pretrain is None

    for exp in (a, b):
        for m in exp.methods:
            assert method_levers(m, exp)["privileged state"] == "none", (exp.name, m.name)
        steps = {m.pretrain["steps"] for m in exp.methods if m.pretrain}
        assert len(steps) == 1, (exp.name, steps)
    lev = {m.name: method_levers(m, b) for m in b.methods}
    for name in ("LIMT", "LIMT:nl", "MT-SAC:raw"):
        assert lev[name]["BC term"] == "weight 1", name
        assert lev[name]["pretraining"].startswith("lerobot-train, 1405 updates"), name
    assert "standardised" in lev["LIMT"]["instruction front-end"]
    assert "standardised" in lev["MT-SAC:raw"]["instruction front-end"]
    # one batch size, three meanings: the table says what a batch element is
    horizon = policy_config(b.method("LIMT"), b, 0).horizon
    assert f"batch 120 (windows of {horizon + 1} frames)" in lev["LIMT"]["pretraining"]
    assert "batch 120 (transitions)" in lev["MT-SAC:raw"]["pretraining"]
    assert b.budget == {**a.budget, "n_max": b.budget["n_max"], "lr_schedule": "cosine"}


def _protocol(exp) -> tuple:
    """What two tiers of one comparison must share: the online budget, seeds, instruction sets and tier."""
    return (exp.budget, exp.seeds, exp.eval_sets, exp.table_set, exp.tier)


def test_tier_b2_is_tier_b_with_a_longer_pretraining():
    """Tier (b)'s rerun in the pinned environment: the same methods, levers and online budget as tier (b), every
    method's pretraining grown to the same 2,405 updates (LIMT's extra ones in the actor-critic stage), and its
    dev-only probe changing one stage of LIMT alone."""
    from limt_lerobot.runs.experiment.markdown import method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.starts import policy_config

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    b, b2 = load_experiment(root / "tier_b.json"), load_experiment(root / "tier_b2.json")
    assert [m.name for m in b2.methods] == [m.name for m in b.methods]
    assert _protocol(b2) == _protocol(b)
    assert {m.pretrain["steps"] for m in b2.methods} == {2405}
    for m in b2.methods:
        mine, theirs = method_levers(m, b2), method_levers(b.method(m.name), b)
        assert mine.pop("pretraining").startswith("lerobot-train, 2405 updates"), m.name
        theirs.pop("pretraining")
        assert mine == theirs, m.name
    limt, limt_old = policy_config(b2.method("LIMT"), b2, 0), policy_config(b.method("LIMT"), b, 0)
    assert limt.stage_boundaries == limt_old.stage_boundaries  # the first stages as they were
    assert policy_config(b2.method("MT-SAC:raw"), b2, 0).cache_dataset

    probe = load_experiment(root / "tier_b2_probe_wm800.json")
    assert tuple(probe.eval_sets) == ("dev",) and probe.table_set == "dev" and probe.budget == b2.budget
    wm = policy_config(probe.method("LIMT"), probe, 0)
    t, w, f = limt.stage_boundaries
    assert wm.stage_boundaries == (t, w + 400, f + 400)
    assert probe.method("LIMT").pretrain["steps"] - f - 400 == b2.method("LIMT").pretrain["steps"] - f


def test_tier_b3_is_tier_b2_with_the_probed_world_model_stage():
    """Tier (b) at the budget its dev-only probe tries: tier_b2 with LIMT's world-model stage doubled and every
    method's pretraining grown to the same 2,805 updates; the probe's LIMT runs are this tier's (the same phases,
    so adopting the budget evaluates them on test without training them again)."""
    from limt_lerobot.runs.experiment.markdown import method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.runner import Runner
    from limt_lerobot.runs.experiment.starts import policy_config

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    b2, b3 = load_experiment(root / "tier_b2.json"), load_experiment(root / "tier_b3.json")
    probe = load_experiment(root / "tier_b2_probe_wm800.json")
    assert [m.name for m in b3.methods] == [m.name for m in b2.methods]
    assert _protocol(b3) == _protocol(b2)
    assert {m.pretrain["steps"] for m in b3.methods} == {2805}
    assert b3.results_dir != b2.results_dir and b3.output_dir != b2.output_dir
    for m in b3.methods:
        mine, theirs = method_levers(m, b3), method_levers(b2.method(m.name), b2)
        assert mine.pop("pretraining").startswith("lerobot-train, 2805 updates"), m.name
        theirs.pop("pretraining")
        assert mine == theirs, m.name
    for name in ("LIMT", "LIMT:nl"):
        t, w, f = policy_config(b2.method(name), b2, 0).stage_boundaries
        assert policy_config(b3.method(name), b3, 0).stage_boundaries == (t, w + 400, f + 400), name

    assert probe.output_dir == b3.output_dir and probe.results_dir != b3.results_dir
    assert tuple(probe.eval_sets) == ("dev",)
    for seed in probe.seeds:
        pre, online, done = Runner(probe).fingerprints(probe.method("LIMT"), seed, True)
        pre3, online3, done3 = Runner(b3).fingerprints(b3.method("LIMT"), seed, True)
        assert (pre, online) == (pre3, online3) and done != done3  # only the final evaluation differs

    # the probe's baseline: tier_b2's LIMT, run in the probe's environment
    control = load_experiment(root / "tier_b2_probe_control.json")
    assert vars(control.method("LIMT")) == vars(b2.method("LIMT")) and control.budget == b2.budget
    assert tuple(control.eval_sets) == ("dev",) and control.output_dir != b2.output_dir


def test_tier_b_in_calvin_d_is_tier_b_in_another_world():
    """Issue 16 item 7: CALVIN D's tier (b) runs tier (b)'s methods with the same levers and budget, in scene D,
    its table on CALVIN's validation directives (the test set there)."""
    from limt_lerobot.runs.experiment.markdown import method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.tasks.calvin_language import val_instruction
    from limt_lerobot.tasks.registry import calvin_instructions_of as instructions_of

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    b, c = load_experiment(root / "tier_b.json"), load_experiment(root / "tier_b_calvin.json")
    assert c.env["type"] == "calvin" and c.tier == "b" and c.table_set == "test"
    assert [m.name for m in c.methods] == ["LIMT", "LIMT:nl", "MT-SAC:raw"]
    assert c.budget == b.budget and c.seeds == b.seeds and c.eval_sets == b.eval_sets
    for m in c.methods:
        mine, theirs = method_levers(m, c), method_levers(b.method(m.name), b)
        if m.name == "LIMT:nl":  # the sharing: the seed's LIMT tokenizer, the same budget
            assert "starting from the tokenizer of LIMT" in mine.pop("pretraining")
            theirs.pop("pretraining")
        assert mine == theirs, m.name
    assert c.results_dir != b.results_dir and c.offline != b.offline
    for t in c.tasks:
        assert instructions_of(t, "test") == (val_instruction(t),)


def test_calvin_d_rerun_in_the_pinned_environment_changes_only_its_folders():
    """The pinned-environment rerun of CALVIN D's tier (b) is that tier under another name and folders: every run
    has the fingerprints of tier_b_calvin's, so the two tables differ by the environment alone."""
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.runner import Runner

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    c, p = load_experiment(root / "tier_b_calvin.json"), load_experiment(root / "tier_b_calvin_pinned.json")
    assert p.results_dir != c.results_dir and p.output_dir != c.output_dir
    assert _protocol(p) == _protocol(c) and p.env == c.env and p.offline == c.offline
    assert [vars(m) for m in p.methods] == [vars(m) for m in c.methods]
    for m in c.methods:
        assert Runner(p).fingerprints(p.method(m.name), 0, True) == Runner(c).fingerprints(m, 0, True), m.name


def test_methods_share_the_pretrained_tokenizer_and_world_model(tmp_path, data_root):
    """share_from: LIMT:nlac starts from LIMT's tokenizer and world model of the same seed and pretrains only its
    actor-critic (the rest of the same budget); LIMT:nl takes the tokenizer and trains its own world model."""
    from safetensors.torch import load_file

    from limt_lerobot.runs.experiment.markdown import method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.starts import PRETRAIN_DONE, start_checkpoint

    tiny = tiny_limt_fields(
        tokenizer_attn_resolutions=[],
        tokenizer_steps=2,
        world_model_steps=2,
        filtered_steps=1,
        instruction_encoder="task_id",
        actor_critic_instruction="task_id",
    )
    pre = {"steps": 7, "batch_size": 2}
    methods = [
        {"name": "LIMT", "type": "limt", "policy": tiny, "pretrain": pre},
        {"name": "LIMT:nlac", "base": "LIMT", "share_from": "LIMT", "share": ["tokenizer", "world_model"]},
        {"name": "LIMT:nl", "base": "LIMT", "share_from": "LIMT", "share": ["tokenizer"]},
    ]
    exp = load_experiment(write_config(tmp_path / "share.json", data_root, methods=methods, seeds=[0]))
    ckpts = {m.name: start_checkpoint(exp, m, 0) for m in exp.methods}
    w = {n: load_file(c / "model.safetensors") for n, c in ckpts.items()}
    tok = [k for k in w["LIMT"] if k.startswith("model.tokenizer.")]
    wm = [k for k in w["LIMT"] if k.startswith("model.world_model.")]
    ac = [k for k in w["LIMT"] if k.startswith("model.actor_critic.") and w["LIMT"][k].is_floating_point()]
    assert tok and wm and ac
    same = lambda a, b, keys: all(torch.equal(w[a][k], w[b][k]) for k in keys)  # noqa: E731
    assert same("LIMT", "LIMT:nlac", tok + wm) and not same("LIMT", "LIMT:nlac", ac)
    assert not same("LIMT", "LIMT:nl", wm)  # its own world model, trained from LIMT's tokenizer
    for name in ckpts:  # every method ends at the budget's update count
        assert int(w[name]["train_step"]) == 7, name
    done = {
        m.name: json.loads((exp.run_dir(m, 0) / "pretrain" / PRETRAIN_DONE).read_text()) for m in exp.methods
    }
    assert done["LIMT:nlac"]["shared_updates"] == 5 and done["LIMT:nl"]["shared_updates"] == 2
    assert "from the tokenizer and world_model of LIMT" in done["LIMT:nlac"]["kind"]
    start = method_levers(exp.method("LIMT:nl"), exp)["pretraining"]
    assert "starting from the tokenizer of LIMT (its first 2 updates; 5 run here)" in start, start

    bad = methods[:1] + [{"name": "X", "base": "LIMT", "share_from": "LIMT", "share": ["world_model"]}]
    with pytest.raises(ValueError, match="share must be"):
        load_experiment(write_config(tmp_path / "bad.json", data_root, methods=bad, seeds=[0]))


def test_a_pretrained_mtsac_token_trains_on_the_frozen_tokenizer(tmp_path, data_root):
    """tokenizer_from with a pretraining budget: lerobot-train starts from a fresh MT-SAC holding the seed's LIMT
    tokenizer, reads its tokens (not a conv encoder of its own) and leaves the tokenizer as it was."""
    from safetensors.torch import load_file

    from limt_lerobot.runs.experiment.markdown import method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.starts import PRETRAIN_DONE, start_checkpoint

    pre = {"steps": 3, "batch_size": 2}
    methods = [
        {"name": "LIMT", "type": "limt", "policy": TINY_LIMT, "pretrain": {"steps": 2, "batch_size": 2}},
        {"name": "MT-SAC:raw", "type": "mtsac", "policy": TINY_SAC, "pretrain": pre},
        {"name": "MT-SAC:token", "base": "MT-SAC:raw", "tokenizer_from": "LIMT"},
    ]
    exp = load_experiment(write_config(tmp_path / "tok.json", data_root, methods=methods, seeds=[0]))
    ckpt = start_checkpoint(exp, exp.method("MT-SAC:token"), 0)
    limt = load_file(start_checkpoint(exp, exp.method("LIMT"), 0) / "model.safetensors")
    sac = load_file(ckpt / "model.safetensors")
    assert json.loads((ckpt / "config.json").read_text())["encoder"] == "token"
    assert not any(k.startswith("encoder.") for k in sac)
    tok = [k for k in limt if k.startswith("model.tokenizer.")]
    assert tok and all(torch.equal(limt[k], sac[k.removeprefix("model.")]) for k in tok)
    assert int(sac["train_step"]) == 3
    done = json.loads((exp.run_dir(exp.method("MT-SAC:token"), 0) / "pretrain" / PRETRAIN_DONE).read_text())
    assert done["kind"] == "lerobot-train from the frozen tokenizer of LIMT"
    start = method_levers(exp.method("MT-SAC:token"), exp)["pretraining"]
    assert start.endswith("on the frozen pretrained tokenizer of LIMT"), start


def test_shared_parts_must_have_the_same_config():
    from factories import make_tiny_policy

    import lerobot_policy_limt  # noqa: F401

    a = make_tiny_policy()
    a.train_step.fill_(10)
    b = make_tiny_policy(**{"world_model.embed_dim": 32})
    with pytest.raises(ValueError, match="world_model.embed_dim"):
        b.adopt_parts(a, ["tokenizer", "world_model"])
    assert b.adopt_parts(a, ["tokenizer"]) == b.config.stage_boundaries[0]
    c = make_tiny_policy(tokenizer_steps=3)
    with pytest.raises(ValueError, match="stages differ in length"):
        c.adopt_parts(a, ["tokenizer"])


def test_the_claim_tier_has_every_row_and_gives_every_method_its_levers():
    """Issue 37's CALVIN D tier: the paper's rows plus the controls, the front-end to every method that can take
    it (MT-SAC, LC-BC, the BC control), the BC term to all, nothing privileged, the table on the test set
    (CALVIN's validation directives, in no training list)."""
    from limt_lerobot.runs.experiment.markdown import method_levers
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.tasks.calvin_language import CALVIN_TRAIN
    from limt_lerobot.tasks.registry import calvin_instructions_of as instructions_of

    root = Path(__file__).resolve().parents[1] / "configs" / "experiments"
    c = load_experiment(root / "claim_calvin.json")
    names = [m.name for m in c.methods]
    assert names == [
        "LIMT",
        "LIMT:paper",
        "LIMT:nlac",
        "LIMT:nl",
        "MT-SAC:raw",
        "MT-SAC:token",
        "BC control",
        "BC control:frames",
        "LC-BC",
    ]
    assert c.env["type"] == "calvin" and c.table_set == "test" and set(c.eval_sets) >= {"dev", "test"}
    # the paper's LIMT row is read by the paper's recipe, not by the row with the project's front-end
    assert c.paper_rows == {"LIMT": "LIMT:paper"}
    lev = {m.name: method_levers(m, c) for m in c.methods}
    # the frames control differs from the BC control in its pretraining batch alone
    bc, frames = c.method("BC control"), c.method("BC control:frames")
    assert frames.policy == bc.policy and frames.share == bc.share and frames.share_from == bc.share_from
    assert {k: v for k, v in frames.pretrain.items() if k != "batch_size"} == {
        k: v for k, v in bc.pretrain.items() if k != "batch_size"
    }
    assert (bc.pretrain["batch_size"], frames.pretrain["batch_size"]) == (120, 15)
    for name in ("MT-SAC:raw", "MT-SAC:token", "LC-BC", "BC control"):
        assert "snap (classifier)" in lev[name]["instruction front-end"], name
        assert "task prototype" in lev[name]["instruction front-end"], name
    paper = lev["LIMT:paper"]["instruction front-end"]
    assert "snap" not in paper and "prototype" not in paper
    assert all(lev[n]["BC term"] != "-" for n in names) and all(
        v["privileged state"] == "none" for v in lev.values()
    )
    assert "alone" in lev["BC control"]["BC term"] and "tokenizer of LIMT" in lev["BC control"]["pretraining"]
    assert "frozen pretrained tokenizer of LIMT" in lev["MT-SAC:token"]["pretraining"]
    train = {t for texts in CALVIN_TRAIN.values() for t in texts}
    assert all(not set(instructions_of(t, "test")) & train for t in c.tasks)
