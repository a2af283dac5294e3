"""``limt demo``: the whole pipeline -- record play, filter, lerobot-train, train-online, evaluate -- ending in
``OUT/results.md``.

A demo is a one-method, one-seed experiment whose config records its own data (a ``record`` block): the same
runner, the same phases and fingerprints, the same report as ``limt experiment``. The presets are experiment
files: ``configs/demo.json`` (the default, the built-in play table on 2 cores), ``configs/demo_calvin.json``
(CALVIN's scene D, ``make calvin``) and ``configs/demo_tiny.json`` (the test's, seconds-sized).

Command line: ``limt demo [--preset=default|tiny|calvin|PATH.json] [--out=outputs/demo] [--FIELD=VALUE ...]``,
any field of the experiment config overridden as in ``limt experiment`` (``--budget.epochs=4``,
``--record.episodes=400``). A rerun resumes; a changed ``record`` block records again and redoes the run.
"""

from __future__ import annotations

import sys
from pathlib import Path

from limt_lerobot.runs.phases import REPO_ROOT

CONFIG_DIR = REPO_ROOT / "configs"


class DemoError(ValueError):
    """The demo was misconfigured; the message says what to do."""


def preset_path(name_or_path: str) -> Path:
    """``default`` -> configs/demo.json, ``NAME`` -> configs/demo_NAME.json, else a JSON file path."""
    p = Path(name_or_path)
    if p.suffix == ".json" or p.exists():
        path = p
    else:
        path = CONFIG_DIR / ("demo.json" if name_or_path == "default" else f"demo_{name_or_path}.json")
    if not path.is_file():
        known = sorted(
            p.stem.replace("demo_", "").replace("demo", "default") for p in CONFIG_DIR.glob("demo*.json")
        )
        raise DemoError(
            f"no demo preset {name_or_path!r} ({path} does not exist); known presets: {', '.join(known)}"
        )
    return path


def demo_args(argv: list[str]) -> tuple[Path, Path, list[str]]:
    """(preset file, output folder, the experiment's overrides) from ``limt demo``'s command line."""
    preset, out, rest = "default", Path("outputs/demo"), []
    it = iter(argv)
    for a in it:
        key, eq, value = a.partition("=")
        if key in ("--preset", "--out"):
            value = value if eq else next(it, "")
            if key == "--preset":
                preset = value
            else:
                out = Path(value)
        else:
            rest.append(a)
    return preset_path(preset), out.absolute(), rest


def run_demo(
    preset: str = "default", out: str | Path = "outputs/demo", overrides: list[str] | None = None
) -> Path:
    """Run (or resume) the demo; returns its report, ``OUT/results.md``."""
    from limt_lerobot.runs.experiment.command import run_experiment
    from limt_lerobot.runs.experiment.report import RESULTS_MD

    run_experiment(preset_path(preset), Path(out).absolute(), overrides=overrides)
    return Path(out).absolute() / RESULTS_MD


def main(argv: list[str] | None = None) -> int:
    from limt_lerobot.runs.experiment import command

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--help" in argv or "-h" in argv:
        print(
            "limt demo [--preset=default|tiny|calvin|PATH.json] [--out=outputs/demo] [--FIELD=VALUE ...], the "
            "fields of an experiment config:"
        )
    try:
        path, out, rest = demo_args(argv)
    except DemoError as exc:
        print(f"limt demo: error: {exc}", file=sys.stderr)
        return 2
    try:
        return command.main([f"--config_path={path}", f"--output_dir={out}", *rest])
    except KeyboardInterrupt:
        print("limt demo: interrupted; rerun the same command to resume.", file=sys.stderr)
        return 130
