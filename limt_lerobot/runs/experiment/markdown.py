"""``results.md``: an experiment's budget, the levers each method got, the paper's table (methods x tasks +
multi-task, mean +- std over seeds) with the comparison beside it, success by instruction set, the runs and the
figures."""

from __future__ import annotations

import json
import math
from pathlib import Path

from limt_lerobot.evaluation.comparison import comparison_markdown
from limt_lerobot.runs.experiment.resolve import Experiment, Method
from limt_lerobot.runs.experiment.starts import policy_config

LEVER_COLUMNS = (
    "pretraining",
    "BC term",
    "instruction front-end",
    "return normalisation",
    "online",
    "privileged state",
)
SHORT_TASK_NAMES = {
    "open_drawer": "open drawer",
    "close_drawer": "close drawer",
    "move_slider_left": "slider left",
    "move_slider_right": "slider right",
    "turn_on_lightbulb": "lightbulb on",
    "turn_on_led": "LED on",
}


def _n(k, word: str) -> str:
    return f"{k} {word}{'' if str(k) == '1' else 's'}"


def _code_cell(code: str | None) -> str:
    """A result's commit, short (``+``: the tracked code differed from it)."""
    if not code:
        return "-"
    return code[:7] + ("+" if code.endswith("+dirty") else "")


def _environment_cell(env: dict | None) -> str:
    """A result's torch version and the CPU instruction set its kernels used."""
    if not env:
        return "-"
    torch_version = (env.get("packages") or {}).get("torch") or "?"
    return f"torch {torch_version}, {env.get('torch_cpu_capability') or '?'}"


def _pct(s: dict | None) -> str:
    if s is None or not math.isfinite(s["mean"]):
        return "-"
    return f"{100 * s['mean']:.1f} ± {100 * s['std']:.1f}"


def _start_of(m: Method, cfg) -> str:
    if m.pretrained is not None:
        return f"checkpoint `{m.pretrained}`"
    if m.pretrain is not None:
        shared = ""
        if m.share_from:
            # the shared stages count in the method's budget but ran in the other method's run
            a, _, c = cfg.stage_boundaries
            given = c if "world_model" in m.share else a
            shared = (
                f", starting from the {' and '.join(m.share)} of {m.share_from}"
                f" (its first {given} updates; {int(m.pretrain['steps']) - given} run here)"
            )
        if m.tokenizer_from:
            shared = f", on the frozen pretrained tokenizer of {m.tokenizer_from}"
        return (
            f"lerobot-train, {m.pretrain['steps']} updates of batch {m.pretrain.get('batch_size', 8)}"
            f" ({getattr(cfg, 'batch_sample', 'samples')}) on the "
            f"{m.pretrain.get('dataset', 'offline')} data{shared}"
        )
    if m.tokenizer_from:
        return f"fresh, with the frozen pretrained tokenizer of {m.tokenizer_from}"
    return "fresh (no pretraining)"


def method_levers(m: Method, exp: Experiment) -> dict[str, str]:
    """Which of the shared levers a method got, read from its resolved config (what the run used): the config's
    own ``levers()`` (each policy config describes its levers), else none."""
    cfg = policy_config(m, exp, exp.seeds[0])
    out = {"pretraining": _start_of(m, cfg)}
    levers = getattr(cfg, "levers", None)
    out.update(levers() if callable(levers) else {c: "-" for c in LEVER_COLUMNS[1:]})
    return out


def lever_lines(exp: Experiment) -> list[str]:
    lines = [
        "| method | type | " + " | ".join(LEVER_COLUMNS) + " |",
        "|" + "---|" * (len(LEVER_COLUMNS) + 2),
    ]
    for m in exp.methods:
        lev = method_levers(m, exp)
        note = f" ({m.note})" if m.note else ""
        lines.append(f"| {m.name}{note} | `{m.type}` | " + " | ".join(lev[c] for c in LEVER_COLUMNS) + " |")
    return lines


