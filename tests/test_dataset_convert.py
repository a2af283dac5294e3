"""convert-calvin: a CALVIN-format directory (play-table rollouts, and synthetic ones) to LeRobot v3.

Checks episodes, instructions, task names, rewards and images against the source files, LeRobot
loading (plain and with 8-frame windows), the validation split, native size and block reordering,
every bad-input case (clear error naming the file, ``--out`` untouched), and kill-and-resume.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from dataset_helpers import data_columns, hidden_siblings, load_dataset, source_window, tree_snapshot

from dataset_tools import convert_calvin as cc
from dataset_tools.calvin_format import ANN_FILE, frame_path, write_frame, write_split_meta
from dataset_tools.synthetic import make_synthetic_split
from limt_lerobot.data import BadInputError, OutputExistsError, resize_image, validate_dataset
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.registry import ALL_TASKS, get_task, task_index
from limt_lerobot.tasks.rewards import episode_rewards

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def playtable_split(tmp_path_factory):
    """Play-table rollouts written in CALVIN's raw format, annotated with the registry's success rules,
    plus one window of a CALVIN-only task (decided by its annotation alone)."""
    from dataset_tools.record_play import export_calvin_split

    root = tmp_path_factory.mktemp("calvin_pt") / "training"
    info = export_calvin_split(root, sequences=2, sequence_length=150, seed=1, image_size=96)
    windows = list(info["windows"]) + [(100, 139, "stack the blocks on top of each other", "stack_block")]
    write_split_meta(root, info["recordings"], windows)
    assert len(windows) >= 3, windows
    return root, windows


@pytest.fixture(scope="module")
def converted(playtable_split, tmp_path_factory):
    split, windows = playtable_split
    out = tmp_path_factory.mktemp("conv") / "calvin64"
    summary = cc.convert_calvin(split, out, workers=1, shard_size=2, progress=False)  # several shards: merged
    return out, windows, summary


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "training"
    info = make_synthetic_split(root, n_recordings=1, frames_per_recording=150, seed=2, compressed=False)
    return root, info["windows"]


def _copy(split, tmp_path) -> Path:
    dst = tmp_path / "split"
    shutil.copytree(split, dst)
    return dst


# ------------------------------------------------------------------------------------------------ content
def test_convert_matches_source(converted):
    out, windows, summary = converted
    ds = load_dataset(out)
    assert ds.meta.total_episodes == len(windows) == summary.episodes
    assert ds.meta.total_frames == sum(e - s + 1 for s, e, _, _ in windows) == len(ds)
    cols = data_columns(
        out,
        [
            "episode_index",
            "observation.task_id",
            "next.reward",
            "next.done",
            "next.success",
            "observation.state",
            "observation.robot_obs",
            "observation.scene_state",
            "action",
        ],
    )
    for e, (start, end, text, task) in enumerate(windows):
        ep = ds.meta.episodes[e]
        assert list(ep["tasks"]) == [text]
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        assert hi - lo == end - start + 1
        assert ds[lo]["task"] == text
        assert set(cols["observation.task_id"][lo:hi].tolist()) == {task_index(task)}
        assert cols["next.done"][lo:hi].tolist() == [False] * (hi - lo - 1) + [True]
        assert bool(cols["next.success"][hi - 1])


def test_convert_arrays_images_rewards(converted, playtable_split):
    out, windows, _ = converted
    split, _ = playtable_split
    ds = load_dataset(out)
    cols = data_columns(
        out,
        [
            "next.reward",
            "observation.state",
            "observation.robot_obs",
            "observation.scene_state",
            "action",
            "next.success",
        ],
    )
    for e, (start, end, _, task) in enumerate(windows):
        src = source_window(split, start, end)
        lo, hi = ds.meta.episodes[e]["dataset_from_index"], ds.meta.episodes[e]["dataset_to_index"]
        np.testing.assert_allclose(cols["observation.robot_obs"][lo:hi], src["robot_obs"].astype(np.float32))
        np.testing.assert_allclose(
            cols["observation.state"][lo:hi], src["robot_obs"][:, :7].astype(np.float32)
        )
        np.testing.assert_allclose(
            cols["observation.scene_state"][lo:hi], src["scene_obs"].astype(np.float32)
        )
        act = src["rel_actions"].astype(np.float32)
        np.testing.assert_allclose(cols["action"][lo:hi, :6], act[:, :6])
        assert set(np.unique(cols["action"][lo:hi, 6]).tolist()) <= {-1.0, 1.0}
        np.testing.assert_array_equal(cols["action"][lo:hi, 6], np.where(act[:, 6] >= 0, 1.0, -1.0))
        # the registry's reward with CALVIN D's positions, r_t from (state t+1, state t); the last frame uses itself
        want = episode_rewards(task, src["robot_obs"][:, :7], src["scene_obs"], geometry="calvin_d")
        np.testing.assert_allclose(cols["next.reward"][lo:hi], want, rtol=1e-5, atol=1e-5)
        if task in (
            "open_drawer",
            "turn_on_led",
            "move_slider_left",
        ):  # the play table's positions differ there
            other = episode_rewards(task, src["robot_obs"][:, :7], src["scene_obs"])
            assert np.abs(other - want).max() > 0.01
        # success from the registry's rule, measured from the window start (CALVIN-only tasks: annotation)
        succ = cols["next.success"][lo:hi]
        if task != "stack_block":
            nxt = np.concatenate([src["scene_obs"][1:], src["scene_obs"][-1:]])
            rule = get_task(task).success_batch(np.repeat(src["scene_obs"][:1], len(nxt), 0), nxt)
            rule[-1] = True
            np.testing.assert_array_equal(succ, rule)
        else:
            assert succ.tolist() == [False] * (hi - lo - 1) + [True]
        for t in (0, (hi - lo) // 2, hi - lo - 1):  # images: area-resized source frames, exactly
            img = ds[lo + t]["observation.images.static"]
            assert tuple(img.shape) == (3, 64, 64)
            got = np.round(img.numpy() * 255).astype(np.uint8).transpose(1, 2, 0)
            np.testing.assert_array_equal(got, resize_image(src["rgb_static"][t], 64))


def test_convert_metadata_and_windows(converted):
    out, windows, _ = converted
    meta = json.loads((out / "meta" / "limt.json").read_text())
    assert meta["kind"] == "annotated" and meta["task_names"] == list(ALL_TASKS)
    assert meta["image_size"] == [64, 64] and meta["fps"] == 30 and meta["source"]["type"] == "calvin"
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 30 and info["features"]["observation.task_id"]["dtype"] == "int64"
    assert info["features"]["observation.images.static"]["dtype"] == "image"
    ds = load_dataset(out, windows=True)
    item = ds[0]
    assert tuple(item["observation.images.static"].shape) == (8, 3, 64, 64)
    assert tuple(item["action"].shape) == (8, 7) and tuple(item["observation.state"].shape) == (8, 7)
    assert item["action_is_pad"].sum() == 0
    last = ds.meta.episodes[0]["dataset_to_index"] - 1
    assert item["observation.task_id"].dtype.is_floating_point is False
    assert ds[last]["action_is_pad"].sum() == 7  # windows stay inside their episode
    assert hidden_siblings(out) == []  # no temporary or shard directories left beside --out


def test_validation_split_native_size_and_scene_a(tmp_path):
    """The validation split keeps CALVIN's validation instructions; native size; scene A block order."""
    split = tmp_path / "validation"
    info = make_synthetic_split(
        split,
        1,
        150,
        seed=3,
        instruction_set="val",
        compressed=False,
        scene_info={"calvin_scene_A": [0, 149]},
    )
    out = tmp_path / "val_native"
    cc.convert_calvin(split, out, image_size="native", progress=False)
    ds = load_dataset(out)
    assert [ds.meta.episodes[e]["tasks"][0] for e in range(ds.meta.total_episodes)] == [
        w[2] for w in info["windows"]
    ]
    for _, _, text, task in info["windows"]:
        if task != "stack_block":
            assert text == get_task(task).val_instruction
    assert tuple(ds[0]["observation.images.static"].shape) == (3, 200, 200)
    start, end = info["windows"][0][:2]
    src = source_window(split, start, end)["scene_obs"]
    got = data_columns(out, ["observation.scene_state"])["observation.scene_state"][: end - start + 1]
    # scene A stores pink, blue, red; the dataset has scene D's red, blue, pink
    np.testing.assert_allclose(got[:, S.BLOCK_SLICES["red"]], src[:, 18:24].astype(np.float32))
    np.testing.assert_allclose(got[:, S.BLOCK_SLICES["blue"]], src[:, 12:18].astype(np.float32))
    np.testing.assert_allclose(got[:, S.BLOCK_SLICES["pink"]], src[:, 6:12].astype(np.float32))
    meta = json.loads((out / "meta" / "limt.json").read_text())
    assert meta["image_size"] == [200, 200]
    # the split is marked as CALVIN's validation split, and policies refuse to train on it unless asked to
    assert meta["source"]["calvin_split"] == "validation" and meta["reward_geometry"] == "calvin_d"
    from factories import tiny_config

    from lerobot_policy_limt.modeling_limt import LIMTPolicy

    cfg = tiny_config()
    assert cfg.reward_geometry == "playtable"
    with pytest.raises(BadInputError, match="validation split.*allow_validation_data=true"):
        LIMTPolicy(cfg, dataset_meta=ds.meta)
    cfg = tiny_config(allow_validation_data=True)
    LIMTPolicy(cfg, dataset_meta=ds.meta)
    assert cfg.reward_geometry == "calvin_d"  # the policy's own rewards take the dataset's geometry


