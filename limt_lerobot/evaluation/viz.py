"""Figures: success curves of the online phase (one run, or methods x seeds), task-switching strips / GIFs,
instruction-embedding t-SNE, imagined trajectories.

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


def plot_success_curves(
    history: Sequence[dict],
    out: str | Path,
    baseline: dict | None = None,
    title: str = "LIMT online: success with validation instructions",
) -> Path:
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
            ax.plot(
                epochs,
                [100 * h["eval"]["per_task"].get(t, np.nan) for h in rows],
                marker="o",
                ms=3,
                lw=1.2,
                alpha=0.8,
                label=t,
            )
        ax.plot(
            epochs,
            [100 * h["eval"]["multi_task"] for h in rows],
            color="black",
            lw=2.6,
            marker="o",
            ms=4,
            label="multi-task (mean)",
        )
    if baseline is not None:
        ax.axhline(100 * baseline["multi_task"], color="grey", ls="--", lw=1.2, label="random policy (mean)")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def tsne_2d(x: np.ndarray, perplexity: float = 5.0, seed: int = 0, iterations: int = 750) -> np.ndarray:
    """2-d t-SNE of (N, D) points: scikit-learn's when it is installed, else ``_tsne_numpy`` (exact, small N)."""
    x = np.asarray(x, np.float64)
    perp = min(perplexity, max(1.0, (len(x) - 1) / 3))
    try:
        from sklearn.manifold import TSNE
    except ImportError:
        return _tsne_numpy(x, perp, seed, iterations)
    return TSNE(n_components=2, perplexity=perp, random_state=seed, init="pca").fit_transform(x)


def _tsne_numpy(x: np.ndarray, perplexity: float, seed: int = 0, iterations: int = 750) -> np.ndarray:
    """Exact t-SNE (van der Maaten & Hinton 2008): binary-searched Gaussian affinities at ``perplexity``,
    symmetrised; Student-t similarities in 2-d; gradient descent with momentum and early exaggeration."""
    n = len(x)
    d2 = np.square(x[:, None] - x[None]).sum(-1)
    p = np.zeros((n, n))
    target = np.log(perplexity)
    for i in range(n):
        lo, hi, beta = 0.0, np.inf, 1.0
        di = np.delete(d2[i], i)
        for _ in range(64):  # beta = 1 / (2 sigma^2) such that the row's entropy is log(perplexity)
            w = np.exp(-(di - di.min()) * beta)
            row = w / w.sum()
            h = -(row * np.log(np.maximum(row, 1e-12))).sum()
            if abs(h - target) < 1e-5:
                break
            if h > target:
                lo, beta = beta, beta * 2 if hi == np.inf else (beta + hi) / 2
            else:
                hi, beta = beta, (beta + lo) / 2
        p[i, np.arange(n) != i] = row
    p = np.maximum((p + p.T) / (2 * n), 1e-12)
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 1e-4, (n, 2))
    vel = np.zeros_like(y)
    for it in range(iterations):
        num = 1.0 / (1.0 + np.square(y[:, None] - y[None]).sum(-1))
        np.fill_diagonal(num, 0.0)
        q = np.maximum(num / num.sum(), 1e-12)
        pe = p * (12.0 if it < 100 else 1.0)
        grad = 4.0 * (((pe - q) * num)[:, :, None] * (y[:, None] - y[None])).sum(1)
        vel = (0.5 if it < 250 else 0.8) * vel - 100.0 * grad
        y = y + vel
        y -= y.mean(0)
    return y


_SPLIT_MARKERS = {  # instruction set -> (marker, size, legend)
    "train": ("o", 22, "training instruction"),
    "val": ("^", 90, "validation instruction"),
    "dev": ("^", 90, "development instruction"),
    "test": ("s", 70, "test instruction"),
}


