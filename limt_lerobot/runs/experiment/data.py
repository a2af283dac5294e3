"""An experiment's data, recorded first when its config has a ``record`` block (``limt demo``'s presets): play
in the experiment's env (``limt-dataset record-play``), then D_filtered (``limt-dataset filter``), as resumable
phases in ``OUTPUT_DIR/data_state.json``. The commands are the ones a user runs by hand."""

from __future__ import annotations

import logging

from limt_lerobot.runs.experiment.resolve import Experiment
from limt_lerobot.runs.phases import (
    REPO_ROOT,
    Phase,
    PhaseError,
    PhaseRunner,
    console_command,
    fingerprint,
    offline_env,
    run_logged,
)

log = logging.getLogger("limt.experiment")

DATA_STATE = "data_state.json"
RECORD_ENVS = {"limt_playtable": "playtable", "calvin": "calvin"}  # env type -> record-play's --env


def data_fingerprint(exp: Experiment) -> str | None:
    """What the recorded data depends on (None when the experiment reads data it did not record)."""
    if exp.record is None:
        return None
    r = exp.record
    return fingerprint("record", r.episodes, r.sequence_length, r.seed, exp.env.get("type", "limt_playtable"))


def record_commands(exp: Experiment) -> list[list[str]]:
    """``limt-dataset record-play`` and ``filter`` as a user would type them."""
    r, env = exp.record, exp.env.get("type", "limt_playtable")
    if env not in RECORD_ENVS:
        raise ValueError(
            f"record: play is recorded in {', '.join(RECORD_ENVS)}; this experiment's env is {env!r}"
        )
    return [
        [
            "record-play",
            f"--out={exp.offline}",
            f"--episodes={r.episodes}",
            f"--workers={r.workers}",
            f"--seed={r.seed}",
            f"--sequence_length={r.sequence_length}",
            f"--env={RECORD_ENVS[env]}",
        ],
        ["filter", f"--src={exp.offline}", f"--out={exp.filtered}"],
    ]


def record_data(exp: Experiment, echo: bool = False) -> None:
    """Record and filter the experiment's data unless they are complete; a changed ``record`` block redoes them
    (and the runs, whose fingerprints include the data's)."""
    play = exp.offline.parent / f"{exp.offline.name}-play"  # record-play publishes it first, the windows last
    runner = PhaseRunner(exp.output_dir / DATA_STATE, say=lambda text: log.info("data: %s", text))
    fp = data_fingerprint(exp)
    record, filtering = record_commands(exp)
    logs = exp.output_dir / "logs"

    def run(name: str, args: list[str]) -> None:
        runner.record_command(name, " ".join(["limt-dataset", *args]))
        run_logged(
            console_command("limt-dataset", "dataset_tools.cli") + args,
            logs / f"{name}.log",
            env=offline_env(int(exp.run.torch_threads or 0)),
            cwd=REPO_ROOT,
            echo=echo,
            what=f"{name}: limt-dataset {args[0]}",
        )

    phases = [
        Phase(
            "record",
            lambda: run("record", record),
            lambda: (
                (play / "meta" / "info.json").is_file() and (exp.offline / "meta" / "info.json").is_file()
            ),
            fp,
            [exp.offline, play],
            f"record-play, {exp.record.episodes} annotated episodes of the scripted expert",
        ),
        Phase(
            "filter",
            lambda: run("filter", filtering),
            lambda: (exp.filtered / "meta" / "info.json").is_file(),
            fingerprint("filter", fp),
            [exp.filtered],
            "the target-task episodes (D_filtered)",
        ),
    ]
    exp.output_dir.mkdir(parents=True, exist_ok=True)
    try:
        runner.run(phases)
    except PhaseError as exc:
        raise RuntimeError(f"{exc}\nRerun the same command to resume.") from exc
