"""``limt-dataset record-play``: play data from the built-in play table (or CALVIN's scene D), annotated the CALVIN way.

``--env playtable`` (default) records in the built-in play table with its own instructions; ``--env calvin``
records in calvin_env's scene D (``make calvin``) with CALVIN's own directives, the scripted expert working
with scene D's geometry, and rewards computed with it (``reward_geometry: calvin_d`` in ``meta/limt.json``).
``--format calvin`` writes CALVIN's raw layout instead (``episode_XXXXXXX.npz`` frames, ``ep_start_end_ids.npy``,
``scene_info.npy``, ``lang_annotations/auto_lang_ann.npy``), which ``limt-dataset convert-calvin`` reads.

Each play sequence starts from a reset and chains random play tasks: whenever the scripted controller
has finished one (or ``--max_task_steps`` passed), the next task is drawn uniformly from the play tasks
that are feasible from the current state (``Task.feasible``), excluding the one just done. The
controller acts with small Gaussian action noise (``--noise``). With ``--random_segments P``, each task is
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

import contextlib
import math
import os
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset_tools.annotate import annotate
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
from limt_lerobot.tasks.registry import PLAY_TASKS, get_task

ENVS = ("playtable", "calvin")

DEFAULT_SEQUENCE_LENGTH = 360  # frames per play sequence (CALVIN's episode length)
DEFAULT_NOISE = 0.1  # action units (x 0.02 m / x 0.05 rad)
DEFAULT_MAX_TASK_STEPS = 200
DEFAULT_SHARD_EPISODES = 25
DEFAULT_RANDOM_SEGMENT_STEPS = 16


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
    imitate: np.ndarray | None = None  # (T,) bool: False on random-action frames (None: no random segments)


@dataclass(frozen=True)
class PlayBackend:
    """Where play is recorded: the env, the tasks its scripted expert performs there, their instructions and
    the geometry its rewards use."""

    name: str
    tasks: tuple[str, ...]
    geometry: str

    def make_env(self, image_size: int):
        with _quiet_stdout():
            if self.name == "calvin":
                from limt_lerobot.envs.calvin import CalvinEnv

                return CalvinEnv(task=self.tasks[0], image_size=image_size, terminate_on_success=False)
            from limt_lerobot.envs.playtable import PlayTableEnv

            return PlayTableEnv(task=self.tasks[0], image_size=image_size, terminate_on_success=False)

    def make_controller(self, noise_std: float, seed: int):
        from limt_lerobot.envs.scripted import ScriptedController

        if self.name == "calvin":  # CALVIN's robot neither bounds its target pose nor lets it lead
            return ScriptedController(
                noise_std=noise_std, seed=seed, geometry=self.geometry, max_target_lead=None, workspace=None
            )
        return ScriptedController(noise_std=noise_std, seed=seed)

    def train_instructions(self, task: str) -> tuple[str, ...]:
        if self.name == "calvin":
            from limt_lerobot.tasks import calvin_language

            return calvin_language.train_instructions(task)
        return get_task(task).train_instructions

    def val_instruction(self, task: str) -> str:
        if self.name == "calvin":
            from limt_lerobot.tasks import calvin_language

            return calvin_language.val_instruction(task)
        return get_task(task).val_instruction


def play_backend(env: str) -> PlayBackend:
    """The recorder's backend for ``--env`` (``playtable`` or ``calvin``)."""
    if env == "playtable":
        return PlayBackend("playtable", PLAY_TASKS, "playtable")
    if env == "calvin":
        from limt_lerobot.envs.calvin import CALVIN_PLAY_TASKS, GEOMETRY, require_calvin_env

        require_calvin_env()
        return PlayBackend("calvin", CALVIN_PLAY_TASKS, GEOMETRY)
    raise BadInputError(f"--env must be one of {', '.join(ENVS)}, got {env!r}")


def _pick(
    rng: np.random.Generator,
    scene_obs: np.ndarray,
    exclude: str | None,
    tasks=PLAY_TASKS,
    geometry: str | None = None,
) -> str:
    feasible = [t for t in tasks if t != exclude and get_task(t).feasible(scene_obs, geometry)]
    if not feasible:
        feasible = [t for t in tasks if t != exclude]
    return feasible[int(rng.integers(len(feasible)))]


def _instruction(rng: np.random.Generator, task: str, backend: PlayBackend | None = None) -> str:
    train = (backend or play_backend("playtable")).train_instructions(task)
    return train[int(rng.integers(len(train)))]


def play_sequence(
    env,
    controller,
    rng: np.random.Generator,
    length: int,
    max_task_steps: int = DEFAULT_MAX_TASK_STEPS,
    tasks=PLAY_TASKS,
    backend: PlayBackend | None = None,
    random_segments: float = 0.0,
    random_segment_steps: int = DEFAULT_RANDOM_SEGMENT_STEPS,
) -> PlaySequence:
    """Record ``length`` frames of chained play tasks in ``env`` (a PlayTableEnv, or a CalvinEnv with the
    calvin ``backend``, whose tasks and instructions are then used). With ``random_segments`` = p, each task
    (the first included) is preceded with probability p by ``random_segment_steps`` uniform random actions (the
    diagnostics' random baseline), labeled with that task and flagged in ``imitate``; with p = 0 the random
    stream, and so the recording, is that of a recorder without the option."""
    if backend is not None:
        tasks = backend.tasks
    geometry = backend.geometry if backend is not None else None
    first = tasks[int(rng.integers(len(tasks)))]
    obs, _ = env.reset(seed=int(rng.integers(2**31)), options={"task": first})
    h, w = obs["pixels"].shape[:2]
    images = np.empty((length, h, w, 3), np.uint8)
    robot = np.empty((length, 15), np.float32)
    scene = np.empty((length, 24), np.float32)
    actions = np.empty((length, 7), np.float32)
    names, texts = [], []
    seg = np.zeros(length, np.int64)
    imitate = np.ones(length, bool)
    attempts = []

    def random_steps() -> int:
        return random_segment_steps if random_segments > 0 and rng.random() < random_segments else 0

    task, text, start, success = first, _instruction(rng, first, backend), 0, False
    controller.reset(task, seed=int(rng.integers(2**31)))
    env.set_task(task, text)
    flail = random_steps()
    for t in range(length):
        images[t], robot[t], scene[t] = obs["pixels"], obs["robot_obs"], obs["scene_obs"]
        if flail:
            a = rng.uniform(-1.0, 1.0, 7).astype(np.float32)
            imitate[t] = False
        else:
            a = np.asarray(controller.act(obs), np.float32)
        actions[t] = a
        names.append(task)
        texts.append(text)
        seg[t] = start
        obs, _, _, _, info = env.step(a)
        if flail:
            flail -= 1
            if not flail:  # the expert starts the task from wherever the random actions left the scene
                start, success = t + 1, False
                controller.reset(task, seed=int(rng.integers(2**31)))
            continue
        success = success or bool(info.get("is_success"))
        if controller.done or t + 1 - start >= max_task_steps:
            attempts.append((task, start, t + 1 - start, success))
            task = _pick(rng, obs["scene_obs"], task, tasks, geometry)
            text, start, success = _instruction(rng, task, backend), t + 1, False
            controller.reset(task, seed=int(rng.integers(2**31)))
            env.set_task(task, text)
            flail = random_steps()
    attempts.append((task, start, length - start, success))
    return PlaySequence(
        images, robot, scene, actions, names, texts, seg, attempts, imitate if random_segments > 0 else None
    )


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
                text = _instruction(rng, w.task, backend)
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
                    else _instruction(rng, w.task, backend)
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
