"""``limt experiment --config_path=FILE [--field=value ...]``: run (or resume) an experiment, or only some of its
methods and seeds, or rewrite its results from the finished runs."""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

from limt_lerobot.io import atomic_write_text
from limt_lerobot.runs.experiment import report
from limt_lerobot.runs.experiment.config import ExperimentConfig, parse_config
from limt_lerobot.runs.experiment.resolve import load_experiment, resolve_experiment
from limt_lerobot.runs.experiment.runner import Runner
from limt_lerobot.runs.phases import check_one_checkout

USAGE = (
    "limt experiment --config_path=EXPERIMENT.json [--budget.epochs=4 ...] [--results_only=true] "
    "[--only_methods=A,B] [--only_seeds=0,1] [--wandb.enable=true]"
)


def _names(text: str | None) -> list[str] | None:
    return [m.strip() for m in text.split(",") if m.strip()] if text else None


def run_experiment(
    config: str | Path,
    output_dir: str | Path | None = None,
    results_only: bool = False,
    methods: list[str] | None = None,
    seeds: list[int] | None = None,
    wandb=None,
    overrides: list[str] | None = None,
) -> dict:
    """Run (or resume) the experiment of ``config``, or only ``methods`` x ``seeds`` of it; with ``results_only``
    just rewrite results and figures. ``wandb`` (LeRobot's ``WandBConfig``): log each run there."""
    exp = load_experiment(config, output_dir, overrides)
    if results_only:
        return report.write_results(exp, figures=True)
    check_one_checkout()
    return Runner(exp, wandb).run(methods, seeds)


def _save_resolved(cfg: ExperimentConfig, out: Path) -> None:
    """The config as run (its bases and overrides applied) beside the outputs."""
    import draccus

    with contextlib.suppress(Exception), draccus.config_type("json"):
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "experiment.json", json.dumps(draccus.encode(cfg), indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--help" in argv or "-h" in argv:
        import draccus

        print(USAGE)
        draccus.parse(ExperimentConfig, args=["--help"], prog="limt experiment")  # every field; exits 0
    path, rest = None, []
    for a in argv:
        key, _, value = a.partition("=")
        if key in ("--config_path", "--config"):
            path = value
        else:
            rest.append(a)
    if not path:
        print(
            f"limt experiment: error: pass --config_path=FILE (e.g. configs/experiments/cpu.json)\n{USAGE}",
            file=sys.stderr,
        )
        return 2
    with contextlib.suppress(Exception):
        from lerobot.utils.utils import init_logging

        init_logging()
    cfg = parse_config(path, rest)
    try:
        seeds = [int(k) for k in cfg.only_seeds.split(",") if k.strip()] if cfg.only_seeds else None
    except ValueError:
        print(
            f"limt experiment: error: --only_seeds={cfg.only_seeds!r} is not a comma-separated list of integers",
            file=sys.stderr,
        )
        return 2
    exp = resolve_experiment(cfg, Path(path).absolute())
    _save_resolved(cfg, exp.output_dir)
    if cfg.results_only:
        doc = report.write_results(exp, figures=True)
    else:
        doc = Runner(exp, cfg.wandb).run(_names(cfg.only_methods), seeds)
    print(f"wrote {exp.output_dir / report.RESULTS_MD} ({sum(len(v) for v in doc['runs'].values())} runs)")
    return 0