def test_scene_a_label_warns_loudly_and_says_how_to_force_d(tmp_path, capsys):
    split = tmp_path / "training"
    make_synthetic_split(split, 1, 100, seed=4, compressed=False, scene_info={"calvin_scene_A": [0, 99]})
    cc.convert_calvin(split, tmp_path / "as_a", progress=False)
    err = capsys.readouterr().err
    assert "WARNING" in err and "calvin_scene_A" in err and "--scene=D" in err and "mees/calvin#40" in err
    cc.convert_calvin(split, tmp_path / "as_d", scene="D", progress=False)
    assert "WARNING" not in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ bad input
def _expect_error(split, out, *needles, **kw):
    with pytest.raises(BadInputError) as err:
        cc.convert_calvin(split, out, progress=False, **kw)
    msg = str(err.value)
    for n in needles:
        assert n in msg, msg
    assert not out.exists()
    return msg


def test_missing_frame_file(tiny_split, tmp_path):
    split = _copy(tiny_split[0], tmp_path)
    start, end = tiny_split[1][1][:2]
    frame_path(split, start).unlink()
    _expect_error(split, tmp_path / "out", f"episode_{start:07d}.npz", "window 1")


def test_truncated_frame_mid_window(tiny_split, tmp_path):
    split = _copy(tiny_split[0], tmp_path)
    start, end = tiny_split[1][0][:2]
    mid = (start + end) // 2
    p = frame_path(split, mid)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    msg = _expect_error(split, tmp_path / "out", f"episode_{mid:07d}.npz", "window 0", f"frame {mid}")
    assert "truncated or corrupt" in msg


