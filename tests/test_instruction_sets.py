"""Which instructions a policy has seen: held-out sets that are held out in both envs after normalisation, the
training bank taken from the dataset (not the registry) and saved with the checkpoint, and the evaluation's
refusal of a held-out set that overlaps it."""

from __future__ import annotations

import json

import pytest
from factories import TINY_LIMT, make_config, policy_on_dataset

from limt_lerobot.data.instructions import (
    check_unseen,
    dataset_instructions,
    normalize_instruction,
    seen_overlap,
)
from limt_lerobot.tasks import calvin_language as C
from limt_lerobot.tasks.registry import ALL_TASKS, TARGET_TASKS, calvin_instructions_of, get_task

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def normalized(texts) -> set[str]:
    return {normalize_instruction(t) for t in texts}


def test_normalisation_ignores_case_spaces_and_punctuation():
    assert normalize_instruction("  Open the  drawer. ") == "open the drawer"
    assert normalize_instruction("nudge the cupboard's panel") == normalize_instruction(
        "Nudge the cupboard s panel"
    )
    assert seen_overlap(["OPEN the drawer!", "close it"], ["open the drawer"]) == ["OPEN the drawer!"]


def test_play_table_dev_and_test_are_unseen_after_normalisation():
    """No development or test instruction of a target task equals, after normalisation, any training
    instruction of any play-table task or any other task's held-out ones; dev and test are disjoint."""
    train = normalized(t for name in ALL_TASKS for t in get_task(name).train_instructions)
    for name in TARGET_TASKS:
        task = get_task(name)
        dev, test = normalized(task.dev_instructions), normalized(task.test_instructions)
        assert len(dev) >= 2 and len(test) >= 2, name
        assert not dev & train and not test & train and not dev & test, name
        assert task.instructions_of("val") == task.dev_instructions[:1]


def test_calvin_test_set_is_calvins_validation_file_and_unseen():
    """CALVIN D: the test directives are CALVIN's validation file at its recorded commit, none of them (nor a
    development instruction) equals one of CALVIN's training directives after normalisation, the training lists
    are CALVIN's whole, and ``val`` is the first development instruction, never the test set."""
    assert len(C.CALVIN_COMMIT) == 40
    train = normalized(t for texts in C.CALVIN_TRAIN.values() for t in texts)
    assert C.CALVIN_VALIDATION["open_drawer"] == "pull the handle to open the drawer"
    for task in C.CALVIN_TRAIN:
        assert C.train_instructions(task) == C.CALVIN_TRAIN[task]
        test, dev = calvin_instructions_of(task, "test"), calvin_instructions_of(task, "dev")
        assert test == (C.CALVIN_VALIDATION[task],)
        assert not normalized(test) & train and not normalized(dev) & train and not set(dev) & set(test), task
        assert calvin_instructions_of(task, "val") == dev[:1] != test


def test_check_unseen_names_the_overlap():
    bank = {"open_drawer": ["open the drawer", "pull the drawer out"]}
    assert check_unseen({"open_drawer": ["haul the drawer out"]}, bank, "x", allow_seen=False) == []
    with pytest.raises(ValueError, match=r"1 instruction\(s\).*'Open the drawer\.'.*--allow_seen=true"):
        check_unseen({"open_drawer": ["Open the drawer.", "haul it"]}, bank, "the test set", allow_seen=False)
    assert check_unseen({"open_drawer": ["Open the drawer."]}, bank, "x", allow_seen=True) == [
        "Open the drawer."
    ]


def test_the_bank_is_the_datasets_and_travels_with_the_checkpoint(play_dataset, tmp_path):
    """A policy trained on a dataset is fitted on that dataset's instructions (grouped by its frames' task ids),
    saves them in config.json and, loaded, uses them without being given a dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_policy_limt.modeling_limt import LIMTPolicy

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    bank = dataset_instructions(meta)
    assert sorted(t for texts in bank.values() for t in texts) == sorted(map(str, meta.tasks.index))
    for task, texts in bank.items():
        assert set(texts) <= set(get_task(task).train_instructions), task
    policy = policy_on_dataset("limt", meta, cache=False, **TINY_LIMT)
    assert policy.config.language.training_instructions == bank
    assert policy.model.language.instructions == bank
    policy.save_pretrained(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert saved["language"]["training_instructions"] == bank
    loaded = LIMTPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.model.language.instructions == bank
    # the relabeled goals are the targets the dataset names, their texts the dataset's
    ids, _ = loaded.model.relabel_goal_ids()
    assert {ALL_TASKS[i] for i in ids.tolist()} == set(TARGET_TASKS) & set(bank)


def test_a_users_tasks_are_their_own_bank():
    """Without task ids or registry instructions each distinct task string is its own task; MiniLM's front-end
    then fits its bank on those strings only (a classifier over the user's tasks, not the play table's)."""
    import pandas as pd

    class Meta:
        tasks = pd.DataFrame({"task_index": [0, 1]}, index=["stack the cups", "wipe the table"])
        features: dict = {}
        root = None

    bank = dataset_instructions(Meta())
    assert bank == {"stack the cups": ["stack the cups"], "wipe the table": ["wipe the table"]}
    from limt_lerobot.models.instructions import InstructionFrontEnd, LanguageConfig

    front = InstructionFrontEnd(LanguageConfig(snap=True, training_instructions=bank))
    assert front.training_texts() == ["stack the cups", "wipe the table"]
    task, _ = front.instruction_tasks(front.encoder("minilm").encode(["please wipe down the table"]))
    assert task.tolist() == [1] and front.bank()[4].shape[0] == 2


def test_evaluation_refuses_a_seen_held_out_set_unless_asked(tiny_ckpt, tmp_path, capsys):
    """``limt eval`` with an instructions file that repeats a training instruction (after normalisation) stops,
    naming it; with --allow_seen=true it runs and records the overlap. The train split is never refused."""
    from limt_lerobot import cli

    train = get_task("turn_on_led").train_instructions[0]
    given = tmp_path / "given.json"
    given.write_text(
        json.dumps({"turn_on_led": [train.upper() + ".", "make the little green light turn on"]})
    )
    args = [
        "eval",
        f"--policy.path={tiny_ckpt}",
        "--env.type=limt_playtable",
        "--episodes_per_task=1",
        "--steps=2",
        "--torch_threads=1",
        "--progress=false",
    ]
    assert cli.main(args + [f"--instructions={given}", f"--output_dir={tmp_path / 'a'}"]) == 2
    err = capsys.readouterr().err
    assert "training instructions" in err and "'TURN ON THE LED.'" in err and "--allow_seen=true" in err
    assert not (tmp_path / "a" / "eval.json").exists()
    out = tmp_path / "b"
    assert cli.main(args + [f"--instructions={given}", f"--output_dir={out}", "--allow_seen=true"]) == 0
    assert json.loads((out / "eval.json").read_text())["eval"]["seen"] == [train.upper() + "."]
    out = tmp_path / "c"
    assert cli.main(args + ["--instructions=train", "--tasks=[turn_on_led]", f"--output_dir={out}"]) == 0
    doc = json.loads((out / "eval.json").read_text())
    assert doc["eval"]["split"] == "train" and doc["eval"]["seen"] == []


def test_baselines_fit_on_the_dataset_too(play_dataset):
    """MT-SAC keeps its training dataset's bank (standardisation statistics and relabeling texts come from it)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    cfg_fields = dict(
        instruction_encoder="task_id", hidden_layers=1, hidden_dim=16, standardize_instructions=True
    )
    policy = policy_on_dataset("mtsac", meta, cache=False, **cfg_fields)
    assert policy.config.training_instructions == dataset_instructions(meta) == policy.bank
    assert sorted(policy.instructions.training_texts) == sorted(map(str, meta.tasks.index))
    assert make_config("mtsac").training_instructions == {}


