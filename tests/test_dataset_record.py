"""record-play end to end (a few short play sequences in the play table) and the CALVIN-style annotator."""

from __future__ import annotations

import json

import numpy as np
import pytest
from dataset_helpers import data_columns, hidden_siblings, load_dataset

from dataset_tools import cli
from dataset_tools.annotate import annotate
from dataset_tools.synthetic import scripted_states
from limt_lerobot.data import episode_table, validate_dataset
from limt_lerobot.tasks.registry import ALL_TASKS, PLAY_TASKS, get_task
from limt_lerobot.tasks.rewards import reward_np

COLS = [
    "episode_index",
    "index",
    "task_index",
    "observation.task_id",
    "next.reward",
    "next.success",
    "next.done",
    "observation.robot_obs",
    "observation.state",
    "observation.scene_state",
    "action",
]
SEQ = 150


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "play_d"
    mp = pytest.MonkeyPatch()
    for k in ("TQDM_DISABLE", "HF_DATASETS_DISABLE_PROGRESS_BARS"):  # main() sets them as defaults
        mp.setenv(k, "1")
    try:
        rc = cli.main(
            [
                "record-play",
                "--out",
                str(out),
                "--episodes",
                "3",
                "--seed",
                "3",
                "--sequence_length",
                str(SEQ),
                "--shard_episodes",
                "2",
                "--workers",
                "1",
                "--progress=false",
            ]
        )
    finally:
        mp.undo()
    assert rc == 0
    return out, out.parent / "play_d-play"


def test_annotated_episodes(recorded):
    out, play = recorded
    rows = episode_table(out)
    assert len(rows) == 3
    cols = data_columns(out, COLS)
    for r in rows:
        lo, hi = r["from"], r["to"]
        assert 16 <= r["length"] <= 64 and len(r["task_ids"]) == 1
        task = r["task_name"]
        assert task in PLAY_TASKS and r["tasks"][0] in get_task(task).train_instructions
        st, sc = cols["observation.state"][lo:hi], cols["observation.scene_state"][lo:hi]
        nst, nsc = np.concatenate([st[1:], st[-1:]]), np.concatenate([sc[1:], sc[-1:]])
        np.testing.assert_allclose(
            cols["next.reward"][lo:hi], reward_np(ALL_TASKS.index(task), nst, nsc, sc), rtol=1e-6
        )
        assert bool(cols["next.success"][hi - 1]) and cols["next.done"][lo:hi].sum() == 1
        # exactly this task completed in the window (the annotation rule)
        holding = [t for t in PLAY_TASKS if get_task(t).success(sc[0], sc[-1])]
        assert holding == [task]
        assert set(np.unique(cols["action"][lo:hi, 6]).tolist()) <= {-1.0, 1.0}
    meta = json.loads((out / "meta" / "limt.json").read_text())
    assert (
        meta["kind"] == "annotated"
        and meta["source"]["type"] == "playtable"
        and meta["play_dataset"] == str(play)
    )
    ds = load_dataset(out, windows=True)
    assert tuple(ds[0]["observation.images.static"].shape) == (8, 3, 64, 64)
    assert hidden_siblings(out) == [] and hidden_siblings(play) == []


def test_play_dataset(recorded):
    out, play = recorded
    meta = json.loads((play / "meta" / "limt.json").read_text())
    assert meta["kind"] == "play"
    summary = validate_dataset(play, full=True)
    rows = episode_table(play)
    assert all(r["length"] == SEQ for r in rows) and summary["frames"] == SEQ * len(rows)
    assert meta["source"]["sequences"] == len(rows)
    assert any(len(r["task_ids"]) > 1 for r in rows)  # play chains several tasks
    p = data_columns(play, COLS)
    a = data_columns(out, COLS)
    # every annotated window is a contiguous slice of the recorded play
    for r in episode_table(out):
        first = a["observation.robot_obs"][r["from"]]
        hits = np.flatnonzero(np.all(p["observation.robot_obs"] == first, axis=1))
        assert len(hits) >= 1
        k = hits[0]
        np.testing.assert_array_equal(
            p["observation.robot_obs"][k : k + r["length"]], a["observation.robot_obs"][r["from"] : r["to"]]
        )
        np.testing.assert_array_equal(p["action"][k : k + r["length"]], a["action"][r["from"] : r["to"]])
    ds = load_dataset(play, windows=True)
    item = ds[len(ds) // 2]
    assert tuple(item["action"].shape) == (8, 7)
    tasks_of_frame = {ALL_TASKS[t] for t in np.unique(p["observation.task_id"])}
    assert tasks_of_frame <= set(PLAY_TASKS)


def test_annotator_calvin_rules():
    rng = np.random.default_rng(0)
    scene, _, _ = scripted_states(400, rng)
    wins = annotate(scene, np.random.default_rng(1))
    assert wins == annotate(scene, np.random.default_rng(1))  # deterministic given the generator
    assert wins
    for w in wins:
        assert w.length <= 64 and w.length >= 16
        assert [t for t in PLAY_TASKS if get_task(t).success(scene[w.start], scene[w.end])] == [w.task]
        # the window ends at the completion frame: the rule did not hold one frame earlier
        assert not get_task(w.task).success(scene[max(0, w.end - 63)], scene[w.end - 1])