def _counts(root) -> str:
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
        return f" ({info['total_episodes']} episodes, {info['total_frames']} frames)"
    except (OSError, ValueError, KeyError):
        return ""  # a results folder regenerated where the data is not


def curve_lines(exp: Experiment, curves: dict) -> list[str]:
    """Multi-task success after each epoch (epoch 0: the start checkpoint), mean over the seeds."""
    epochs = sorted({e for c in curves.values() for e in c["epochs"]})
    if not epochs:
        return []
    split = exp.budget.get("eval_instructions", "val")
    lines = [
        f"## Multi-task success (%) over the online phase, `{split}` instructions, mean ± std over seeds",
        "",
        "Epoch 0 is the checkpoint the online phase starts from (pretrained, or fresh).",
        "",
        "| method | " + " | ".join(f"epoch {e}" for e in epochs) + " |",
        "|" + "---|" * (len(epochs) + 1),
    ]
    for name, c in curves.items():
        at = {e: (m, sd) for e, m, sd in zip(c["epochs"], c["mean"]["multi_task"], c["std"]["multi_task"])}
        cells = [_pct({"mean": at[e][0], "std": at[e][1]}) if e in at else "-" for e in epochs]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def results_markdown(exp: Experiment, doc: dict) -> str:
    b = exp.budget
    short = SHORT_TASK_NAMES
    lines = [f"# Experiment `{exp.name}`", ""]
    n_done = sum(len(v) for v in doc["runs"].values())
    n_all = len(exp.methods) * len(exp.seeds)
    lines += [f"{n_done} of {n_all} runs finished ({len(exp.methods)} methods x seeds {exp.seeds}).", ""]
    offline_only = [
        n for n, runs in doc["runs"].items() if runs and all(d.get("env_steps") == 0 for d in runs)
    ]
    lines += [
        "## Budget (the same for every method and seed)",
        "",
        f"- online phase: {_n(b['epochs'], 'epoch')} x ({_n(b['n_rollout'], 'rollout')} of {b['episode_steps']} "
        f"steps, spread evenly over the {len(exp.tasks)} tasks; {_n(b['steps_per_epoch'], 'update')} of batch "
        f"{b['batch_size']}) = "
        f"**{exp.env_steps_per_run:,} env steps and {_n(f'{exp.updates_per_run:,}', 'update')} per run**; online "
        f"buffer cap "
        f"{b.get('n_max', 5000)} episodes, p_max {b.get('p_max', 0.5)}",
        *(
            [
                f"- {', '.join(offline_only)}: no env steps (learns from the offline data only; the same updates)"
            ]
            if offline_only
            else []
        ),
        f"- evaluation after every epoch: {_n(b['eval_episodes'], 'rollout')} per task of "
        f"{b.get('eval_steps') or b['episode_steps']} steps with the `{b.get('eval_instructions', 'val')}` "
        "instructions, from start states fixed per seed (the same for every method); "
        + (
            f"the main table is the final checkpoint on the `{exp.table_set}` instructions, from the same start states"
            if exp.table_set
            else "the table is the final epoch"
        ),
        f"- offline data: `{exp.offline}`{_counts(exp.offline)}; D_filtered (mixed with the online buffer): "
        f"`{exp.filtered}`{_counts(exp.filtered)}",
        "",
    ]
    tier = f" (tier: {exp.tier})" if exp.tier else ""
    lines += [f"## Methods and the levers each got{tier}", "", *lever_lines(exp)]
    which = (
        f"the final checkpoint with the `{exp.table_set}` instructions"
        if exp.table_set
        else f"final epoch, `{b.get('eval_instructions', 'val')}` instructions"
    )
    lines += ["", f"## Multi-task success (%), {which}, mean ± std over seeds", ""]
    head = "| method | " + " | ".join(short.get(t, t) for t in exp.tasks) + " | **multi-task** | seeds |"
    lines += [head, "|" + "---|" * (len(exp.tasks) + 3)]
    if doc.get("random_policy"):
        r = doc["random_policy"]
        lines.append(
            "| random policy | "
            + " | ".join(_pct(r["per_task"][t]) for t in exp.tasks)
            + f" | {_pct(r['multi_task'])} | {r['multi_task']['n']} |"
        )
    for m in exp.methods:
        row = doc["table"].get(m.name)
        if row is None:
            lines.append(f"| {m.name} | " + " | ".join("-" for _ in exp.tasks) + " | - | 0 |")
            continue
        lines.append(
            f"| {m.name} | "
            + " | ".join(_pct(row["per_task"][t]) for t in exp.tasks)
            + f" | **{_pct(row['multi_task'])}** | {row['multi_task']['n']} |"
        )
    lines += ["", "Std is the sample standard deviation over seeds (0 with one seed).", ""]
    lines += curve_lines(exp, doc.get("curves") or {})
    if doc.get("comparison"):
        lines += comparison_markdown(doc["comparison"], doc["table"], exp.env.get("type", "limt_playtable"))
    sets = sorted({k for v in (doc.get("by_instruction_set") or {}).values() for k in v})
    if sets:
        lines += [
            "## Multi-task success (%) of the final checkpoint by instruction set",
            "",
            "train: the paraphrases the methods learn from; dev: the set every choice was made on; test: written for",
            "the final tables only; val: the one validation instruction per task (the first of dev).",
            "",
            "| method | " + " | ".join(sets) + " | unseen wording costs (train - test, points) |",
            "|" + "---|" * (len(sets) + 2),
        ]
        for name, row in doc["by_instruction_set"].items():
            cost = (
                f"{100 * (row['train']['mean'] - row['test']['mean']):+.1f}"
                if "train" in row and "test" in row
                else "-"
            )
            lines.append(f"| {name} | " + " | ".join(_pct(row.get(k)) for k in sets) + f" | {cost} |")
        lines.append("")
    lines += [
        "## Runs",
        "",
        "Code: the commit a result file records (`+` where tracked code differed); environment: its torch and the CPU",
        "instruction set torch ran on (`-`: a file written before results recorded them).",
        "",
        "| method | seed | epochs | updates | env steps | s / update | pretraining | wall (min) | code | environment |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, runs in doc["runs"].items():
        for d in runs:
            pre = d.get("pretrain") or {}
            us = d.get("update_s")
            lines.append(
                f"| {name} | {d['seed']} | {d['epochs']} | {d['updates']} | {d['env_steps']} | "
                f"{'-' if us is None else f'{us:.3f}'} | {pre.get('kind', '-')}, {pre.get('updates', 0)} updates"
                f" | {(d.get('seconds') or 0) / 60:.1f} | {_code_cell(d.get('code'))} | {_environment_cell(d.get('environment'))} |"
            )
    figs = doc.get("figures") or {}
    if figs:
        lines += ["", "## Figures", ""]
        if doc.get(
            "figures_elsewhere"
        ):  # the committed copy (report.write_results): figures live in output_dir
            config = _shown(exp.source) if exp.source else "CONFIG"
            lines += [
                f"The figures are drawn beside the runs in `{_shown(exp.output_dir)}/`, which is not committed; "
                f"`limt experiment --config_path={config} --results_only=true` draws them again (the curves and "
                "bars from the result files alone, the imagined trajectories from a checkpoint where one is here).",
                "",
            ]
        for key, title in (
            ("curves", "success over env steps per task (bands: std over seeds)"),
            ("bars", "final success per task (error bars: std over seeds)"),
            (
                "tsne",
                "t-SNE of the instruction embeddings (circles: training, triangles: dev, squares: test)",
            ),
            ("imagined", "imagined trajectories under the actor, decoded to images"),
            ("open_loop", "open-loop imagination with recorded actions"),
        ):
            if key in figs:
                lines.append(f"- {title}: ![{key}]({figs[key]})")
    return "\n".join(lines) + "\n"


def _shown(path) -> str:
    """A path as a reader of the committed file can follow it: relative to here when it is under here."""
    p = Path(path).absolute()
    return str(p.relative_to(Path.cwd())) if p.is_relative_to(Path.cwd()) else str(p)
