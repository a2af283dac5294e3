"""An experiment's results from its result files alone: ``results.json`` and ``results.md`` (the final
checkpoint on ``table_set``, mean +- std over the finished seeds; success by instruction set; curves over env
steps), rewritten after every run, and with the figures at the end."""

from __future__ import annotations

import os

import numpy as np

from limt_lerobot.evaluation.comparison import compare
from limt_lerobot.io import atomic_write_json, atomic_write_text
from limt_lerobot.runs.experiment.data import data_fingerprint
from limt_lerobot.runs.experiment.markdown import results_markdown
from limt_lerobot.runs.experiment.resolve import Experiment, Method
from limt_lerobot.runs.experiment.starts import read_json

RESULTS_MD = "results.md"
RESULTS_JSON = "results.json"
RUN_FIELDS = (
    "seed",
    "epochs",
    "updates",
    "env_steps",
    "seconds",
    "update_s",
    "pretrain",
    "code",
    "environment",
)


def finished(exp: Experiment, method: Method, seed: int) -> dict | None:
    """The finished run's result (``results_dir``, which may be all a fresh clone has of it), or None. A run
    finished under another budget is an error (results would mix budgets): rerun it into another output_dir /
    results_dir or delete its files. A run on data the experiment recorded with other settings is redone."""
    d = read_json(exp.result_path(method, seed))
    if d is not None and data_fingerprint(exp) and d.get("data_fingerprint") != data_fingerprint(exp):
        return None  # made on data recorded with other settings: redone on the new data
    if d is not None and d.get("budget") not in (None, exp.budget):
        raise ValueError(
            f"{exp.run_dir(method, seed)} finished under the budget {d['budget']}, but the config now "
            f"says {exp.budget}; use another output_dir, or delete that run folder to redo it"
        )
    return d


def collect(exp: Experiment) -> dict:
    methods, randoms = {}, []
    for m in exp.methods:
        runs = [d for s in exp.seeds if (d := finished(exp, m, s)) is not None]
        methods[m.name] = runs
        randoms += [d["random_baseline"] for d in runs if d.get("random_baseline")]
    return {"methods": methods, "random": randoms}


def write_results(exp: Experiment, figures: bool = True) -> dict:
    from limt_lerobot.runs.experiment.figures import experiment_figures

    got = collect(exp)
    table = {}
    for name, runs in got["methods"].items():
        if runs:
            finals = [d["final_by_set"][exp.table_set] if exp.table_set else d["final"] for d in runs]
            table[name] = summarise(finals, exp.tasks)
            table[name]["seeds"] = [d["seed"] for d in runs]
    random_row = summarise(got["random"], exp.tasks) if got["random"] else None
    by_set = {}  # method -> instruction set -> multi-task summary over seeds
    for name, runs in got["methods"].items():
        sets = sorted({k for d in runs for k in (d.get("final_by_set") or {})})
        rows = {k: [d["final_by_set"][k] for d in runs if k in (d.get("final_by_set") or {})] for k in sets}
        if rows:
            by_set[name] = {k: summarise(v, exp.tasks)["multi_task"] for k, v in rows.items()}
    curves = {name: method_curves(runs, exp.tasks) for name, runs in got["methods"].items() if runs}
    doc = {
        "name": exp.name,
        "tasks": list(exp.tasks),
        "seeds": exp.seeds,
        "budget": exp.budget,
        "env_steps_per_run": exp.env_steps_per_run,
        "updates_per_run": exp.updates_per_run,
        "tier": exp.tier,
        "table": table,
        "by_instruction_set": by_set,
        "random_policy": random_row,
        "curves": curves,
        "comparison": compare(got["methods"], exp.tasks, exp.table_set, exp.paper_rows),
        "runs": {n: [{k: d.get(k) for k in RUN_FIELDS} for d in runs] for n, runs in got["methods"].items()},
    }
    out = exp.output_dir
    figs = experiment_figures(exp, got, curves, random_row, table) if figures else {}
    doc["figures"] = figs or (read_json(out / RESULTS_JSON) or {}).get("figures", {})
    atomic_write_json(out / RESULTS_JSON, doc)
    atomic_write_text(out / RESULTS_MD, results_markdown(exp, doc))
    results = exp.results_dir.resolve()
    if not results.is_relative_to(out.resolve()):
        # the committed copy beside the result files; its figure links point back into output_dir
        rel = os.path.relpath(out.resolve(), results)
        linked = {
            **doc,
            "figures": {k: f"{rel}/{v}" for k, v in doc["figures"].items()},
            "figures_elsewhere": True,
        }
        atomic_write_text(results / RESULTS_MD, results_markdown(exp, linked))
    return doc


def summarise(evals: list[dict], tasks) -> dict:
    """Mean and std (over seeds, ddof 1 when there are two or more) of per-task and multi-task success."""

    def stat(values):
        v = np.asarray(values, float)
        return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}

    return {
        "per_task": {t: stat([e["per_task"].get(t, np.nan) for e in evals]) for t in tasks},
        "multi_task": stat([e["multi_task"] for e in evals]),
    }


def method_curves(runs: list[dict], tasks) -> dict:
    """Per epoch (those every seed reached), mean and std over seeds of each task's and the multi-task success."""
    per_seed = [{h["epoch"]: h["eval"] for h in d["history"] if h.get("eval")} for d in runs]
    epochs = sorted(set.intersection(*(set(p) for p in per_seed))) if per_seed else []
    mean, std = {}, {}
    for key in (*tasks, "multi_task"):
        vals = np.asarray(
            [
                [
                    p[e]["multi_task"] if key == "multi_task" else p[e]["per_task"].get(key, np.nan)
                    for e in epochs
                ]
                for p in per_seed
            ],
            float,
        )
        mean[key] = vals.mean(0).tolist() if len(epochs) else []
        std[key] = (vals.std(0, ddof=1) if len(per_seed) > 1 else np.zeros(len(epochs))).tolist()
    steps = {c["epoch"]: c.get("env_steps") for d in runs for c in d.get("curve") or []}
    env_steps = [steps.get(e) for e in epochs]
    if any(v is None for v in env_steps):
        env_steps = None
    return {"epochs": epochs, "env_steps": env_steps, "mean": mean, "std": std, "seeds": len(per_seed)}
