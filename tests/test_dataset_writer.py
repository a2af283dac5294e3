"""The direct LeRobot v3 writer (``limt_lerobot.data.LeRobotV3Writer``) against LeRobot's own writer, its
statistics helpers, file rotation and merging of many files, and the fast npz reader.

LeRobot's writer is the reference: the same episodes written both ways must give the same info.json,
the same files, the same columns and decoded images, the same episode metadata, statistics that agree
(LeRobot's quantiles are histogram approximations and its float32 std loses digits, so those are checked
against numpy instead), and the same items through ``LeRobotDataset`` with 8-frame windows.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile

import numpy as np
import pyarrow.parquet as pq
import pytest
from dataset_helpers import data_columns, load_dataset

from dataset_tools.calvin_format import CalvinSplit, frame_path, read_frame, read_npz_fast
from dataset_tools.convert_calvin import convert_calvin, read_window
from dataset_tools.synthetic import make_synthetic_split
from limt_lerobot import data as dc
from limt_lerobot.data import EpisodeWriter, validate_dataset


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """Annotated windows of a synthetic split, plus one play-like episode with two instructions."""
    root = tmp_path_factory.mktemp("wsplit") / "training"
    make_synthetic_split(root, n_recordings=1, frames_per_recording=180, seed=5, compressed=True)
    split = CalvinSplit(root)
    split.check_windows()
    eps = [read_window(root, w, 64, (200, 200), split.scene_ranges) for w in split.windows]
    a, b = eps[0], eps[1]
    cat = lambda x, y: np.concatenate([x, y])  # noqa: E731
    eps.append(
        dataclasses.replace(
            a,
            images=cat(a.images, b.images),
            robot_obs=cat(a.robot_obs, b.robot_obs),
            scene_obs=cat(a.scene_obs, b.scene_obs),
            actions=cat(a.actions, b.actions),
            task_names=a.task_names + b.task_names,
            instructions=a.instructions + b.instructions,
            segment_start=cat(np.zeros(len(a), np.int64), np.full(len(b), len(a))),
            annotated=False,
        )
    )
    return eps


@pytest.fixture(scope="module")
def both(episodes, tmp_path_factory):
    base = tmp_path_factory.mktemp("writers")
    roots = {}
    for name, through in (("direct", False), ("lerobot", True)):
        w = EpisodeWriter(base / name, f"local/{name}", (64, 64), through_lerobot=through)
        for ep in episodes:
            w.add_episode(ep)
        w.finalize()
        roots[name] = base / name
    return roots["direct"], roots["lerobot"]


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _episode_rows(root):
    rows = []
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        rows += pq.read_table(f).to_pylist()
    return rows


def test_same_layout_info_and_columns(both):
    ours, ref = both
    assert _files(ours) == _files(ref)
    assert json.loads((ours / "meta/info.json").read_text()) == json.loads(
        (ref / "meta/info.json").read_text()
    )
    fa, fb = (r / "data/chunk-000/file-000.parquet" for r in (ours, ref))
    pa_, pb = pq.ParquetFile(fa), pq.ParquetFile(fb)
    assert pa_.schema_arrow.remove_metadata() == pb.schema_arrow.remove_metadata()
    assert pa_.metadata.num_row_groups == pb.metadata.num_row_groups  # one per episode
    ta, tb = pa_.read(), pb.read()
    from PIL import Image

    for c in ta.column_names:
        if c == dc.IMAGE_KEY:
            for x, y in zip(ta.column(c).to_pylist(), tb.column(c).to_pylist()):
                assert x["path"] == y["path"]
                np.testing.assert_array_equal(
                    np.asarray(Image.open(io.BytesIO(x["bytes"]))),
                    np.asarray(Image.open(io.BytesIO(y["bytes"]))),
                )
        else:
            assert ta.column(c).to_pylist() == tb.column(c).to_pylist(), c
    validate_dataset(ours, require_limt=False, full=True, lerobot=True)


def test_same_episode_metadata_and_stats(both, episodes):
    ours, ref = both
    ra, rb = _episode_rows(ours), _episode_rows(ref)
    assert list(ra[0]) == list(rb[0])  # same columns, same order
    quantile = tuple(dc.QUANTILES)
    for a, b in zip(ra, rb):
        for k in a:
            if k == "tasks":
                assert sorted(a[k]) == sorted(b[k])  # LeRobot lists an episode's tasks in set order
            elif not k.startswith("stats/"):
                assert a[k] == b[k], k
            elif k.startswith(f"stats/{dc.IMAGE_KEY}/") and k.endswith(("/mean", "/std")):
                # LeRobot sums 64x64 pixels per channel in float32 (off by ~1e-3); ours are exact
                np.testing.assert_allclose(
                    np.asarray(a[k], float), np.asarray(b[k], float), atol=3e-3, err_msg=k
                )
            elif k == f"stats/{dc.IMAGE_KEY}/count":
                assert a[k] == [a["length"]] and b[k] == [
                    min(a["length"], 100)
                ]  # LeRobot samples ~100 frames
            elif k.endswith(("/min", "/max", "/mean", "/count")):
                np.testing.assert_allclose(
                    np.asarray(a[k], float), np.asarray(b[k], float), rtol=1e-5, atol=1e-6, err_msg=k
                )
            elif k.endswith("/std"):
                np.testing.assert_allclose(
                    np.asarray(a[k], float), np.asarray(b[k], float), atol=5e-3, err_msg=k
                )
            else:
                assert k.endswith(quantile)
    # quantiles are numpy's (linear interpolation) of the stored values
    cols = data_columns(ours, ["action", "episode_index"])
    for e, row in enumerate(ra):
        act = cols["action"][cols["episode_index"] == e].astype(np.float64)
        for name, q in dc.QUANTILES.items():
            np.testing.assert_allclose(row[f"stats/action/{name}"], np.quantile(act, q, axis=0), rtol=1e-12)
    sa, sb = (json.loads((r / "meta/stats.json").read_text()) for r in (ours, ref))
    assert sa.keys() == sb.keys()
    for k in sa:
        for s in ("min", "max", "mean") if k == dc.IMAGE_KEY else ("min", "max", "mean", "count"):
            np.testing.assert_allclose(
                np.asarray(sa[k][s], float),
                np.asarray(sb[k][s], float),
                rtol=1e-4,
                atol=3e-3 if k == dc.IMAGE_KEY else 1e-5,
                err_msg=f"{k}/{s}",
            )


def test_lerobot_loads_the_same_items(both):
    import torch

    ours, ref = (load_dataset(r, windows=True) for r in both)
    assert len(ours) == len(ref)
    for i in (0, 17, len(ours) // 2, len(ours) - 1):
        a, b = ours[i], ref[i]
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], torch.Tensor):
                assert torch.equal(a[k], b[k]), (i, k)
            else:
                assert a[k] == b[k], (i, k)
    for key in ("observation.state", "action"):  # LeRobot's stats object (what normalisation uses)
        for s in ("mean", "min", "max"):
            np.testing.assert_allclose(ours.meta.stats[key][s], ref.meta.stats[key][s], rtol=1e-5, atol=1e-6)


def test_unfinished_writer_is_not_a_dataset(episodes, tmp_path):
    w = EpisodeWriter(tmp_path / "ds", "local/x", (64, 64))
    w.add_episode(episodes[0])
    w.abort()
    assert not (tmp_path / "ds" / "meta" / "info.json").exists()
    with pytest.raises(dc.DatasetToolError):
        validate_dataset(tmp_path / "ds", require_limt=False)
    with pytest.raises(FileExistsError):  # like LeRobotDataset.create, never writes into an existing dir
        EpisodeWriter(tmp_path / "ds", "local/x", (64, 64))


# ------------------------------------------------------------------------------------------------ statistics
def test_numeric_and_image_stats_are_exact():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(37, 5)).astype(np.float32)
    st = dc.numeric_stats(x)
    x64 = x.astype(np.float64)
    np.testing.assert_allclose(st["mean"], x64.mean(0))
    np.testing.assert_allclose(st["std"], x64.std(0))
    np.testing.assert_allclose(st["q10"], np.quantile(x64, 0.1, axis=0))
    assert st["count"].tolist() == [37] and dc.numeric_stats(np.arange(4))["min"].shape == (1,)
    imgs = rng.integers(0, 256, size=(6, 9, 7, 3), dtype=np.uint8)
    ist = dc.image_stats(imgs)
    px = imgs.reshape(-1, 3).astype(np.float64) / 255
    assert ist["mean"].shape == (3, 1, 1) and ist["count"].tolist() == [6]
    np.testing.assert_allclose(ist["mean"].ravel(), px.mean(0))
    np.testing.assert_allclose(ist["std"].ravel(), px.std(0))
    np.testing.assert_allclose(ist["min"].ravel(), px.min(0))
    np.testing.assert_allclose(ist["max"].ravel(), px.max(0))
    for name, q in dc.QUANTILES.items():
        np.testing.assert_allclose(ist[name].ravel(), np.quantile(px, q, axis=0), atol=1e-12)


def test_aggregate_stats_is_lerobots():
    from lerobot.datasets.compute_stats import aggregate_stats as lerobot_aggregate

    rng = np.random.default_rng(1)
    parts = [rng.normal(size=(n, 4)) for n in (3, 10, 7)]
    imgs = [rng.integers(0, 256, size=(n, 5, 5, 3), dtype=np.uint8) for n in (2, 4, 3)]
    stats = [
        {"v": dc.numeric_stats(p), "observation.images.x": dc.image_stats(i)} for p, i in zip(parts, imgs)
    ]
    ours, theirs = dc.aggregate_stats(stats), lerobot_aggregate(stats)
    for key in ours:
        for s in ours[key]:
            np.testing.assert_allclose(ours[key][s], theirs[key][s], rtol=1e-12, err_msg=f"{key}/{s}")
    every = np.concatenate(parts)
    np.testing.assert_allclose(ours["v"]["mean"], every.mean(0))
    np.testing.assert_allclose(ours["v"]["std"], every.std(0))
    assert ours["v"]["count"].tolist() == [20]


# ------------------------------------------------------------------------------------------------ many files
def test_small_file_limit_rotates_and_merges(tmp_path, monkeypatch):
    """With a tiny file-size limit the writer and the merge start new data files (and LeRobot, filter and
    the episode metadata all follow the rows to their files)."""
    from dataset_tools.filter import filter_dataset

    monkeypatch.setattr(dc.schema, "DATA_FILES_SIZE_MB", 0.03)
    split = tmp_path / "split"
    info = make_synthetic_split(split, 2, 160, seed=6, compressed=False, extra_keys=False)
    out = tmp_path / "out"
    convert_calvin(split, out, workers=1, shard_size=2, progress=False)
    files = sorted((out / "data").glob("*/*.parquet"))
    assert len(files) > 2
    n = len(info["windows"])
    validate_dataset(out, expect_episodes=n, full=True, lerobot=True)
    for row in _episode_rows(out):  # each episode's rows are in the file its metadata names
        f = out / dc.DATA_PATH.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        idx = pq.read_table(f, columns=["index"]).column(0).to_pylist()
        assert row["dataset_from_index"] in idx and row["dataset_to_index"] - 1 in idx
    ds = load_dataset(out, windows=True)
    cols = data_columns(out, ["observation.state"])
    for i in range(0, len(ds), 37):
        np.testing.assert_allclose(ds[i]["observation.state"][0].numpy(), cols["observation.state"][i])
    filtered = filter_dataset(out, tmp_path / "filtered", tasks=[w[3] for w in info["windows"][1::2]])
    assert 0 < filtered.episodes < n


# ------------------------------------------------------------------------------------------------ npz reader
@pytest.mark.parametrize("compressed", [True, False])
def test_fast_npz_reader_matches_numpy(tmp_path, compressed):
    rng = np.random.default_rng(2)
    arrays = {
        "rgb_static": rng.integers(0, 256, (20, 30, 3), dtype=np.uint8),
        "robot_obs": rng.normal(size=15),
        "fortran": np.asfortranarray(rng.normal(size=(4, 3))),
        "scalar": np.float32(3.5),
        "flags": np.array([True, False]),
    }
    p = tmp_path / "a.npz"
    (np.savez_compressed if compressed else np.savez)(p, **arrays)
    got = read_npz_fast(p, tuple(arrays))
    for k, v in arrays.items():
        assert got[k].dtype == np.asarray(v).dtype and got[k].shape == np.asarray(v).shape, k
        np.testing.assert_array_equal(got[k], v)
    assert read_npz_fast(p, ("rgb_static", "absent")) is None  # missing keys: numpy's reader reports them
    np.savez(tmp_path / "s.npz", text=np.array(["a", "bc"]))
    assert read_npz_fast(tmp_path / "s.npz", ("text",)) is None  # anything but plain numbers: numpy decides
    p.write_bytes(p.read_bytes()[:-40])
    assert read_npz_fast(p, ("rgb_static",)) is None  # truncated


def test_fast_reader_crc_mismatch_falls_back_to_a_clear_error(tmp_path):
    split = tmp_path / "split"
    make_synthetic_split(split, 1, 40, seed=7, compressed=False, calvin_only_window=False)
    p = frame_path(split, 3)
    with zipfile.ZipFile(p) as z:
        info = z.getinfo("robot_obs.npy")
    data = bytearray(p.read_bytes())
    data[info.header_offset + 30 + len(info.filename) + 200] ^= 0xFF  # flip a byte of robot_obs' data
    p.write_bytes(bytes(data))
    assert read_npz_fast(p, ("robot_obs",)) is None
    with pytest.raises(dc.BadInputError, match="episode_0000003.npz"):
        read_frame(split, 3)


def test_lerobots_writer_has_its_own_embedding_back_after_each_episode(both):
    """``EpisodeWriter`` uses the batched image embedding only around its ``save_episode`` calls."""
    import lerobot.datasets.dataset_writer as dw
    from lerobot.datasets import io_utils

    assert dw.embed_images is io_utils.embed_images