def plot_instruction_tsne(
    embeddings: np.ndarray,
    labels: Sequence[str],
    out: str | Path,
    markers: Sequence[bool] | None = None,
    perplexity: float = 5.0,
    seed: int = 0,
    title: str = "instruction embeddings (t-SNE)",
    splits: Sequence[str] | None = None,
) -> Path:
    """t-SNE of instruction embeddings (N, D) coloured by task ``labels``. ``splits`` (N,) names each one's
    instruction set (``train`` circles, ``dev`` / ``val`` triangles, ``test`` squares); ``markers`` (N,) is the
    older two-set form, True marking a held-out (validation) instruction (the paper's figure)."""
    if splits is None:
        splits = [
            "val" if h else "train" for h in (markers if markers is not None else [False] * len(labels))
        ]
    if len(splits) != len(labels):
        raise ValueError(f"splits has {len(splits)} entries for {len(labels)} labels")
    unknown = set(splits) - set(_SPLIT_MARKERS)
    if unknown:
        raise ValueError(f"unknown instruction sets {sorted(unknown)}; known: {sorted(_SPLIT_MARKERS)}")
    plt = _plt()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    y = tsne_2d(embeddings, perplexity, seed)
    fig, ax = plt.subplots(figsize=(6.5, 5), dpi=110)
    names = list(dict.fromkeys(labels))
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    split_of = np.asarray(splits)
    for k, name in enumerate(names):
        sel = np.asarray([lab == name for lab in labels])
        ax.scatter([], [], s=22, marker="o", color=cmap(k), label=name)  # one legend entry per task
        for split, (marker, size, _) in _SPLIT_MARKERS.items():
            pick = sel & (split_of == split)
            if pick.any():
                edge = None if split == "train" else "black"
                ax.scatter(y[pick, 0], y[pick, 1], s=size, marker=marker, color=cmap(k), edgecolor=edge)
    if set(splits) != {"train"}:
        for split, (marker, size, legend) in _SPLIT_MARKERS.items():
            if split in set(splits):
                edge = None if split == "train" else "black"
                ax.scatter([], [], s=size, marker=marker, color="grey", edgecolor=edge, label=legend)
    ax.set_title(title, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_method_curves(
    curves: dict[str, dict[str, list]],
    tasks: Sequence[str],
    out: str | Path,
    baseline: dict | None = None,
    title: str = "success with the validation instructions",
    x: str = "epochs",
) -> Path:
    """Success per task (one panel each, plus the multi-task mean), one line per method, over ``x``: ``epochs``
    or ``env_steps`` (a curve without env steps falls back to its epochs).

    ``curves[method] = {"epochs": [e...], "env_steps": [n...], "mean": {task or "multi_task": [rate...]},
    "std": {...}}`` (rates in [0, 1], mean and std over seeds; std drawn as a band); ``baseline``: per-task
    rates of a random policy.
    """
    if x not in ("epochs", "env_steps"):
        raise ValueError(f"x must be 'epochs' or 'env_steps', got {x!r}")
    on_steps = x == "env_steps" and all(c.get("env_steps") for c in curves.values() if c["epochs"])
    plt = _plt()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    panels = [*tasks, "multi_task"]
    cols = min(4, len(panels))
    rows = int(np.ceil(len(panels) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), dpi=110, squeeze=False)
    cmap = plt.get_cmap("tab10")
    for i, panel in enumerate(panels):
        ax = axes[i // cols, i % cols]
        for k, (method, c) in enumerate(curves.items()):
            if panel not in c["mean"] or not c["epochs"]:
                continue
            xs = np.asarray(c["env_steps"] if on_steps else c["epochs"])
            m = 100 * np.asarray(c["mean"][panel], float)
            sd = 100 * np.asarray(c["std"].get(panel, np.zeros_like(m)), float)
            ax.plot(xs, m, marker="o", ms=2.5, lw=1.4, color=cmap(k % 10), label=method)
            ax.fill_between(xs, m - sd, m + sd, color=cmap(k % 10), alpha=0.15, lw=0)
        if baseline is not None:
            v = (
                baseline.get("multi_task")
                if panel == "multi_task"
                else baseline.get("per_task", {}).get(panel)
            )
            if v is not None:
                ax.axhline(100 * v, color="grey", ls="--", lw=1.0, label="random policy")
        ax.set_title("multi-task (mean)" if panel == "multi_task" else panel, fontsize=9)
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.set_xlabel("env steps" if on_steps else "epoch", fontsize=8)
        ax.set_ylabel("success (%)", fontsize=8)
        ax.tick_params(labelsize=7)
    for j in range(len(panels), rows * cols):
        axes[j // cols, j % cols].axis("off")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        fontsize=8,
        loc="lower center",
        ncol=min(6, max(1, len(labels))),
        bbox_to_anchor=(0.5, 0.0),
    )
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 0.96))
    fig.savefig(out)
    plt.close(fig)
    return out


def save_imagined_rows(
    rows: Sequence[tuple[str, Sequence[np.ndarray], Sequence[float] | None]],
    out: str | Path,
    title: str = "imagined trajectories (decoded by the tokenizer)",
) -> Path:
    """One row per trajectory: ``(label, frames (H, W, 3) uint8 or float in [0, 1], rewards or None)``; the first
    frame is the real start, the others the world model's imagination decoded to images."""
    plt = _plt()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n, t = len(rows), max(len(r[1]) for r in rows)
    fig, axes = plt.subplots(n, t, figsize=(max(1.25 * t, 6.0), 1.45 * n + 0.5), dpi=110, squeeze=False)
    for i, (label, frames, rewards) in enumerate(rows):
        for j in range(t):
            ax = axes[i, j]
            ax.set_xticks([]), ax.set_yticks([])
            if j >= len(frames):
                ax.axis("off")
                continue
            img = np.asarray(frames[j])
            ax.imshow(img if img.dtype == np.uint8 else np.clip(img, 0, 1))
            if j == 0:
                ax.set_ylabel(label, fontsize=6)
                ax.set_title("real start", fontsize=6)
            elif rewards is not None and j - 1 < len(rewards):
                ax.set_title(f"t={j}  r={rewards[j - 1]:.2f}", fontsize=6)
    fig.suptitle(title, fontsize=7, wrap=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


# ------------------------------------------------------------------------------------------------ task switching
_SCALE = 3  # 64 px frames drawn at 192 px
_GREEN, _RED = (40, 160, 60), (200, 50, 40)


def _caption(width: int, lines: Sequence[str], color) -> "Image.Image":  # noqa: F821 (PIL is imported inside)
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, 14 * len(lines) + 6), (255, 255, 255))
    d = ImageDraw.Draw(img)
    for i, line in enumerate(lines):
        d.text((4, 3 + 14 * i), line, fill=color if i == 0 else (30, 30, 30))
    return img