def test_wrong_shapes(tiny_split, tmp_path):
    split = _copy(tiny_split[0], tmp_path)
    start, end = tiny_split[1][0][:2]
    with np.load(frame_path(split, end)) as z:
        arrays = {k: z[k] for k in z.files}
    write_frame(
        split, end, arrays["rgb_static"], arrays["rel_actions"], arrays["robot_obs"][:14], arrays["scene_obs"]
    )
    _expect_error(split, tmp_path / "out", f"episode_{end:07d}.npz", "robot_obs", "(15,)")
    write_frame(
        split,
        end,
        arrays["rgb_static"][:100],
        arrays["rel_actions"],
        arrays["robot_obs"],
        arrays["scene_obs"],
    )
    _expect_error(split, tmp_path / "out2", f"episode_{end:07d}.npz", "rgb_static")


def test_missing_annotations(tiny_split, tmp_path):
    split = _copy(tiny_split[0], tmp_path)
    (split / ANN_FILE).unlink()
    _expect_error(split, tmp_path / "out", "auto_lang_ann.npy", "missing")


def test_annotation_pickle_that_imports(tiny_split, tmp_path):
    split = _copy(tiny_split[0], tmp_path)
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    arr = np.empty((), dtype=object)
    arr[()] = {
        "language": {"ann": ["x"], "task": ["open_drawer"]},
        "info": {"indx": [(0, 10)]},
        "evil": Evil(),
    }
    np.save(split / ANN_FILE, arr, allow_pickle=True)  # a pickle that calls os.system when loaded
    msg = _expect_error(split, tmp_path / "out", "auto_lang_ann.npy", "refused")
    assert "system" in msg
    assert not marker.exists()


