"""``limt-dataset record-play``: play data from the built-in play table, annotated the CALVIN way.

Each play sequence starts from a reset and chains random play tasks: whenever the scripted controller
has finished one (or ``--max-task-steps`` passed), the next task is drawn uniformly from the play tasks
that are feasible from the current state (``Task.feasible``), excluding the one just done. The
controller acts with small Gaussian action noise (``--noise``).

Two datasets come out:

* ``--out DIR``: the annotated episodes. ``annotate`` finds, with the registry's success rules on the
  recorded scene states, windows of at most 64 frames in which exactly one task was completed (CALVIN's
  rule, shortened the way CALVIN does); each becomes one episode with a random training instruction of
  its task. ``--episodes N`` is the number of these annotated episodes: sequences are recorded until
  there are N (the surplus windows of the last sequence are dropped).
* ``DIR-play`` (``--play-out``): every recorded frame, one episode per play sequence (for tokenizer
  training). Frames carry the task the controller was doing and its instruction; rewards and success
  are those of that sub-task, success measured from the frame it began.

Both are plain LeRobot v3 datasets. Work is sharded (``--shard-episodes`` annotated episodes per shard,
each shard seeded from ``--seed`` and its index, so the result does not depend on ``--workers``),
parallel over processes, resumable and atomic; the play dataset is published first, so an existing
``--out`` means both are complete.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset_tools.annotate import annotate
from limt_lerobot.dataset_contract import (
    DEFAULT_IMAGE_SIZE,
    BadInputError,
    WRITER_FORMAT,
    DatasetToolError,
    EpisodeData,
    EpisodeWriter,
    Summary,
    default_repo_id,
    write_limt_meta,
)
from dataset_tools.sharding import ShardJob, run_sharded
from limt_lerobot.tasks import PLAY_TASKS, get_task

DEFAULT_SEQUENCE_LENGTH = 360  # frames per play sequence (CALVIN's episode length)
DEFAULT_NOISE = 0.1  # action units (x 0.02 m / x 0.05 rad)
DEFAULT_MAX_TASK_STEPS = 200
DEFAULT_SHARD_EPISODES = 25


def default_play_out(out: Path) -> Path:
    out = Path(out).absolute()
    return out.parent / f"{out.name}-play"


@dataclass
class PlaySequence:
    """One recorded sequence: images (T, H, W, 3), robot_obs (T, 15), scene_obs (T, 24), actions (T, 7),
    per-frame task names and instructions, and the frame each sub-task began."""

    images: np.ndarray
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    actions: np.ndarray
    task_names: list[str]
    instructions: list[str]
    segment_start: np.ndarray
    attempts: list[tuple[str, int, int, bool]]  # (task, first frame, frames, controller's own success)


def _pick(rng: np.random.Generator, scene_obs: np.ndarray, exclude: str | None, tasks=PLAY_TASKS) -> str:
    feasible = [t for t in tasks if t != exclude and get_task(t).feasible(scene_obs)]
    if not feasible:
        feasible = [t for t in tasks if t != exclude]
    return feasible[int(rng.integers(len(feasible)))]


def _instruction(rng: np.random.Generator, task: str) -> str:
    train = get_task(task).train_instructions
    return train[int(rng.integers(len(train)))]


def play_sequence(env, controller, rng: np.random.Generator, length: int,
                  max_task_steps: int = DEFAULT_MAX_TASK_STEPS, tasks=PLAY_TASKS) -> PlaySequence:
    """Record ``length`` frames of chained play tasks in ``env`` (a PlayTableEnv)."""
    first = tasks[int(rng.integers(len(tasks)))]
    obs, _ = env.reset(seed=int(rng.integers(2**31)), options={"task": first})
    h, w = obs["pixels"].shape[:2]
    images = np.empty((length, h, w, 3), np.uint8)
    robot = np.empty((length, 15), np.float32)
    scene = np.empty((length, 24), np.float32)
    actions = np.empty((length, 7), np.float32)
    names, texts = [], []
    seg = np.zeros(length, np.int64)
    attempts = []
    task, text, start, success = first, _instruction(rng, first), 0, False
    controller.reset(task, seed=int(rng.integers(2**31)))
    env.set_task(task, text)
    for t in range(length):
        images[t], robot[t], scene[t] = obs["pixels"], obs["robot_obs"], obs["scene_obs"]
        a = np.asarray(controller.act(obs), np.float32)
        actions[t] = a
        names.append(task)
        texts.append(text)
        seg[t] = start
        obs, _, _, _, info = env.step(a)
        success = success or bool(info.get("is_success"))
        if controller.done or t + 1 - start >= max_task_steps:
            attempts.append((task, start, t + 1 - start, success))
            task = _pick(rng, obs["scene_obs"], task, tasks)
            text, start, success = _instruction(rng, task), t + 1, False
            controller.reset(task, seed=int(rng.integers(2**31)))
            env.set_task(task, text)
    attempts.append((task, start, length - start, success))
    return PlaySequence(images, robot, scene, actions, names, texts, seg, attempts)


@contextlib.contextmanager
def _quiet_stdout():
    """Hide what PyBullet's C code prints on import and connect ("pybullet build time", "argv[0]=")."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def make_env(image_size: int):
    with _quiet_stdout():
        from limt_lerobot.envs.playtable import PlayTableEnv

        return PlayTableEnv(task=PLAY_TASKS[0], image_size=image_size, terminate_on_success=False)


