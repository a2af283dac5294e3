"""The ``limt-dataset`` command.

    limt-dataset record-play    --out DIR --episodes N [--workers W] [--seed S] [--image-size 64] ...
    limt-dataset convert-calvin --src SPLIT_DIR --out DIR [--image-size 64|native] [--workers W] [--repo-id ID]
    limt-dataset filter         --src DIR --out DIR [--tasks T ...]
    limt-dataset relabel        --src DIR --out DIR --seed S
    limt-dataset info           DIR [--json]
    limt-dataset push           DIR --repo-id ID [--private]

Every command that writes a dataset writes it beside ``--out`` and renames it into place only when it
is complete and validated; ``--overwrite`` replaces an existing ``--out`` (only at that moment).
record-play and convert-calvin are resumable: rerun the same command after an interruption.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from limt_lerobot.data import DEFAULT_IMAGE_SIZE, DatasetToolError


def _workers(value: str) -> int:
    n = int(value)
    if n < 1:
        raise argparse.ArgumentTypeError("must be >= 1")
    return n


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="limt-dataset", description="LIMT dataset tools: play data and CALVIN to "
                                "LeRobot v3 datasets, filtering, relabeling, inspection, Hub upload.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from dataset_tools.record_play import (
        DEFAULT_MAX_TASK_STEPS,
        DEFAULT_NOISE,
        DEFAULT_SEQUENCE_LENGTH,
        DEFAULT_SHARD_EPISODES,
    )

    r = sub.add_parser("record-play", help="record annotated play data (and the unsegmented play) in the play table "
                       "or CALVIN D", description="Record play sequences in the built-in play table (or CALVIN's scene D) "
                       "with the scripted controller, annotate windows the CALVIN way, write DIR (annotated episodes) "
                       "and DIR-play (all frames); --format calvin writes CALVIN's raw split layout instead.")
    r.add_argument("--out", required=True, help="annotated dataset directory (with --format calvin: the split directory)")
    r.add_argument("--env", default="playtable", choices=["playtable", "calvin"],
                   help="where to record: the built-in play table (default) or CALVIN's scene D (needs make calvin)")
    r.add_argument("--format", default="lerobot", choices=["lerobot", "calvin"],
                   help="lerobot (default): LeRobot v3 datasets; calvin: CALVIN's raw layout (episode_*.npz, "
                   "ep_start_end_ids.npy, scene_info.npy, lang_annotations/), for convert-calvin")
    r.add_argument("--episodes", type=int, required=True, help="number of annotated episodes to record")
    r.add_argument("--workers", type=_workers, default=1, help="parallel processes (default 1)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--image-size", type=int, default=DEFAULT_IMAGE_SIZE, help="camera image side (default 64)")
    r.add_argument("--sequence-length", type=int, default=DEFAULT_SEQUENCE_LENGTH,
                   help=f"frames per play sequence (default {DEFAULT_SEQUENCE_LENGTH})")
    r.add_argument("--noise", type=float, default=DEFAULT_NOISE, help=f"controller action noise std (default {DEFAULT_NOISE})")
    r.add_argument("--max-task-steps", type=int, default=DEFAULT_MAX_TASK_STEPS,
                   help="give up a sub-task after this many steps")
    r.add_argument("--play-out", default=None, help="unsegmented play dataset directory (default: DIR-play)")
    r.add_argument("--shard-episodes", type=int, default=DEFAULT_SHARD_EPISODES,
                   help="annotated episodes per shard (the unit of parallelism and resuming)")
    _common_write(r)

    c = sub.add_parser("convert-calvin", help="convert one CALVIN split directory",
                       description="Convert a CALVIN split (task_D_D/training, .../validation) to a LeRobot v3 "
                       "dataset: one episode per annotated window, with CALVIN's instruction.")
    c.add_argument("--src", required=True, help="CALVIN split directory (episode_XXXXXXX.npz, lang_annotations/)")
    c.add_argument("--out", required=True)
    c.add_argument("--image-size", default=str(DEFAULT_IMAGE_SIZE), help="64 (default), any side, or 'native'")
    c.add_argument("--workers", type=_workers, default=1, help="parallel processes (default 1)")
    c.add_argument("--scene", default="auto", choices=["auto", "A", "B", "C", "D"],
                   help="scene of every frame (default: from scene_info.npy); decides the block order")
    c.add_argument("--shard-size", type=int, default=None, help="windows per shard (default 32): the unit of parallelism and of resuming")
    _common_write(c)

    f = sub.add_parser("filter", help="keep the episodes of some tasks (default: the six target tasks)")
    f.add_argument("--src", required=True)
    f.add_argument("--out", required=True)
    f.add_argument("--tasks", nargs="+", default=None, help="canonical task names (default: the target tasks)")
    f.add_argument("--overwrite", action="store_true")
    f.add_argument("--repo-id", default=None)

    rl = sub.add_parser("relabel", help="give non-target episodes a random target task, recomputing rewards")
    rl.add_argument("--src", required=True)
    rl.add_argument("--out", required=True)
    rl.add_argument("--seed", type=int, required=True)
    rl.add_argument("--overwrite", action="store_true")
    rl.add_argument("--repo-id", default=None)

    i = sub.add_parser("info", help="episodes and frames per task, instructions, image size")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true", help="print JSON instead of a table")
    i.add_argument("--instructions", type=int, default=3, help="instructions shown per task in the table")

    pu = sub.add_parser("push", help="upload a dataset to the Hugging Face Hub (LeRobot's push_to_hub)")
    pu.add_argument("dir")
    pu.add_argument("--repo-id", required=True, help="user/name")
    pu.add_argument("--private", action="store_true")
    pu.add_argument("--branch", default=None)
    return p


def _common_write(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repo-id", default=None, help="repo id stored in the metadata (default local/NAME)")
    p.add_argument("--video", action="store_true", help="store images as AV1 video instead of PNG in parquet")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out once the new one is complete")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _print_summary(s) -> None:
    print(json.dumps(s.as_dict(), indent=2))


def run(args: argparse.Namespace) -> int:
    cmd = args.command
    if cmd == "record-play" and args.format == "calvin":
        from dataset_tools.record_play import record_calvin_split

        _print_summary(record_calvin_split(args.out, args.episodes, seed=args.seed, image_size=args.image_size,
                                           sequence_length=args.sequence_length, noise_std=args.noise,
                                           max_task_steps=args.max_task_steps, env=args.env,
                                           overwrite=args.overwrite, progress=not args.no_progress))
    elif cmd == "record-play":
        from dataset_tools.record_play import record_play

        _print_summary(record_play(args.out, args.episodes, workers=args.workers, seed=args.seed,
                                   image_size=args.image_size, sequence_length=args.sequence_length,
                                   noise_std=args.noise, play_out=args.play_out, overwrite=args.overwrite,
                                   repo_id=args.repo_id, video=args.video, shard_episodes=args.shard_episodes,
                                   max_task_steps=args.max_task_steps, progress=not args.no_progress, env=args.env))
    elif cmd == "convert-calvin":
        from dataset_tools.convert_calvin import DEFAULT_SHARD_SIZE, convert_calvin, parse_image_size

        _print_summary(convert_calvin(args.src, args.out, image_size=parse_image_size(args.image_size),
                                      workers=args.workers, repo_id=args.repo_id, overwrite=args.overwrite,
                                      video=args.video, scene=args.scene,
                                      shard_size=args.shard_size or DEFAULT_SHARD_SIZE, progress=not args.no_progress))
    elif cmd == "filter":
        from dataset_tools.filter import filter_dataset

        _print_summary(filter_dataset(args.src, args.out, tasks=args.tasks, overwrite=args.overwrite,
                                      repo_id=args.repo_id))
    elif cmd == "relabel":
        from dataset_tools.relabel import relabel_dataset

        _print_summary(relabel_dataset(args.src, args.out, seed=args.seed, overwrite=args.overwrite,
                                       repo_id=args.repo_id))
    elif cmd == "info":
        from dataset_tools.info import dataset_info, format_info

        info = dataset_info(args.dir)
        print(json.dumps(info, indent=2) if args.json else format_info(info, args.instructions))
    elif cmd == "push":
        from dataset_tools.push import push_dataset

        url = push_dataset(args.dir, args.repo_id, private=args.private, branch=args.branch)
        print(f"pushed {args.dir} to {url}")
    return 0


def main(argv: list[str] | None = None) -> int:
    # our own progress bar reports; LeRobot's and datasets' per-file bars would only add noise
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    os.environ.setdefault("TQDM_DISABLE", "1")
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except DatasetToolError as exc:
        print(f"limt-dataset {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        from limt_lerobot.envs.calvin import CalvinNotInstalledError

        if not isinstance(exc, CalvinNotInstalledError):
            raise
        print(f"limt-dataset {args.command}: error: {exc}", file=sys.stderr)  # how to install it, no traceback
        return 2
    except KeyboardInterrupt:
        print(f"limt-dataset {args.command}: interrupted; nothing was published. Rerun the same command to "
              "resume (finished shards are kept).", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `limt-dataset info DIR | head`
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