def test_unknown_task_name(tiny_split, tmp_path):
    split = _copy(tiny_split[0], tmp_path)
    windows = [tuple(w) for w in tiny_split[1]]
    windows[1] = (*windows[1][:3], "juggle_blocks")
    write_split_meta(split, [(0, 149)], windows)
    _expect_error(split, tmp_path / "out", "auto_lang_ann.npy", "window 1", "juggle_blocks")


def test_existing_out_untouched(tiny_split, tmp_path, converted):
    out = tmp_path / "existing"
    shutil.copytree(converted[0], out)
    before = tree_snapshot(out)
    with pytest.raises(OutputExistsError):
        cc.convert_calvin(tiny_split[0], out, progress=False)
    split = _copy(tiny_split[0], tmp_path)
    start, end = tiny_split[1][1][:2]
    p = frame_path(split, end - 1)
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(BadInputError):  # a failing run with --overwrite leaves the old dataset as it was
        cc.convert_calvin(split, out, overwrite=True, progress=False)
    assert tree_snapshot(out) == before
    validate_dataset(out)


# ------------------------------------------------------------------------------------------------ kill and resume
def test_kill_and_resume(tmp_path, monkeypatch):
    split = tmp_path / "big"
    info = make_synthetic_split(split, 2, 300, seed=4, image_pool=40, extra_keys=False, compressed=False)
    n = len(info["windows"])
    assert n >= 6
    out = tmp_path / "resumed"
    parts = tmp_path / ".resumed.parts"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [
        sys.executable,
        "-m",
        "dataset_tools.cli",
        "convert-calvin",
        "--src",
        str(split),
        "--out",
        str(out),
        "--workers",
        "2",
        "--shard_size",
        "1",
        "--image_size",
        "native",
        "--progress=false",
    ]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            if len(list(parts.glob("shard-*.done.json"))) >= 1:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI, its forkserver and its workers
    finally:
        proc.wait(timeout=30)
    assert not out.exists()  # a killed run leaves nothing that looks like a dataset at --out
    done = len(list(parts.glob("shard-*.done.json")))
    assert 1 <= done < n

    calls = []
    real = cc.convert_shard

    def counting(spec, dirs, progress):
        calls.append(spec["windows"][0][0])
        return real(spec, dirs, progress)

    monkeypatch.setattr(cc, "convert_shard", counting)
    summary = cc.convert_calvin(split, out, image_size="native", workers=1, shard_size=1, progress=False)
    assert len(calls) == n - done  # finished shards were skipped
    assert summary.episodes == n
    validate_dataset(out, expect_episodes=n, full=True)
    ds = load_dataset(out)
    assert [ds.meta.episodes[e]["tasks"][0] for e in range(n)] == [w[2] for w in info["windows"]]
    assert not parts.exists() and hidden_siblings(out) == []


