"""LeRobot's per-feature statistics (``meta/stats.json`` and the episodes' ``stats/...`` columns), computed
exactly: per episode from its values, and combined over episodes as LeRobot's ``aggregate_stats`` does."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from limt_lerobot.data.schema import QUANTILES, STATS_PATH, write_json


def numeric_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature statistics of (T,) or (T, D) values: min, max, mean, std (population), count and
    the quantiles (exact, linear interpolation; LeRobot approximates them with histograms)."""
    a = np.asarray(values, np.float64)
    a = a.reshape(a.shape[0], -1)
    q = np.quantile(a, list(QUANTILES.values()), axis=0)
    out = {"min": a.min(0), "max": a.max(0), "mean": a.mean(0), "std": a.std(0),
           "count": np.array([a.shape[0]])}
    out.update({name: q[i] for i, name in enumerate(QUANTILES)})
    return out


def image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of uint8 images (T, H, W, C) in [0, 1], shaped (C, 1, 1) like LeRobot's; from
    the exact histogram of every pixel of every frame (LeRobot samples up to ~100 frames). count = T."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4:
        raise ValueError(f"images must be uint8 (T, H, W, C), got {images.dtype}{images.shape}")
    T, C = images.shape[0], images.shape[3]
    offsets = (np.arange(C, dtype=np.intp) * 256)
    hist = np.zeros(256 * C, np.int64)
    step = max(1, (1 << 20) // max(1, images[0].size))  # about 1M pixels (8 MB of indices) at a time
    for s in range(0, T, step):
        idx = images[s:s + step].reshape(-1, C).astype(np.intp)
        idx += offsets
        hist += np.bincount(idx.ravel(), minlength=256 * C)
    hist = hist.reshape(C, 256)
    levels = np.arange(256, dtype=np.float64)
    n = hist.sum(1).astype(np.float64)
    mean = hist @ levels / n
    std = np.sqrt(np.maximum(hist @ (levels**2) / n - mean**2, 0.0))
    present = hist > 0
    mn = present.argmax(1).astype(np.float64)
    mx = 255.0 - present[:, ::-1].argmax(1)
    cum = np.cumsum(hist, axis=1)
    out = {"min": mn, "max": mx, "mean": mean, "std": std}
    for name, q in QUANTILES.items():
        vals = np.empty(C)
        for c in range(C):
            pos = q * (n[c] - 1)
            lo = int(np.floor(pos))
            v = np.searchsorted(cum[c], [lo, min(lo + 1, n[c] - 1)], side="right").astype(np.float64)
            vals[c] = v[0] + (pos - lo) * (v[1] - v[0])
        out[name] = vals
    out = {k: (v / 255.0).reshape(C, 1, 1) for k, v in out.items()}
    out["count"] = np.array([T])
    return out


def aggregate_stats(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Statistics of the union of the data behind ``stats_list``, combined as LeRobot's ``aggregate_stats``
    does: count-weighted means and quantiles, the parallel variance formula, min of mins, max of maxes."""
    keys: dict[str, None] = {}
    for st in stats_list:
        keys.update(dict.fromkeys(st))
    out = {}
    for key in keys:
        parts = [st[key] for st in stats_list if key in st]
        counts = np.stack([np.asarray(p["count"], np.float64) for p in parts])  # (n, 1)
        means = np.stack([np.asarray(p["mean"], np.float64) for p in parts])
        w = counts.reshape(counts.shape[0], *([1] * (means.ndim - 1)))
        total = counts.sum(0)
        tw = w.sum(0)
        mean = (means * w).sum(0) / tw
        stds = np.stack([np.asarray(p["std"], np.float64) for p in parts])
        var = ((stds ** 2 + (means - mean) ** 2) * w).sum(0) / tw
        agg = {"min": np.min(np.stack([np.asarray(p["min"], np.float64) for p in parts]), 0),
               "max": np.max(np.stack([np.asarray(p["max"], np.float64) for p in parts]), 0),
               "mean": mean, "std": np.sqrt(var), "count": total.astype(np.int64)}
        for q in QUANTILES:
            if all(q in p for p in parts):
                agg[q] = (np.stack([np.asarray(p[q], np.float64) for p in parts]) * w).sum(0) / tw
        out[key] = agg
    return out


def stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


def read_stats(root: Path) -> dict[str, dict[str, np.ndarray]] | None:
    """``meta/stats.json`` as arrays (what LeRobot's ``load_stats`` gives), None if absent."""
    path = Path(root) / STATS_PATH
    if not path.is_file():
        return None
    raw = json.loads(path.read_text())
    return {k: {s: np.atleast_1d(np.asarray(v)) for s, v in st.items()} for k, st in raw.items()}


def write_stats(stats: dict[str, dict[str, np.ndarray]], root: Path) -> None:
    write_json(Path(root) / STATS_PATH, stats_to_json(stats))