def test_the_baselines_take_limts_front_end_and_say_so(play_dataset):
    """MT-SAC and LC-BC with ``instruction_prototype`` (+ the classifier's snap) read one vector per task, the
    mean MiniLM embedding of the dataset's instructions of that task, for a training and a held-out wording
    alike; their levers name it, as LIMT's do (and the BC control's says the actor learns by cloning alone)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from limt_lerobot.models.instructions import registry_encoder

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    bank = dataset_instructions(meta)
    task = next(t for t in TARGET_TASKS if len(bank.get(t, [])) >= 2)
    front = dict(instruction_snap=True, instruction_snap_by="classifier", instruction_prototype=True)
    from lerobot.configs.types import FeatureType
    from lerobot.policies.factory import get_policy_class
    from lerobot.utils.feature_utils import dataset_to_policy_features

    feats = dataset_to_policy_features(meta.features)
    io = dict(
        input_features={k: f for k, f in feats.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in feats.items() if f.type is FeatureType.ACTION},
        device="cpu",
        push_to_hub=False,
    )
    for kind in ("mtsac", "lcbc"):
        cfg = make_config(kind, hidden_layers=1, hidden_dim=16, **io, **front)
        policy = get_policy_class(kind)(cfg, dataset_stats=meta.stats, dataset_meta=meta)
        held = get_task(task).dev_instructions[0]
        emb = policy.instructions([bank[task][0], held])
        proto = registry_encoder("minilm").encode(bank[task]).mean(0)
        torch.testing.assert_close(emb[0], proto, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(emb[1], proto, atol=1e-5, rtol=1e-5)
        assert policy.config.levers()["instruction front-end"] == "minilm, snap (classifier), task prototype"
    limt = make_config("limt", **{"actor_critic.imagination": False, "actor_critic.bc_weight": 1.0})
    assert "alone: no imagination" in limt.levers()["BC term"]


def test_paraphrase_noise_moves_training_embeddings_along_their_tasks_wordings_only():
    """``language.paraphrase_noise``: each training embedding moves by a multiple of the difference of two training
    paraphrases of its own task (never another task's), by nothing when off; acting reads the embedding as is."""
    import torch

    from limt_lerobot.models.instructions import InstructionFrontEnd, LanguageConfig

    bank = {t: list(get_task(t).train_instructions) for t in ("open_drawer", "turn_on_led")}
    texts = [bank["open_drawer"][0]] * 64 + [bank["turn_on_led"][1]] * 64
    off = InstructionFrontEnd(LanguageConfig(training_instructions=bank))
    emb = off.embed_actor_critic(texts)
    assert torch.equal(off.jitter(emb), emb)
    on = InstructionFrontEnd(LanguageConfig(paraphrase_noise=0.5, training_instructions=bank))
    torch.manual_seed(0)
    moved = on.jitter(emb)
    raw, _, owner = on.bank()[:3]
    for rows, task in ((slice(0, 64), 0), (slice(64, 128), 1)):
        step = moved[rows] - emb[rows]
        assert float(step.norm(dim=1).max()) > 0.05  # they move ...
        own = raw[owner == task]
        basis = torch.linalg.qr((own - own[0]).T)[0]  # the span of the task's paraphrase differences
        off_span = step - (step @ basis) @ basis.T
        assert float(off_span.norm(dim=1).max()) < 1e-4  # ... within their own task's wordings
    with pytest.raises(ValueError, match="paraphrase_noise"):
        LanguageConfig(paraphrase_noise=-1.0)