def make_controller(noise_std: float, seed: int):
    from limt_lerobot.envs.scripted import ScriptedController

    return ScriptedController(noise_std=noise_std, seed=seed)


# ------------------------------------------------------------------------------------------------ the command
def record_play(out: str | Path, episodes: int, workers: int = 1, seed: int = 0, image_size: int = DEFAULT_IMAGE_SIZE,
                sequence_length: int = DEFAULT_SEQUENCE_LENGTH, noise_std: float = DEFAULT_NOISE,
                play_out: str | Path | None = None, overwrite: bool = False, repo_id: str | None = None,
                video: bool = False, shard_episodes: int = DEFAULT_SHARD_EPISODES,
                max_task_steps: int = DEFAULT_MAX_TASK_STEPS, progress: bool = True) -> Summary:
    """Record ``episodes`` annotated episodes (and the play they come from); see the module docstring."""
    out = Path(out).absolute()
    play_out = Path(play_out).absolute() if play_out else default_play_out(out)
    if episodes <= 0:
        raise BadInputError(f"--episodes must be positive, got {episodes}")
    if sequence_length < 64:
        raise BadInputError(f"--sequence-length must be at least 64 frames, got {sequence_length}")
    if image_size < 8:
        raise BadInputError(f"--image-size must be at least 8, got {image_size}")
    if play_out == out:
        raise BadInputError("--play-out must differ from --out")
    repo_id = repo_id or default_repo_id(out)
    play_repo_id = default_repo_id(play_out) if repo_id == default_repo_id(out) else f"{repo_id}-play"
    n_shards = math.ceil(episodes / max(1, shard_episodes))
    quotas = [episodes // n_shards + (1 if i < episodes % n_shards else 0) for i in range(n_shards)]
    params = {"image_size": int(image_size), "sequence_length": int(sequence_length), "noise_std": float(noise_std),
              "max_task_steps": int(max_task_steps), "video": bool(video)}
    specs = [{"seed": int(seed), "shard": i, "quota": q, "repo_id": repo_id, **params} for i, q in enumerate(quotas)]

    def finalize(name: str, root: Path, results: list[dict]) -> None:
        per_task = Counter()
        for r in results:
            per_task.update(r["per_task"])
        sequences = sum(r["sequences"] for r in results)
        source = {"type": "playtable", "seed": int(seed), "sequences": sequences, "shards": n_shards, **params}
        if name == "annotated":
            write_limt_meta(root, "annotated", source=source, image_hw=(image_size, image_size), repo_id=repo_id,
                            episodes_per_task=dict(sorted(per_task.items())), play_dataset=str(play_out),
                            annotation="CALVIN-style windows (dataset_tools.annotate)",
                            created_by="limt-dataset record-play")
        else:
            attempts = Counter()
            succeeded = Counter()
            for r in results:
                attempts.update(r["attempts"])
                succeeded.update(r["succeeded"])
            write_limt_meta(root, "play", source=source, image_hw=(image_size, image_size), repo_id=play_repo_id,
                            annotated_dataset=str(out), task_attempts=dict(sorted(attempts.items())),
                            task_successes=dict(sorted(succeeded.items())), created_by="limt-dataset record-play")

    job = ShardJob(
        outputs={"play": play_out, "annotated": out}, repo_ids={"play": play_repo_id, "annotated": repo_id},
        fingerprint={"cmd": "record-play", "episodes": int(episodes), "seed": int(seed), "shards": n_shards,
                     "repo_id": repo_id, **params, "writer": WRITER_FORMAT},
        shards=specs, worker=record_shard, total=int(episodes), unit="episode", desc="record-play", finalize=finalize,
        uses_lerobot=bool(video),
    )
    results = run_sharded(job, workers=workers, overwrite=overwrite, progress_bar=progress)
    per_task = Counter()
    for r in results:
        per_task.update(r["per_task"])
    frames = sum(r["counts"]["annotated"]["frames"] for r in results)
    play_frames = sum(r["counts"]["play"]["frames"] for r in results)
    return Summary(str(out), int(episodes), frames, {
        "play_out": str(play_out), "play_frames": play_frames, "sequences": sum(r["sequences"] for r in results),
        "episodes_per_task": dict(sorted(per_task.items()))})


def record_shard(spec: dict, dirs: dict[str, Path], progress) -> dict:
    """Worker: record play sequences until this shard has ``quota`` annotated episodes."""
    rng = np.random.default_rng(np.random.SeedSequence([spec["seed"], spec["shard"]]))
    size = spec["image_size"]
    env = make_env(size)
    ctrl = make_controller(spec["noise_std"], int(rng.integers(2**31)))
    ann = EpisodeWriter(dirs["annotated"], spec["repo_id"] + "_shard", (size, size), video=spec["video"])
    play = EpisodeWriter(dirs["play"], spec["repo_id"] + "-play_shard", (size, size), video=spec["video"])
    got, sequences = 0, 0
    per_task, attempts, succeeded = Counter(), Counter(), Counter()
    max_sequences = 10 + 10 * spec["quota"]
    try:
        while got < spec["quota"]:
            if sequences >= max_sequences:
                raise DatasetToolError(f"record-play: {sequences} play sequences gave only {got} annotated windows; "
                                       "the scripted controller is not completing tasks")
            seq = play_sequence(env, ctrl, rng, spec["sequence_length"], spec["max_task_steps"])
            sequences += 1
            for task, _, _, ok in seq.attempts:
                attempts[task] += 1
                succeeded[task] += int(ok)
            play.add_episode(EpisodeData(seq.images, seq.robot_obs, seq.scene_obs, seq.actions, seq.task_names,
                                         seq.instructions, seq.segment_start, annotated=False))
            for w in annotate(seq.scene_obs, rng)[: spec["quota"] - got]:
                sl = slice(w.start, w.end + 1)
                text = _instruction(rng, w.task)
                ann.add_episode(EpisodeData(seq.images[sl], seq.robot_obs[sl], seq.scene_obs[sl], seq.actions[sl],
                                            [w.task] * w.length, [text] * w.length, annotated=True))
                per_task[w.task] += 1
                got += 1
                progress(1)
        ann.finalize()
        play.finalize()
    except BaseException:
        ann.abort()
        play.abort()
        raise
    finally:
        env.close()
    return {"units": got, "sequences": sequences, "per_task": dict(per_task), "attempts": dict(attempts),
            "succeeded": dict(succeeded)}


# ------------------------------------------------------------------------------------------------ CALVIN export
def export_calvin_split(root: str | Path, sequences: int = 2, sequence_length: int = 200, seed: int = 0,
                        image_size: int = 200, instruction_set: str = "train", noise_std: float = DEFAULT_NOISE,
                        max_task_steps: int = DEFAULT_MAX_TASK_STEPS) -> dict:
    """Write play-table rollouts in CALVIN's raw format (frames, ep_start_end_ids, scene_info, annotations
    from the registry's success rules); returns {"windows": [(start, end, instruction, task)], "frames": N}.

    ``instruction_set`` "val" labels each window with its task's validation instruction (like CALVIN's
    validation split), "train" with a random training one.
    """
    from dataset_tools.calvin_format import write_frame, write_split_meta

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    env = make_env(image_size)
    ctrl = make_controller(noise_std, int(rng.integers(2**31)))
    frame, recordings, windows = 0, [], []
    try:
        for _ in range(sequences):
            seq = play_sequence(env, ctrl, rng, sequence_length, max_task_steps)
            start = frame
            for t in range(sequence_length):
                write_frame(root, frame, seq.images[t], seq.actions[t], seq.robot_obs[t], seq.scene_obs[t],
                            extra={"actions": np.concatenate([seq.robot_obs[t, :6], seq.actions[t, 6:]])})
                frame += 1
            recordings.append((start, frame - 1))
            for w in annotate(seq.scene_obs, rng):
                task = get_task(w.task)
                text = task.val_instruction if instruction_set == "val" else _instruction(rng, w.task)
                windows.append((start + w.start, start + w.end, text, w.task))
    finally:
        env.close()
    write_split_meta(root, recordings, windows)
    return {"windows": windows, "frames": frame, "recordings": recordings}