def _fit(text: str, width: int) -> str:
    n = max(8, width // 6)
    return text if len(text) <= n else text[: n - 3] + "..."


def save_switching_strip(
    segments: Sequence[tuple[str, str, bool, list[np.ndarray]]], out: str | Path, frames_per_segment: int = 5
) -> Path:
    """One row per segment (task, instruction, success): ``frames_per_segment`` frames across the segment."""
    from PIL import Image

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for task, text, ok, frames in segments:
        idx = np.linspace(0, len(frames) - 1, min(frames_per_segment, len(frames))).round().astype(int)
        tiles = [
            Image.fromarray(np.asarray(frames[i], np.uint8)).resize(
                (frames[i].shape[1] * _SCALE, frames[i].shape[0] * _SCALE), Image.NEAREST
            )
            for i in idx
        ]
        w = sum(t.width for t in tiles) + 4 * (len(tiles) - 1)
        row_img = Image.new("RGB", (w, tiles[0].height), (255, 255, 255))
        x = 0
        for t in tiles:
            row_img.paste(t, (x, 0))
            x += t.width + 4
        cap = _caption(
            w, [f"{task}: {'success' if ok else 'failure'}", _fit(f'"{text}"', w)], _GREEN if ok else _RED
        )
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


def save_switching_gif(
    segments: Sequence[tuple[str, str, bool, list[np.ndarray]]], out: str | Path, fps: int = 10
) -> Path:
    """Every frame of every segment, captioned with the current task, instruction and its final outcome."""
    from PIL import Image

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    images = []
    for task, text, ok, frames in segments:
        for f in frames:
            tile = Image.fromarray(np.asarray(f, np.uint8)).resize(
                (f.shape[1] * _SCALE, f.shape[0] * _SCALE), Image.NEAREST
            )
            cap = _caption(
                tile.width,
                [f"{task}: {'success' if ok else 'failure'}", _fit(text, tile.width)],
                _GREEN if ok else _RED,
            )
            img = Image.new("RGB", (tile.width, tile.height + cap.height), (255, 255, 255))
            img.paste(cap, (0, 0))
            img.paste(tile, (0, cap.height))
            images.append(img)
    images[0].save(out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return out


def plot_per_task_bars(
    table: dict[str, dict],
    tasks: Sequence[str],
    out: str | Path,
    baseline: dict | None = None,
    title: str = "final success per task",
) -> Path:
    """Grouped bars: per task and for the multi-task mean, one bar per method (mean over seeds, error bar the
    std). ``table[method] = {"per_task": {task: {"mean", "std"}}, "multi_task": {"mean", "std"}}``;
    ``baseline``: the random policy's row in the same form, drawn as a grey tick per group."""
    plt = _plt()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    groups = [*tasks, "multi_task"]
    methods = list(table)
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(groups)), 3.6), dpi=110)
    cmap = plt.get_cmap("tab10")
    pos = np.arange(len(groups))

    def cell(row, g):
        return (
            row["multi_task"] if g == "multi_task" else row["per_task"].get(g, {"mean": np.nan, "std": 0.0})
        )

    for k, name in enumerate(methods):
        m = [100 * cell(table[name], g)["mean"] for g in groups]
        sd = [100 * cell(table[name], g)["std"] for g in groups]
        ax.bar(
            pos + (k - (len(methods) - 1) / 2) * width,
            m,
            width,
            yerr=sd,
            capsize=2,
            color=cmap(k % 10),
            label=name,
            error_kw={"lw": 0.8},
        )
    if baseline is not None:
        for i, g in enumerate(groups):
            ax.hlines(
                100 * cell(baseline, g)["mean"],
                i - 0.4,
                i + 0.4,
                colors="grey",
                linestyles="--",
                lw=1.0,
                label="random policy" if i == 0 else None,
            )
    ax.set_xticks(
        pos,
        ["multi-task" if g == "multi_task" else g.replace("_", " ") for g in groups],
        fontsize=7,
        rotation=20,
    )
    ax.set_ylabel("success (%)", fontsize=8)
    ax.set_ylim(0, 103)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=min(5, len(methods) + 1), loc="upper left")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
