"""The ``limt-dataset`` command: one draccus config per subcommand, LeRobot's flag style (``--field=value``).

    limt-dataset record-play    --out=DIR --episodes=N [--workers=W] [--seed=S] [--env=playtable|calvin] ...
    limt-dataset convert-calvin --src=SPLIT_DIR --out=DIR [--image_size=64|native] [--workers=W] [--scene=auto]
    limt-dataset filter         --src=DIR --out=DIR [--tasks='[open_drawer,turn_on_led]']
    limt-dataset relabel        --src=DIR --out=DIR --seed=S
    limt-dataset rename         --src=DIR --out=DIR [--rename='{"action.relative": "action"}'] [--drop='[action]']
    limt-dataset info           --dir=DIR [--json=true]
    limt-dataset push           --dir=DIR --repo_id=USER/NAME [--private=true]

``limt-dataset COMMAND --help`` lists every field. Every command that writes a dataset writes it beside
``--out`` and renames it into place only when it is complete and validated; ``--overwrite=true`` replaces an
existing ``--out`` (only at that moment). record-play and convert-calvin are resumable: rerun the same
command after an interruption.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from dataset_tools.record_play import DEFAULT_NOISE, DEFAULT_SEQUENCE_LENGTH, DEFAULT_SHARD_EPISODES
from dataset_tools.scripted_play import DEFAULT_MAX_TASK_STEPS, DEFAULT_RANDOM_SEGMENT_STEPS
from limt_lerobot.data import DEFAULT_IMAGE_SIZE, DatasetToolError


def _choice(name: str, value, choices) -> None:
    if value not in choices:
        raise DatasetToolError(f"--{name} must be one of {', '.join(map(str, choices))}, got {value!r}")


def _at_least_one(name: str, value: int) -> None:
    if int(value) < 1:
        raise DatasetToolError(f"--{name} must be >= 1, got {value}")


@dataclass
class WriteOptions:
    """Fields every dataset-writing command shares."""

    # repo id stored in the metadata (default local/NAME)
    repo_id: str | None = None
    # replace an existing --out once the new one is complete
    overwrite: bool = False


@dataclass
class RecordPlayConfig(WriteOptions):
    """Record play sequences in the built-in play table (or CALVIN's scene D) with the scripted controller,
    annotate windows the CALVIN way, write OUT (annotated episodes) and OUT-play (all frames);
    --format=calvin writes CALVIN's raw split layout instead."""

    # annotated dataset directory (with --format=calvin: the split directory)
    out: Path | None = None
    # number of annotated episodes to record
    episodes: int = 0
    # where to record: playtable (the built-in play table) or calvin (CALVIN's scene D, needs make calvin)
    env: str = "playtable"
    # lerobot: LeRobot v3 datasets; calvin: CALVIN's raw layout (episode_*.npz, lang_annotations/, ...)
    format: str = "lerobot"
    # parallel processes
    workers: int = 1
    seed: int = 0
    # camera image side
    image_size: int = DEFAULT_IMAGE_SIZE
    # frames per play sequence
    sequence_length: int = DEFAULT_SEQUENCE_LENGTH
    # controller action noise std (action units)
    noise: float = DEFAULT_NOISE
    # give up a sub-task after this many steps
    max_task_steps: int = DEFAULT_MAX_TASK_STEPS
    # probability that a task is preceded by a segment of uniform random actions (stored with limt.imitate false)
    random_segments: float = 0.0
    # frames per random-action segment
    random_segment_steps: int = DEFAULT_RANDOM_SEGMENT_STEPS
    # unsegmented play dataset directory (default: OUT-play)
    play_out: Path | None = None
    # annotated episodes per shard (the unit of parallelism and resuming)
    shard_episodes: int = DEFAULT_SHARD_EPISODES
    # store images as AV1 video instead of PNG in parquet
    video: bool = False
    # a progress bar
    progress: bool = True

    def __post_init__(self):
        if self.out is None:
            raise DatasetToolError("record-play needs --out=DIR")
        _at_least_one("episodes", self.episodes)
        _at_least_one("workers", self.workers)
        _choice("env", self.env, ("playtable", "calvin"))
        _choice("format", self.format, ("lerobot", "calvin"))
        if self.format == "calvin" and self.random_segments:
            raise DatasetToolError(
                "--random_segments needs --format=lerobot: CALVIN's raw layout has no per-frame imitate flag"
            )


@dataclass
class ConvertCalvinConfig(WriteOptions):
    """Convert one CALVIN split directory (episode_XXXXXXX.npz, lang_annotations/) to a LeRobot v3 dataset."""

    # CALVIN split directory (episode_XXXXXXX.npz, lang_annotations/)
    src: Path | None = None
    out: Path | None = None
    # 64, any side, or native
    image_size: str = str(DEFAULT_IMAGE_SIZE)
    # parallel processes
    workers: int = 1
    # the scene the split was recorded in: auto (from scene_info.npy), A, B, C or D
    scene: str = "auto"
    # windows per shard: the unit of parallelism and of resuming (default 8)
    shard_size: int | None = None
    # store images as AV1 video instead of PNG in parquet
    video: bool = False
    # a progress bar
    progress: bool = True

    def __post_init__(self):
        if self.src is None or self.out is None:
            raise DatasetToolError("convert-calvin needs --src=SPLIT_DIR and --out=DIR")
        _at_least_one("workers", self.workers)
        _choice("scene", self.scene, ("auto", "A", "B", "C", "D"))


@dataclass
class FilterConfig(WriteOptions):
    """Keep the episodes of some tasks (default: the six target tasks): D_filtered."""

    src: Path | None = None
    out: Path | None = None
    # canonical task names (default: the target tasks)
    tasks: list[str] | None = None

    def __post_init__(self):
        if self.src is None or self.out is None:
            raise DatasetToolError("filter needs --src=DIR and --out=DIR")


@dataclass
class RelabelConfig(WriteOptions):
    """Give non-target episodes a random target task, recomputing their rewards from the stored states."""

    src: Path | None = None
    out: Path | None = None
    seed: int | None = None

    def __post_init__(self):
        if self.src is None or self.out is None or self.seed is None:
            raise DatasetToolError("relabel needs --src=DIR, --out=DIR and --seed=S")


@dataclass
class RenameConfig(WriteOptions):
    """A LeRobot v3 dataset with feature keys renamed or dropped (streamed; videos linked, never re-encoded), e.g.
    the Hub's CALVIN layout with its relative actions as ``action``."""

    src: Path | None = None
    out: Path | None = None
    # {old key: new key}, e.g. '{"action.relative": "action"}'
    rename: dict[str, str] | None = None
    # keys to leave out, e.g. '[action]'
    drop: list[str] | None = None
    progress: bool = True

    def __post_init__(self):
        if self.src is None or self.out is None:
            raise DatasetToolError("rename needs --src=DIR and --out=DIR")


@dataclass
class InfoConfig:
    """Episodes and frames per task, instructions, image size of a dataset."""

    dir: Path | None = None
    # print JSON instead of a table
    json: bool = False
    # instructions shown per task in the table
    instructions: int = 3

    def __post_init__(self):
        if self.dir is None:
            raise DatasetToolError("info needs --dir=DIR")


@dataclass
class PushConfig:
    """Upload a dataset to the Hugging Face Hub (LeRobot's push_to_hub)."""

    dir: Path | None = None
    # user/name
    repo_id: str | None = None
    private: bool = False
    branch: str | None = None

    def __post_init__(self):
        if self.dir is None or not self.repo_id:
            raise DatasetToolError("push needs --dir=DIR and --repo_id=USER/NAME")


def _print_summary(s) -> None:
    print(json.dumps(s.as_dict(), indent=2))


def record_play_command(c: RecordPlayConfig) -> None:
    if c.format == "calvin":
        from dataset_tools.record_play import record_calvin_split

        _print_summary(
            record_calvin_split(
                c.out,
                c.episodes,
                seed=c.seed,
                image_size=c.image_size,
                sequence_length=c.sequence_length,
                noise_std=c.noise,
                max_task_steps=c.max_task_steps,
                env=c.env,
                overwrite=c.overwrite,
                progress=c.progress,
            )
        )
        return
    from dataset_tools.record_play import record_play

    _print_summary(
        record_play(
            c.out,
            c.episodes,
            workers=c.workers,
            seed=c.seed,
            image_size=c.image_size,
            sequence_length=c.sequence_length,
            noise_std=c.noise,
            play_out=c.play_out,
            overwrite=c.overwrite,
            repo_id=c.repo_id,
            video=c.video,
            shard_episodes=c.shard_episodes,
            max_task_steps=c.max_task_steps,
            progress=c.progress,
            env=c.env,
            random_segments=c.random_segments,
            random_segment_steps=c.random_segment_steps,
        )
    )


def convert_calvin_command(c: ConvertCalvinConfig) -> None:
    from dataset_tools.convert_calvin import DEFAULT_SHARD_SIZE, convert_calvin, parse_image_size

    _print_summary(
        convert_calvin(
            c.src,
            c.out,
            image_size=parse_image_size(c.image_size),
            workers=c.workers,
            repo_id=c.repo_id,
            overwrite=c.overwrite,
            video=c.video,
            scene=c.scene,
            shard_size=c.shard_size or DEFAULT_SHARD_SIZE,
            progress=c.progress,
        )
    )


def filter_command(c: FilterConfig) -> None:
    from dataset_tools.filter import filter_dataset

    _print_summary(filter_dataset(c.src, c.out, tasks=c.tasks, overwrite=c.overwrite, repo_id=c.repo_id))


def relabel_command(c: RelabelConfig) -> None:
    from dataset_tools.relabel import relabel_dataset

    _print_summary(relabel_dataset(c.src, c.out, seed=c.seed, overwrite=c.overwrite, repo_id=c.repo_id))


def rename_command(c: RenameConfig) -> None:
    from dataset_tools.rename_keys import rename_keys

    s = rename_keys(
        c.src, c.out, c.rename, c.drop, overwrite=c.overwrite, repo_id=c.repo_id, progress=c.progress
    )
    _print_summary(s)
    if s.extra.get("action_in_unit_box") is False:
        print(
            "note: the action leaves [-1, 1]; LIMT and the baselines act in [-1, 1]: train with "
            '--policy.normalization_mapping=\'{"VISUAL": "IDENTITY", "STATE": "IDENTITY", '
            '"ENV": "IDENTITY", "ACTION": "MIN_MAX"}\'',
            file=sys.stderr,
        )


def info_command(c: InfoConfig) -> None:
    from dataset_tools.info import dataset_info, format_info

    info = dataset_info(c.dir)
    print(json.dumps(info, indent=2) if c.json else format_info(info, c.instructions))


def push_command(c: PushConfig) -> None:
    from dataset_tools.push import push_dataset

    url = push_dataset(c.dir, c.repo_id, private=c.private, branch=c.branch)
    print(f"pushed {c.dir} to {url}")


COMMANDS = {
    "record-play": (RecordPlayConfig, record_play_command),
    "convert-calvin": (ConvertCalvinConfig, convert_calvin_command),
    "filter": (FilterConfig, filter_command),
    "relabel": (RelabelConfig, relabel_command),
    "rename": (RenameConfig, rename_command),
    "info": (InfoConfig, info_command),
    "push": (PushConfig, push_command),
}


def main(argv: list[str] | None = None) -> int:
    import draccus

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    command, rest = args[0], args[1:]
    if command not in COMMANDS:
        print(
            f"limt-dataset: unknown command {command!r}; commands: {', '.join(COMMANDS)} (limt-dataset --help)",
            file=sys.stderr,
        )
        return 2
    # our own progress bar reports; LeRobot's and datasets' per-file bars would only add noise
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    os.environ.setdefault("TQDM_DISABLE", "1")
    config_cls, run = COMMANDS[command]
    try:
        run(draccus.parse(config_cls, args=rest, prog=f"limt-dataset {command}"))
        return 0
    except DatasetToolError as exc:
        print(f"limt-dataset {command}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        from limt_lerobot.envs.calvin import CalvinNotInstalledError

        if not isinstance(exc, CalvinNotInstalledError):
            raise
        print(f"limt-dataset {command}: error: {exc}", file=sys.stderr)  # how to install it, no traceback
        return 2
    except KeyboardInterrupt:
        print(
            f"limt-dataset {command}: interrupted; nothing was published. Rerun the same command to resume "
            "(finished shards are kept).",
            file=sys.stderr,
        )
        return 130
    except BrokenPipeError:  # e.g. `limt-dataset info --dir=DIR | head`
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
