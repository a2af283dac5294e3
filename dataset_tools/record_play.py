"""``limt-dataset record-play``: play data from the built-in play table (or CALVIN's scene D), annotated the CALVIN way.

``--env playtable`` (default) records in the built-in play table with its own instructions; ``--env calvin``
records in calvin_env's scene D (``make calvin``) with CALVIN's own directives, the scripted expert working
with scene D's geometry, and rewards computed with it (``reward_geometry: calvin_d`` in ``meta/limt.json``).
``--format calvin`` writes CALVIN's raw layout instead (``episode_XXXXXXX.npz`` frames, ``ep_start_end_ids.npy``,
``scene_info.npy``, ``lang_annotations/auto_lang_ann.npy``), which ``limt-dataset convert-calvin`` reads.

Each play sequence (``dataset_tools.scripted_play``) starts from a reset and chains random play tasks:
whenever the scripted controller has finished one (or ``--max_task_steps`` passed), the next task is drawn
uniformly from the play tasks that are feasible from the current state (``Task.feasible``), excluding the one
just done. The controller acts with small Gaussian action noise (``--noise``). With ``--random_segments P``, each task is
preceded with probability P by ``--random_segment_steps`` uniform random actions (what the world model's
expert-versus-random ranking compares against, so that the world model sees their real outcomes); every frame
then stores ``limt.imitate`` (False on those frames), and behaviour cloning skips them.

Two datasets come out:

* ``--out DIR``: the annotated episodes. ``annotate`` finds, with the registry's success rules on the
  recorded scene states, windows of at most 64 frames in which exactly one task was completed (CALVIN's
  rule, shortened the way CALVIN does); each becomes one episode with a random training instruction of
  its task. ``--episodes N`` is the number of these annotated episodes: sequences are recorded until
  there are N (the surplus windows of the last sequence are dropped).
* ``DIR-play`` (``--play_out``): every recorded frame, one episode per play sequence (for tokenizer
  training). Frames carry the task the controller was doing and its instruction; rewards and success
  are those of that sub-task, success measured from the frame it began.

Both are plain LeRobot v3 datasets. Work is sharded (``--shard_episodes`` annotated episodes per shard,
each shard seeded from ``--seed`` and its index, so the result does not depend on ``--workers``),
parallel over processes, resumable and atomic; the play dataset is published first, so an existing
``--out`` means both are complete.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np

from dataset_tools.annotate import annotate
from dataset_tools.scripted_play import (
    DEFAULT_MAX_TASK_STEPS,
    DEFAULT_RANDOM_SEGMENT_STEPS,
    play_backend,
    play_sequence,
    random_instruction,
)
from dataset_tools.sharding import ShardJob, run_sharded
from limt_lerobot.data import (
    DEFAULT_IMAGE_SIZE,
    WRITER_FORMAT,
    BadInputError,
    DatasetToolError,
    EpisodeData,
    EpisodeWriter,
    Summary,
    default_repo_id,
    write_limt_meta,
)

DEFAULT_SEQUENCE_LENGTH = 360  # frames per play sequence (CALVIN's episode length)
DEFAULT_NOISE = 0.1  # action units (x 0.02 m / x 0.05 rad)
DEFAULT_SHARD_EPISODES = 25


def default_play_out(out: Path) -> Path:
    out = Path(out).absolute()
    return out.parent / f"{out.name}-play"


# ------------------------------------------------------------------------------------------------ the command
def record_play(
    out: str | Path,
    episodes: int,
    workers: int = 1,
    seed: int = 0,
    image_size: int = DEFAULT_IMAGE_SIZE,
    sequence_length: int = DEFAULT_SEQUENCE_LENGTH,
    noise_std: float = DEFAULT_NOISE,
    play_out: str | Path | None = None,
    overwrite: bool = False,
    repo_id: str | None = None,
    video: bool = False,
    shard_episodes: int = DEFAULT_SHARD_EPISODES,
    max_task_steps: int = DEFAULT_MAX_TASK_STEPS,
    progress: bool = True,
    env: str = "playtable",
    random_segments: float = 0.0,
    random_segment_steps: int = DEFAULT_RANDOM_SEGMENT_STEPS,
) -> Summary:
    """Record ``episodes`` annotated episodes (and the play they come from) in ``env``; see the module docstring."""
    backend = play_backend(env)
    out = Path(out).absolute()
    play_out = Path(play_out).absolute() if play_out else default_play_out(out)
    if episodes <= 0:
        raise BadInputError(f"--episodes must be positive, got {episodes}")
    if sequence_length < 64:
        raise BadInputError(f"--sequence_length must be at least 64 frames, got {sequence_length}")
    if image_size < 8:
        raise BadInputError(f"--image_size must be at least 8, got {image_size}")
    if play_out == out:
        raise BadInputError("--play_out must differ from --out")
    if not 0.0 <= random_segments < 1.0:
        raise BadInputError(f"--random_segments must lie in [0, 1), got {random_segments}")
    if random_segments > 0 and random_segment_steps < 1:
        raise BadInputError(f"--random_segment_steps must be positive, got {random_segment_steps}")
    repo_id = repo_id or default_repo_id(out)
    play_repo_id = default_repo_id(play_out) if repo_id == default_repo_id(out) else f"{repo_id}-play"
    n_shards = math.ceil(episodes / max(1, shard_episodes))
    quotas = [episodes // n_shards + (1 if i < episodes % n_shards else 0) for i in range(n_shards)]
    params = {
        "image_size": int(image_size),
        "sequence_length": int(sequence_length),
        "noise_std": float(noise_std),
        "max_task_steps": int(max_task_steps),
        "video": bool(video),
        "env": backend.name,
    }
    if random_segments > 0:  # only then: a recording without them keeps its fingerprint
        params.update(random_segments=float(random_segments), random_segment_steps=int(random_segment_steps))
    specs = [
        {"seed": int(seed), "shard": i, "quota": q, "repo_id": repo_id, **params}
        for i, q in enumerate(quotas)
    ]

    def finalize(name: str, root: Path, results: list[dict]) -> None:
        per_task = Counter()
        for r in results:
            per_task.update(r["per_task"])
        sequences = sum(r["sequences"] for r in results)
        source = {
            "type": backend.name,
            "seed": int(seed),
            "sequences": sequences,
            "shards": n_shards,
            **params,
        }
        if name == "annotated":
            write_limt_meta(
                root,
                "annotated",
                source=source,
                image_hw=(image_size, image_size),
                reward_geometry=backend.geometry,
                repo_id=repo_id,
                episodes_per_task=dict(sorted(per_task.items())),
                play_dataset=str(play_out),
                annotation="CALVIN-style windows (dataset_tools.annotate)",
                created_by="limt-dataset record-play",
            )
        else:
            attempts = Counter()
            succeeded = Counter()
            for r in results:
                attempts.update(r["attempts"])
                succeeded.update(r["succeeded"])
            write_limt_meta(
                root,
                "play",
                source=source,
                image_hw=(image_size, image_size),
                reward_geometry=backend.geometry,
                repo_id=play_repo_id,
                annotated_dataset=str(out),
                task_attempts=dict(sorted(attempts.items())),
                task_successes=dict(sorted(succeeded.items())),
                created_by="limt-dataset record-play",
            )

    job = ShardJob(
        outputs={"play": play_out, "annotated": out},
        repo_ids={"play": play_repo_id, "annotated": repo_id},
        fingerprint={
            "cmd": "record-play",
            "episodes": int(episodes),
            "seed": int(seed),
            "shards": n_shards,
            "repo_id": repo_id,
            **params,
            "writer": WRITER_FORMAT,
        },
        shards=specs,
        worker=record_shard,
        total=int(episodes),
        unit="episode",
        desc="record-play",
        finalize=finalize,
        uses_lerobot=bool(video),
    )
    results = run_sharded(job, workers=workers, overwrite=overwrite, progress_bar=progress)
    per_task = Counter()
    for r in results:
        per_task.update(r["per_task"])
    frames = sum(r["counts"]["annotated"]["frames"] for r in results)
    play_frames = sum(r["counts"]["play"]["frames"] for r in results)
    return Summary(
        str(out),
        int(episodes),
        frames,
        {
            "play_out": str(play_out),
            "play_frames": play_frames,
            "sequences": sum(r["sequences"] for r in results),
            "episodes_per_task": dict(sorted(per_task.items())),
        },
    )


def record_shard(spec: dict, dirs: dict[str, Path], progress) -> dict:
    """Worker: record play sequences until this shard has ``quota`` annotated episodes."""
    rng = np.random.default_rng(np.random.SeedSequence([spec["seed"], spec["shard"]]))
    size = spec["image_size"]
    backend = play_backend(spec.get("env", "playtable"))
    env = backend.make_env(size)
    ctrl = backend.make_controller(spec["noise_std"], int(rng.integers(2**31)))
    geo = backend.geometry
    p_random = float(spec.get("random_segments", 0.0))
    flagged = p_random > 0  # then every episode stores limt.imitate
    ann = EpisodeWriter(
        dirs["annotated"],
        spec["repo_id"] + "_shard",
        (size, size),
        video=spec["video"],
        geometry=geo,
        imitate=flagged,
    )
    play = EpisodeWriter(
        dirs["play"],
        spec["repo_id"] + "-play_shard",
        (size, size),
        video=spec["video"],
        geometry=geo,
        imitate=flagged,
    )
    got, sequences = 0, 0
    per_task, attempts, succeeded = Counter(), Counter(), Counter()
    max_sequences = 10 + 10 * spec["quota"]
    try:
        while got < spec["quota"]:
            if sequences >= max_sequences:
                raise DatasetToolError(
                    f"record-play: {sequences} play sequences gave only {got} annotated windows; "
                    "the scripted controller is not completing tasks"
                )
            seq = play_sequence(
                env,
                ctrl,
                rng,
                spec["sequence_length"],
                spec["max_task_steps"],
                backend=backend,
                random_segments=p_random,
                random_segment_steps=int(spec.get("random_segment_steps", DEFAULT_RANDOM_SEGMENT_STEPS)),
            )
            sequences += 1
            for task, _, _, ok in seq.attempts:
                attempts[task] += 1
                succeeded[task] += int(ok)
            play.add_episode(
                EpisodeData(
                    seq.images,
                    seq.robot_obs,
                    seq.scene_obs,
                    seq.actions,
                    seq.task_names,
                    seq.instructions,
                    seq.segment_start,
                    annotated=False,
                    imitate=seq.imitate,
                )
            )
            for w in annotate(seq.scene_obs, rng, tasks=backend.tasks)[: spec["quota"] - got]:
                sl = slice(w.start, w.end + 1)
                text = random_instruction(rng, w.task, backend)
                ann.add_episode(
                    EpisodeData(
                        seq.images[sl],
                        seq.robot_obs[sl],
                        seq.scene_obs[sl],
                        seq.actions[sl],
                        [w.task] * w.length,
                        [text] * w.length,
                        annotated=True,
                        imitate=None if seq.imitate is None else seq.imitate[sl],
                    )
                )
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
    return {
        "units": got,
        "sequences": sequences,
        "per_task": dict(per_task),
        "attempts": dict(attempts),
        "succeeded": dict(succeeded),
    }


# ------------------------------------------------------------------------------------------------ CALVIN export
def export_calvin_split(
    root: str | Path,
    sequences: int = 2,
    sequence_length: int = 200,
    seed: int = 0,
    image_size: int = 200,
    instruction_set: str = "train",
    noise_std: float = DEFAULT_NOISE,
    max_task_steps: int = DEFAULT_MAX_TASK_STEPS,
    env: str = "playtable",
    min_windows: int = 0,
    progress: bool = False,
) -> dict:
    """Write rollouts of ``env`` in CALVIN's raw format (frames, ep_start_end_ids, scene_info, annotations from
    the registry's success rules); returns {"windows": [(start, end, instruction, task)], "frames": N}.

    At least ``sequences`` play sequences are recorded, more until there are ``min_windows`` annotated windows.
    ``instruction_set`` "val" labels each window with its task's validation instruction (like CALVIN's
    validation split), "train" with a random training one (CALVIN's own directives with ``env="calvin"``).
    """
    from tqdm import tqdm

    from dataset_tools.calvin_format import write_frame, write_split_meta

    backend = play_backend(env)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    sim = backend.make_env(image_size)
    ctrl = backend.make_controller(noise_std, int(rng.integers(2**31)))
    frame, recordings, windows = 0, [], []
    bar = tqdm(
        total=max(sequences, 1), unit="sequence", desc=f"record {env} (CALVIN layout)", disable=not progress
    )
    try:
        while len(recordings) < sequences or len(windows) < min_windows:
            if len(recordings) >= 10 * max(sequences, 1) + 10 * min_windows:
                raise DatasetToolError(
                    f"{len(recordings)} play sequences gave only {len(windows)} annotated windows"
                )
            seq = play_sequence(sim, ctrl, rng, sequence_length, max_task_steps, backend=backend)
            start = frame
            for t in range(sequence_length):
                write_frame(
                    root,
                    frame,
                    seq.images[t],
                    seq.actions[t],
                    seq.robot_obs[t],
                    seq.scene_obs[t],
                    extra={"actions": np.concatenate([seq.robot_obs[t, :6], seq.actions[t, 6:]])},
                )
                frame += 1
            recordings.append((start, frame - 1))
            for w in annotate(seq.scene_obs, rng, tasks=backend.tasks):
                text = (
                    backend.val_instruction(w.task)
                    if instruction_set == "val"
                    else random_instruction(rng, w.task, backend)
                )
                windows.append((start + w.start, start + w.end, text, w.task))
            bar.update(1)
    finally:
        bar.close()
        sim.close()
    write_split_meta(root, recordings, windows)
    return {"windows": windows, "frames": frame, "recordings": recordings}


def record_calvin_split(
    out: str | Path,
    episodes: int,
    seed: int = 0,
    image_size: int = 200,
    sequence_length: int = DEFAULT_SEQUENCE_LENGTH,
    noise_std: float = DEFAULT_NOISE,
    max_task_steps: int = DEFAULT_MAX_TASK_STEPS,
    env: str = "calvin",
    overwrite: bool = False,
    progress: bool = True,
) -> Summary:
    """``record-play --format calvin``: at least ``episodes`` annotated windows written in CALVIN's raw layout at
    ``out``, published atomically (a temporary sibling renamed into place once complete)."""
    from limt_lerobot.data import check_output, publish, temp_sibling

    if episodes <= 0:
        raise BadInputError(f"--episodes must be positive, got {episodes}")
    if sequence_length < 64:
        raise BadInputError(f"--sequence_length must be at least 64 frames, got {sequence_length}")
    out = check_output(Path(out).absolute(), overwrite)
    tmp = temp_sibling(out, "record")
    try:
        info = export_calvin_split(
            tmp,
            sequences=1,
            sequence_length=sequence_length,
            seed=seed,
            image_size=image_size,
            noise_std=noise_std,
            max_task_steps=max_task_steps,
            env=env,
            min_windows=episodes,
            progress=progress,
        )
        publish(tmp, out, overwrite)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    per_task = Counter(task for _, _, _, task in info["windows"])
    return Summary(
        str(out),
        len(info["windows"]),
        info["frames"],
        {
            "format": "calvin",
            "env": env,
            "recordings": len(info["recordings"]),
            "episodes_per_task": dict(sorted(per_task.items())),
        },
    )
