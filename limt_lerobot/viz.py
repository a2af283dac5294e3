"""Figures: success curves of the online phase, task-switching strips / GIFs, instruction-embedding t-SNE.

All functions write a file and return its path; matplotlib runs headless (Agg).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_success_curves(history: Sequence[dict], out: str | Path, baseline: dict | None = None,
                        title: str = "LIMT online: success with validation instructions") -> Path:
    """Success rate per task and the multi-task mean against the epoch.

    ``history``: entries ``{"epoch": e, "eval": {"per_task": {task: rate}, "multi_task": rate}}`` (the loop's
    metrics history); ``baseline``: an optional ``{"per_task": ..., "multi_task": ...}`` (e.g. the random
    policy), drawn as a dashed line at its multi-task value.
    """
    plt = _plt()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = [h for h in history if h.get("eval")]
    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=110)
    if rows:
        epochs = [h["epoch"] for h in rows]
        tasks = list(rows[-1]["eval"]["per_task"])
        for t in tasks:
            ax.plot(epochs, [100 * h["eval"]["per_task"].get(t, np.nan) for h in rows], marker="o", ms=3, lw=1.2,
                    alpha=0.8, label=t)
        ax.plot(epochs, [100 * h["eval"]["multi_task"] for h in rows], color="black", lw=2.6, marker="o", ms=4,
                label="multi-task (mean)")
    if baseline is not None:
        ax.axhline(100 * baseline["multi_task"], color="grey", ls="--", lw=1.2, label="random policy (mean)")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_instruction_tsne(embeddings: np.ndarray, labels: Sequence[str], out: str | Path,
                          markers: Sequence[bool] | None = None, perplexity: float = 5.0, seed: int = 0,
                          title: str = "instruction embeddings (t-SNE)") -> Path:
    """t-SNE of instruction embeddings (N, D) coloured by task ``labels``; ``markers`` (N,) True draws a
    star (e.g. the validation instruction)."""
    from sklearn.manifold import TSNE

    plt = _plt()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    x = np.asarray(embeddings, np.float64)
    perp = min(perplexity, max(1.0, (len(x) - 1) / 3))
    y = TSNE(n_components=2, perplexity=perp, random_state=seed, init="pca").fit_transform(x)
    fig, ax = plt.subplots(figsize=(6.5, 5), dpi=110)
    names = list(dict.fromkeys(labels))
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    star = np.zeros(len(x), bool) if markers is None else np.asarray(markers, bool)
    for k, name in enumerate(names):
        sel = np.asarray([lab == name for lab in labels])
        ax.scatter(y[sel & ~star, 0], y[sel & ~star, 1], s=18, color=cmap(k), label=name)
        if (sel & star).any():
            ax.scatter(y[sel & star, 0], y[sel & star, 1], s=120, marker="*", color=cmap(k), edgecolor="black")
    ax.set_title(title, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


# ------------------------------------------------------------------------------------------------ task switching
_SCALE = 3  # 64 px frames drawn at 192 px
_GREEN, _RED = (40, 160, 60), (200, 50, 40)


def _caption(width: int, lines: Sequence[str], color) -> "Image":
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, 14 * len(lines) + 6), (255, 255, 255))
    d = ImageDraw.Draw(img)
    for i, line in enumerate(lines):
        d.text((4, 3 + 14 * i), line, fill=color if i == 0 else (30, 30, 30))
    return img


def _fit(text: str, width: int) -> str:
    n = max(8, width // 6)
    return text if len(text) <= n else text[: n - 3] + "..."


def save_switching_strip(segments: Sequence[tuple[str, str, bool, list[np.ndarray]]], out: str | Path,
                         frames_per_segment: int = 5) -> Path:
    """One row per segment (task, instruction, success): ``frames_per_segment`` frames across the segment."""
    from PIL import Image

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for task, text, ok, frames in segments:
        idx = np.linspace(0, len(frames) - 1, min(frames_per_segment, len(frames))).round().astype(int)
        tiles = [Image.fromarray(np.asarray(frames[i], np.uint8)).resize(
            (frames[i].shape[1] * _SCALE, frames[i].shape[0] * _SCALE), Image.NEAREST) for i in idx]
        w = sum(t.width for t in tiles) + 4 * (len(tiles) - 1)
        row_img = Image.new("RGB", (w, tiles[0].height), (255, 255, 255))
        x = 0
        for t in tiles:
            row_img.paste(t, (x, 0))
            x += t.width + 4
        cap = _caption(w, [f"{task}: {'success' if ok else 'failure'}", _fit(f'"{text}"', w)], _GREEN if ok else _RED)
        rows.append((cap, row_img))
    width = max(r.width for _, r in rows)
    height = sum(c.height + r.height + 6 for c, r in rows)
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    y = 0
    for cap, row_img in rows:
        sheet.paste(cap, (0, y))
        y += cap.height
        sheet.paste(row_img, (0, y))
        y += row_img.height + 6
    sheet.save(out)
    return out


def save_switching_gif(segments: Sequence[tuple[str, str, bool, list[np.ndarray]]], out: str | Path,
                       fps: int = 10) -> Path:
    """Every frame of every segment, captioned with the current task, instruction and its final outcome."""
    from PIL import Image

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    images = []
    for task, text, ok, frames in segments:
        for f in frames:
            tile = Image.fromarray(np.asarray(f, np.uint8)).resize((f.shape[1] * _SCALE, f.shape[0] * _SCALE),
                                                                   Image.NEAREST)
            cap = _caption(tile.width, [f"{task}: {'success' if ok else 'failure'}", _fit(text, tile.width)],
                           _GREEN if ok else _RED)
            img = Image.new("RGB", (tile.width, tile.height + cap.height), (255, 255, 255))
            img.paste(cap, (0, 0))
            img.paste(tile, (0, cap.height))
            images.append(img)
    images[0].save(out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return out