def test_fast_merge_matches_lerobot_aggregate(tiny_split, tmp_path):
    """Merging image shards by copying row groups gives what LeRobot's aggregate_datasets gives (both pack
    the shards' small data files into one)."""
    import dataclasses

    import pyarrow.parquet as pq
    from lerobot.datasets.aggregate import aggregate_datasets

    from dataset_tools.calvin_format import CalvinSplit
    from dataset_tools.shard_merge import concat_image_shards
    from limt_lerobot.data import scratch_hf_cache

    split = CalvinSplit(tiny_split[0])
    shards = []
    for i, ws in enumerate([split.windows[:1], split.windows[1:]]):
        spec = {
            "src": str(split.root),
            "windows": [dataclasses.astuple(w) for w in ws],
            "size": 64,
            "native_hw": (200, 200),
            "image_hw": (64, 64),
            "video": False,
            "scene_ranges": split.scene_ranges,
            "repo_id": "local/s",
        }
        shards.append(tmp_path / f"shard{i}")
        cc.convert_shard(spec, {"": shards[-1]}, lambda n: None)
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    concat_image_shards(shards, ours)
    with scratch_hf_cache(tmp_path / "cache"):
        aggregate_datasets(["local/s0", "local/s1"], "local/agg", roots=shards, aggr_root=theirs)
    cols = [
        "index",
        "episode_index",
        "frame_index",
        "task_index",
        "timestamp",
        "observation.task_id",
        "next.reward",
        "next.success",
        "next.done",
        "observation.state",
        "observation.scene_state",
        "action",
    ]
    a, b = data_columns(ours, cols), data_columns(theirs, cols)
    for c in cols:
        np.testing.assert_array_equal(a[c], b[c], err_msg=c)

    def images(root):
        return [
            x["bytes"]
            for f in sorted((root / "data").glob("*/*.parquet"))
            for x in pq.read_table(f, columns=["observation.images.static"]).column(0).to_pylist()
        ]

    assert images(ours) == images(theirs)

    def episodes(root):
        rows = []
        for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
            rows += pq.read_table(f).to_pylist()
        return [{k: v for k, v in r.items() if not k.startswith("meta/episodes/")} for r in rows]

    assert episodes(ours) == episodes(theirs)
    ia, ib = (json.loads((r / "meta" / "info.json").read_text()) for r in (ours, theirs))
    assert {k: ia[k] for k in ("total_episodes", "total_frames", "total_tasks", "splits", "features")} == {
        k: ib[k] for k in ("total_episodes", "total_frames", "total_tasks", "splits", "features")
    }
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (ours, theirs))
    assert sa.keys() == sb.keys()
    for k in sa:
        for stat in sa[k]:
            np.testing.assert_allclose(
                np.asarray(sa[k][stat], float), np.asarray(sb[k][stat], float), rtol=1e-6
            )
    assert len(load_dataset(ours)) == len(load_dataset(theirs))


def test_window_one_past_recording_end_is_shortened(tiny_split, tmp_path):
    """CALVIN stores (start, start + length); read as inclusive it may reach one frame past its recording."""
    split = _copy(tiny_split[0], tmp_path)
    windows = [tuple(w) for w in tiny_split[1]]
    s, e, text, task = windows[-1]
    assert e == 149
    windows[-1] = (s, e + 1, text, task)
    write_split_meta(split, [(0, 149)], windows)
    out = tmp_path / "out"
    cc.convert_calvin(split, out, progress=False)
    ds = load_dataset(out)
    assert ds.meta.episodes[len(windows) - 1]["length"] == e - s + 1
    assert json.loads((out / "meta" / "limt.json").read_text())["windows_shortened_at_recording_end"] == 1
    windows[-1] = (s, e + 5, text, task)
    write_split_meta(split, [(0, 149)], windows)
    _expect_error(
        split, tmp_path / "out2", "ep_start_end_ids.npy", f"window {len(windows) - 1}", "recording boundary"
    )
