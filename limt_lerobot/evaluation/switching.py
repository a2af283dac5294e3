"""Task switching (the paper's task-switching figure): the instruction changes mid-episode and each segment's
success is measured from the state at the switch."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from limt_lerobot.evaluation.rollouts import Actor, TaskEnvs, env_instructions, step_success
from limt_lerobot.tasks.registry import get_task

DEFAULT_SWITCH_SEQUENCE = ("turn_on_lightbulb", "move_slider_left", "move_slider_right")


@dataclass
class SwitchSegment:
    task: str
    instruction: str
    feasible: bool  # the task's start condition held when it was given
    success: bool
    success_step: int | None
    frames: list[np.ndarray] = field(default_factory=list, repr=False)


def _start_ok(scene: np.ndarray, sequence: Sequence[str], geometry: str | None = None) -> bool:
    """Whether a start state suits a task sequence: every task whose scene element no earlier task of the
    sequence moves must be feasible from the start (e.g. lightbulb -> slider left -> slider right needs a
    slider that can move left; moving it right again then follows from the second task)."""
    used = set()
    for name in sequence:
        task = get_task(name)
        elem = task.reward.scene_index
        if elem not in used and not task.feasible(scene, geometry):
            return False
        used.add(elem)
    return True


def task_switching(
    actor: Actor,
    env_cfg,
    sequence: Sequence[str] = DEFAULT_SWITCH_SEQUENCE,
    steps_per_task: int = 50,
    repeats: int = 1,
    seed: int = 20_000,
    out: str | Path | None = None,
    progress: bool = False,
) -> dict:
    """Change the instruction mid-episode (the paper's task-switching figure): each task of ``sequence`` gets
    ``steps_per_task`` steps with its validation instruction, then the env switches task (``set_task``; its
    success is measured from the state at the switch). ``repeats`` episodes; the first is drawn (``out``:
    a ``.png`` strip of frames per segment, or a ``.gif``). Returns per-segment success rates and the
    segments of every repeat."""
    sequence = tuple(sequence)
    if len(sequence) < 2:
        raise ValueError(f"task switching needs at least two tasks, got {sequence}")
    for t in sequence:
        get_task(t)
    total = steps_per_task * len(sequence)
    geometry = getattr(env_cfg, "reward_geometry", None)  # the env's positions (feasibility)
    episodes: list[list[SwitchSegment]] = []
    with TaskEnvs(env_cfg, sequence[:1], 1, split="val", max_steps=total) as envs:
        vec = envs.vecs[0]
        s = seed
        for rep in range(repeats):
            for _ in range(100):  # a start state that suits the whole sequence
                obs, _ = vec.reset(seed=[s])
                s += 1
                if _start_ok(obs["scene_obs"][0], sequence, geometry):
                    break
            actor.reset()
            segments = []
            for k, task in enumerate(sequence):
                if k > 0:  # the env's own validation instruction of the task (the play table's, or CALVIN's)
                    vec.call("set_task", task)
                text = env_instructions(vec)[0]
                seg = SwitchSegment(
                    task, text, bool(get_task(task).feasible(obs["scene_obs"][0], geometry)), False, None
                )
                if rep == 0:
                    seg.frames.append(np.asarray(obs["pixels"][0]).copy())
                for t in range(steps_per_task):
                    a = np.asarray(actor.act(obs, [text]), np.float32)
                    obs, _, term, trunc, info = vec.step(a)
                    ok = bool(step_success(info, term | trunc, 1)[0])
                    if ok and not seg.success:
                        seg.success, seg.success_step = True, t + 1
                    if rep == 0:
                        seg.frames.append(np.asarray(obs["pixels"][0]).copy())
                segments.append(seg)
            episodes.append(segments)
    rates = {f"{k}:{t}": float(np.mean([ep[k].success for ep in episodes])) for k, t in enumerate(sequence)}
    result = {
        "sequence": list(sequence),
        "steps_per_task": steps_per_task,
        "repeats": repeats,
        "segment_success": rates,
        "episodes": [
            [
                {
                    "task": g.task,
                    "instruction": g.instruction,
                    "feasible": g.feasible,
                    "success": g.success,
                    "success_step": g.success_step,
                }
                for g in ep
            ]
            for ep in episodes
        ],
    }
    if out is not None:
        from limt_lerobot.evaluation import viz

        out = Path(out)
        segs = [(g.task, g.instruction, g.success, g.frames) for g in episodes[0]]
        if out.suffix.lower() == ".gif":
            viz.save_switching_gif(segs, out)
        else:
            viz.save_switching_strip(segs, out)
        result["figure"] = str(out)
    return result
