"""Instruction encoders: real all-MiniLM-L6-v2 weights offline, and the integer task-id alternative."""

from __future__ import annotations

import os

import pytest
import torch

from limt_lerobot.models.language import (
    MINILM_DIM,
    InstructionEncoder,
    TaskIdEncoder,
    TextEncoder,
    make_instruction_encoder,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def minilm(tmp_path_factory):
    return InstructionEncoder(cache_path=tmp_path_factory.mktemp("emb") / "instructions.safetensors")


def _cos(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum())


def test_minilm_encodes_offline_to_unit_norm(minilm):
    import huggingface_hub.constants as hf_constants

    before = (hf_constants.HF_HUB_OFFLINE, os.environ.get("HF_HUB_OFFLINE"))
    emb = minilm.encode(["open the drawer", "turn on the green light", "push the sliding door to the left"])
    assert emb.shape == (3, MINILM_DIM) and emb.dtype == torch.float32 and minilm.dim == 384
    assert torch.allclose(emb.norm(dim=1), torch.ones(3), atol=1e-5)
    assert isinstance(minilm, TextEncoder)
    # offline mode is forced only while the model loads; a later hub push in this process still works
    assert (hf_constants.HF_HUB_OFFLINE, os.environ.get("HF_HUB_OFFLINE")) == before


def test_minilm_similarity_structure(minilm):
    open_, pull, light, close = minilm.encode(
        ["open the drawer", "pull the drawer open", "turn on the green light", "close the drawer"]
    )
    # measured: 0.920 vs 0.297
    assert _cos(open_, pull) > _cos(open_, light) + 0.3
    # the known weakness: antonyms stay very close under frozen MiniLM
    assert _cos(open_, close) == pytest.approx(0.905, abs=0.01)


def test_minilm_cache_hits_and_disk_roundtrip(minilm):
    texts = ["move the slider to the right", "press the button", "move the slider to the right"]
    first = minilm.encode(texts)
    assert torch.equal(first[0], first[2])
    assert torch.equal(minilm.encode(texts), first)  # in-memory hit
    assert minilm.encode([]).shape == (0, MINILM_DIM)
    # a new encoder on the same cache file answers without loading the model
    again = InstructionEncoder(cache_path=minilm.cache_path)
    assert torch.equal(again.encode(texts), first)
    assert again._model is None
    with pytest.raises(TypeError, match="list of strings"):
        minilm.encode("open the drawer")


def test_task_id_encoder_maps_paraphrases_to_one_vector():
    tasks = ["open_drawer", "close_drawer", "move_slider_left"]
    paraphrases = {
        "open the drawer": "open_drawer",
        "pull the drawer open": "open_drawer",
        "grasp the handle and open the drawer": "open_drawer",
        "close the drawer": "close_drawer",
        "slide the door to the left": "move_slider_left",
    }
    enc = make_instruction_encoder("task_id", task_names=tasks, instruction_to_task=paraphrases.__getitem__)
    assert isinstance(enc, TaskIdEncoder) and isinstance(enc, TextEncoder) and enc.dim == MINILM_DIM
    out = enc.encode(list(paraphrases) + ["close_drawer"])
    assert out.shape == (6, MINILM_DIM) and out.dtype == torch.float32
    assert torch.equal(out[0], out[1]) and torch.equal(out[1], out[2])
    assert torch.equal(out[0], torch.zeros(MINILM_DIM))  # id 0 repeated
    assert torch.equal(out[3], torch.ones(MINILM_DIM)) and torch.equal(out[3], out[5])
    assert torch.equal(out[4], torch.full((MINILM_DIM,), 2.0))
    with pytest.raises(KeyError):
        enc.encode(["do a backflip"])


def test_task_id_encoder_with_task_registry():
    tasks_mod = pytest.importorskip("limt_lerobot.tasks.registry")
    names = list(tasks_mod.TARGET_TASKS)
    enc = TaskIdEncoder(names)  # default mapping: limt_lerobot.tasks.registry.task_of_instruction
    task = tasks_mod.get_task(names[0])
    val = getattr(task, "val_instruction", None) or getattr(task, "validation_instruction", None)
    instructions = list(task.train_instructions)[:2] + ([val] if val else [])
    assert len(instructions) >= 2
    out = enc.encode(instructions)
    assert torch.equal(out[0], out[1]) and torch.equal(out[0], out[2])
    with pytest.raises(KeyError, match="task registry|not one of"):
        enc.encode(["an instruction no task has"])


def test_factory_rejects_unknown_kind():
    with pytest.raises(ValueError, match="unknown instruction encoder kind"):
        make_instruction_encoder("clip")
    with pytest.raises(ValueError, match="task_names"):
        make_instruction_encoder("task_id")


def test_instruction_protocol_sets_are_disjoint_and_unseen():
    """Issue 16's protocol: per target task >= 2 development instructions (the validation one first) and >= 2
    test instructions, none of them a training paraphrase of any task or one of CALVIN's directives; in
    CALVIN D the test instruction is CALVIN's validation directive."""
    from limt_lerobot.tasks import calvin_language
    from limt_lerobot.tasks.registry import (
        ALL_TASKS,
        TARGET_TASKS,
        calvin_instructions_of,
        get_task,
        task_of_instruction,
    )

    training = {x for t in ALL_TASKS for x in get_task(t).train_instructions}
    for name in TARGET_TASKS:
        task = get_task(name)
        dev, test = task.dev_instructions, task.test_instructions
        assert len(dev) >= 2 and len(test) >= 2 and dev[0] == task.val_instruction, name
        assert not set(dev) & set(test) and not (set(dev) | set(test)) & training, name
        for text in dev + test:
            assert calvin_language.task_of(text) is None and task_of_instruction(text) == name, text
        assert task.instructions_of("val") == (task.val_instruction,)
        assert calvin_instructions_of(name, "test") == (calvin_language.val_instruction(name),)
        assert calvin_instructions_of(name, "dev") == dev
    with pytest.raises(ValueError, match="must be one of"):
        get_task("open_drawer").instructions_of("holdout")
