"""filter, relabel, info and push on a small converted dataset."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from dataset_helpers import data_columns, hidden_siblings, load_dataset, tree_snapshot

from dataset_tools import cli
from dataset_tools.convert_calvin import convert_calvin
from dataset_tools.filter import filter_dataset
from dataset_tools.info import dataset_info
from dataset_tools.push import PushError, push_dataset
from dataset_tools.relabel import relabel_dataset
from dataset_tools.synthetic import make_synthetic_split
from limt_lerobot.data import BadInputError, episode_table, read_limt_meta, validate_dataset
from limt_lerobot.tasks.registry import TARGET_TASKS, get_task, task_index
from limt_lerobot.tasks.rewards import reward_np

COLS = [
    "episode_index",
    "index",
    "task_index",
    "observation.task_id",
    "next.reward",
    "next.success",
    "next.done",
    "observation.state",
    "observation.scene_state",
    "action",
]


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    """A converted dataset with target and non-target episodes (and one CALVIN-only task)."""
    base = tmp_path_factory.mktemp("tf")
    make_synthetic_split(base / "split", n_recordings=2, frames_per_recording=300, seed=5, compressed=False)
    out = base / "annotated"
    convert_calvin(base / "split", out, progress=False)
    rows = episode_table(out)
    names = {r["task_name"] for r in rows}
    assert names & set(TARGET_TASKS) and names - set(TARGET_TASKS), names
    return out, rows


def test_filter_keeps_target_episodes(annotated, tmp_path):
    src, rows = annotated
    before = tree_snapshot(src)
    out = tmp_path / "filtered"
    s = filter_dataset(src, out)
    keep = [r for r in rows if r["task_name"] in TARGET_TASKS]
    assert s.episodes == len(keep)
    got = episode_table(out)
    assert [r["task_name"] for r in got] == [r["task_name"] for r in keep]
    assert [r["tasks"] for r in got] == [r["tasks"] for r in keep]
    a, b = data_columns(src, COLS), data_columns(out, COLS)
    for new, old in zip(got, keep):  # frames copied unchanged
        for c in ("next.reward", "observation.state", "action", "next.success"):
            np.testing.assert_array_equal(b[c][new["from"] : new["to"]], a[c][old["from"] : old["to"]])
    meta = json.loads((out / "meta" / "limt.json").read_text())
    assert meta["kind"] == "filtered" and meta["tasks"] == list(TARGET_TASKS)
    ds = load_dataset(out, windows=True)
    assert len(ds) == sum(r["length"] for r in keep) and tuple(ds[0]["action"].shape) == (8, 7)
    assert tree_snapshot(src) == before and hidden_siblings(out) == []


def test_filter_tasks_option_and_errors(annotated, tmp_path):
    src, rows = annotated
    name = rows[0]["task_name"]
    s = filter_dataset(src, tmp_path / "one", tasks=[name])
    assert s.episodes == sum(r["task_name"] == name for r in rows)
    with pytest.raises(BadInputError, match="unknown task"):
        filter_dataset(src, tmp_path / "bad", tasks=["juggle"])
    absent = next(
        t
        for t in TARGET_TASKS + ("turn_off_led", "push_pink_block_left")
        if t not in {r["task_name"] for r in rows}
    )
    with pytest.raises(BadInputError, match="no episode"):
        filter_dataset(src, tmp_path / "none", tasks=[absent])
    assert not (tmp_path / "bad").exists() and not (tmp_path / "none").exists()


def test_relabel(annotated, tmp_path):
    src, rows = annotated
    out, again, other = tmp_path / "rel", tmp_path / "rel_again", tmp_path / "rel_other"
    s = relabel_dataset(src, out, seed=7)
    assert read_limt_meta(out)["reward_geometry"] == read_limt_meta(src)["reward_geometry"] == "calvin_d"
    relabel_dataset(src, again, seed=7)
    relabel_dataset(src, other, seed=8)
    non_target = [r for r in rows if r["task_name"] not in TARGET_TASKS]
    assert s.extra["relabeled"] == len(non_target)
    a, b = data_columns(src, COLS), data_columns(out, COLS)
    new_rows = episode_table(out)
    for old, new in zip(rows, new_rows):
        lo, hi = old["from"], old["to"]
        assert (new["from"], new["to"]) == (lo, hi)
        for c in ("observation.state", "observation.scene_state", "action", "next.done"):
            np.testing.assert_array_equal(b[c][lo:hi], a[c][lo:hi])
        if old["task_name"] in TARGET_TASKS:
            assert new["task_name"] == old["task_name"] and new["tasks"] == old["tasks"]
            np.testing.assert_array_equal(b["next.reward"][lo:hi], a["next.reward"][lo:hi])
            continue
        task = new["task_name"]
        assert task in TARGET_TASKS and new["tasks"][0] in get_task(task).train_instructions
        assert set(b["observation.task_id"][lo:hi].tolist()) == {task_index(task)}
        st, sc = a["observation.state"][lo:hi], a["observation.scene_state"][lo:hi]
        nst, nsc = np.concatenate([st[1:], st[-1:]]), np.concatenate([sc[1:], sc[-1:]])
        # recomputed with the geometry the source's rewards used (a converted CALVIN split: scene D's)
        np.testing.assert_allclose(
            b["next.reward"][lo:hi], reward_np(task_index(task), nst, nsc, sc, "calvin_d"), rtol=1e-6
        )
        rule = get_task(task).success_batch(np.repeat(sc[:1], hi - lo, 0), nsc)
        np.testing.assert_array_equal(b["next.success"][lo:hi], rule)
    # same seed, same dataset; another seed, another labelling
    c = data_columns(again, COLS)
    for k in COLS:
        np.testing.assert_array_equal(b[k], c[k])
    assert episode_table(again) == new_rows
    assert [r["task_name"] for r in episode_table(other)] != [r["task_name"] for r in new_rows] or len(
        non_target
    ) < 2
    # LeRobot's metadata follows: task strings, per-dataset stats of the recomputed reward
    ds = load_dataset(out, windows=True)
    for _e, r in enumerate(new_rows):
        assert ds[r["from"]]["task"] == r["tasks"][0]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats["next.reward"]["mean"][0] == pytest.approx(float(b["next.reward"].mean()), rel=1e-4)
    assert stats["observation.task_id"]["max"][0] == float(b["observation.task_id"].max())
    meta = json.loads((out / "meta" / "limt.json").read_text())
    assert meta["kind"] == "relabeled" and meta["seed"] == 7 and len(meta["relabeled"]) == len(non_target)
    validate_dataset(out, full=True)


def test_info(annotated, capsys):
    src, rows = annotated
    info = dataset_info(src)
    assert info["episodes"] == len(rows) and info["image_size"] == [64, 64] and info["kind"] == "annotated"
    per = {t["task"]: t for t in info["tasks"]}
    for r in rows:
        assert r["tasks"][0] in per[r["task_name"]]["instructions"]
    assert sum(t["frames"] for t in info["tasks"]) == info["frames"]
    assert cli.main(["info", "--dir", str(src)]) == 0
    table = capsys.readouterr().out
    assert rows[0]["task_name"] in table and "64x64" in table
    assert cli.main(["info", "--dir", str(src), "--json=true"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == info["frames"]
    assert cli.main(["info", "--dir", str(src.parent / "nothing")]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err


def test_push_uploads_the_files(annotated, monkeypatch):
    import huggingface_hub
    import huggingface_hub.repocard as repocard

    src, _ = annotated
    calls = {}

    def upload_folder(
        self,
        *,
        repo_id,
        folder_path,
        repo_type=None,
        revision=None,
        allow_patterns=None,
        ignore_patterns=None,
        **kw,
    ):
        files = sorted(str(p.relative_to(folder_path)) for p in Path(folder_path).rglob("*") if p.is_file())
        calls["upload"] = {
            "repo_id": repo_id,
            "repo_type": repo_type,
            "files": files,
            "ignore": ignore_patterns,
        }

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", lambda self, **kw: calls.setdefault("repo", kw))
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(
        huggingface_hub.HfApi, "create_tag", lambda self, *a, **kw: calls.setdefault("tag", kw)
    )
    monkeypatch.setattr(huggingface_hub.HfApi, "delete_tag", lambda self, *a, **kw: None)
    monkeypatch.setattr(repocard, "upload_file", lambda **kw: calls.setdefault("card", kw))
    monkeypatch.setattr(repocard.RepoCard, "validate", lambda self, *a, **kw: None)  # it asks the Hub
    url = push_dataset(src, "someone/limt_test", private=True)
    assert url.endswith("someone/limt_test")
    assert calls["repo"]["repo_id"] == "someone/limt_test" and calls["repo"]["private"] is True
    up = calls["upload"]
    assert up["repo_type"] == "dataset" and up["repo_id"] == "someone/limt_test"
    for f in ("meta/info.json", "meta/limt.json", "meta/stats.json", "meta/tasks.parquet"):
        assert f in up["files"]
    assert any(f.startswith("data/chunk-000/") for f in up["files"])
    assert any(f.startswith("meta/episodes/") for f in up["files"])
    assert calls["card"]["path_in_repo"] == "README.md" and calls["tag"]["tag"] == "v3.0"


def test_push_without_network_is_one_clear_line(annotated, monkeypatch, capsys):
    import huggingface_hub

    def offline(self, **kw):
        raise ConnectionError(
            "Failed to resolve 'huggingface.co' ([Errno -3] Temporary failure in name resolution)"
        )

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", offline)
    src, _ = annotated
    with pytest.raises(PushError, match="cannot reach huggingface.co"):
        push_dataset(src, "someone/x")
    assert cli.main(["push", "--dir", str(src), "--repo_id", "someone/x"]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and "push" in err
    assert cli.main(["push", "--dir", str(src), "--repo_id", "no-slash"]) == 2


def test_relabel_refuses_play_dataset(annotated, tmp_path):
    src, _ = annotated
    play = tmp_path / "fake_play"
    shutil.copytree(src, play)
    meta = json.loads((play / "meta" / "limt.json").read_text())
    meta["kind"] = "play"
    (play / "meta" / "limt.json").write_text(json.dumps(meta))
    with pytest.raises(BadInputError, match="play"):
        relabel_dataset(play, tmp_path / "x", seed=0)
    with pytest.raises(BadInputError, match="play"):
        filter_dataset(play, tmp_path / "y")
