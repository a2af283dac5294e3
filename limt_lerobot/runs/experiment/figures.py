"""An experiment's figures: success over env steps per task (bands over seeds), final per-task bars, the t-SNE
of the instruction embeddings, and a LIMT checkpoint's imagination (under its actor, and open loop)."""

from __future__ import annotations

import logging
from pathlib import Path

from limt_lerobot.runs.experiment.resolve import Experiment

log = logging.getLogger("limt.experiment")

CURVES_PNG = "success_by_task.png"
TSNE_PNG = "tsne_instructions.png"
BARS_PNG = "success_per_task.png"
IMAGINED_PNG = "imagined_trajectories.png"
OPEN_LOOP_PNG = "imagined_open_loop.png"


def experiment_figures(
    exp: Experiment, got: dict, curves: dict, random_row: dict | None, table: dict | None = None
) -> dict:
    """The figures of the finished runs ``got``, written into the output folder; a failing figure is logged and
    left out, never losing the tables."""
    from limt_lerobot.evaluation import viz

    out, figs = exp.output_dir, {}
    if curves:
        base = (
            {
                "per_task": {t: v["mean"] for t, v in random_row["per_task"].items()},
                "multi_task": random_row["multi_task"]["mean"],
            }
            if random_row
            else None
        )
        figs["curves"] = str(
            viz.plot_method_curves(
                curves,
                exp.tasks,
                out / CURVES_PNG,
                baseline=base,
                x="env_steps",
                title=f"{exp.name}: success with the {exp.budget.get('eval_instructions', 'val')} instructions "
                "(mean +- std over seeds)",
            ).name
        )
    if table:
        figs["bars"] = str(
            viz.plot_per_task_bars(
                table,
                exp.tasks,
                out / BARS_PNG,
                baseline=random_row,
                title=f"{exp.name}: final success per task, `{exp.table_set or 'final-epoch'}` instructions "
                "(mean, bars: std over seeds)",
            ).name
        )
    if exp.figures.tsne:
        try:
            figs["tsne"] = str(tsne_figure(exp.tasks, out / TSNE_PNG).name)
        except Exception as exc:  # noqa: BLE001 - a figure must never lose the results
            log.warning("t-SNE figure failed (%s: %s)", type(exc).__name__, exc)
    name = exp.figures.imagined
    if name == "auto":
        name = next((m.name for m in exp.methods if m.type == "limt"), None)
    if name:
        # checkpoints live in outputs/, not results/: the first seed whose final checkpoint is still here
        seeds = sorted(int(r["seed"]) for r in got["methods"].get(name) or [])
        ckpts = {
            s: exp.run_dir(exp.method(name), s) / "online" / "checkpoints" / "last" / "pretrained_model"
            for s in seeds
        }
        seed = next((s for s in seeds if (ckpts[s] / "config.json").is_file()), None)
        if seeds and seed is None:
            log.warning("imagined-trajectory figure skipped: no final checkpoint of %s in %s", name, out)
        elif seed is not None:
            try:
                figs.update(
                    imagined_figures(
                        ckpts[seed],
                        exp.filtered,
                        exp.tasks,
                        out / IMAGINED_PNG,
                        out / OPEN_LOOP_PNG,
                        seed=seed,
                        label=f"{name}, seed {seed}",
                    )
                )
            except Exception as exc:  # noqa: BLE001
                log.warning("imagined-trajectory figure failed (%s: %s)", type(exc).__name__, exc)
    return figs


def tsne_figure(tasks, out: Path, seed: int = 0) -> Path:
    """MiniLM embeddings of every training, development and test instruction of ``tasks``, in 2-d."""
    from limt_lerobot.evaluation import viz
    from limt_lerobot.models.instructions import registry_encoder
    from limt_lerobot.tasks.registry import get_task

    texts, labels, splits = [], [], []
    for t in tasks:
        task = get_task(t)
        for split in ("train", "dev", "test"):
            for text in task.instructions_of(split):
                texts.append(text), labels.append(t), splits.append(split)
    emb = registry_encoder("minilm").encode(texts).numpy()
    return viz.plot_instruction_tsne(
        emb, labels, out, splits=splits, seed=seed, title="all-MiniLM-L6-v2 instruction embeddings (t-SNE)"
    )


def imagined_figures(
    ckpt: Path,
    dataset_root: Path,
    tasks,
    out: Path,
    open_loop_out: Path | None = None,
    seed: int = 0,
    label: str = "",
    max_tasks: int = 6,
) -> dict:
    """Imagined trajectories of a LIMT checkpoint: from real start frames of ``dataset_root``, the actor with
    each task's validation instruction drives the world model for H steps; frames decoded by the tokenizer.
    With ``open_loop_out`` also the diagnostics' open-loop figure (recorded actions, recorded frames beside)."""
    import torch

    from limt_lerobot.data.features import batch_tasks
    from limt_lerobot.data.keys import IMAGE_KEY, STATE_KEY
    from limt_lerobot.evaluation import viz
    from limt_lerobot.evaluation.diagnostics import held_out_batch, world_model_report
    from limt_lerobot.factory import load_policy
    from limt_lerobot.tasks.registry import get_task, task_index

    policy = load_policy(ckpt, device="cpu")
    policy.eval()
    h = int(policy.config.horizon)
    torch.manual_seed(seed)
    batch = held_out_batch(dataset_root, h, n=32, seed=seed)
    tasks = list(tasks)[:max_tasks]
    k = min(len(tasks), batch[IMAGE_KEY].shape[0])
    # each task starts from a window of its own episodes where there is one (a state where it is feasible)
    tid = batch_tasks(batch).ids.tolist()
    rows_idx = [
        next((j for j, v in enumerate(tid) if v == task_index(t)), i) for i, t in enumerate(tasks[:k])
    ]
    images, state = batch[IMAGE_KEY][rows_idx, 0].float(), batch[STATE_KEY][rows_idx, 0].float()
    texts = [get_task(t).val_instruction for t in tasks[:k]]
    with torch.no_grad():
        model = policy.model
        pro = model.normalize_proprio(state)
        tokens = model.tokenize(images, pro)
        im = model.imagine(
            tokens,
            pro,
            model.embed_instructions(texts),
            model.embed_ac_instructions(texts),
            h,
            deterministic_policy=True,
        )
        dec = model.tokenizer.decode_tokens(im.tokens.flatten(0, 1)).images.view(k, h + 1, *images.shape[1:])
    rows = []
    for i in range(k):
        frames = [images[i].permute(1, 2, 0).numpy()] + [
            dec[i, j].permute(1, 2, 0).numpy() for j in range(1, h + 1)
        ]
        rows.append((f"{tasks[i]}", frames, im.rewards[i].tolist()))
    figs = {
        "imagined": str(
            viz.save_imagined_rows(
                rows,
                out,
                title=f"imagined under the actor with the validation instruction ({label}); r: predicted reward",
            ).name
        )
    }
    if open_loop_out is not None:
        world_model_report(policy, batch, seed=seed, png_path=open_loop_out)
        if Path(open_loop_out).is_file():
            figs["open_loop"] = Path(open_loop_out).name
    return figs
