"""CALVIN-style automatic language annotation of a play sequence, from the task registry's success rules.

CALVIN's annotator (``calvin_agent/utils/automatic_lang_annotator_mp.py`` in CALVIN's repository)
labels 64-frame windows in which exactly one task was completed, and shortens a window by
``prior_steps`` in [16, 32) when the task was already under way in its first half. Here, on a recorded
sequence of scene states:

1. A task ``t`` is *completed at frame e* when its rule holds between the window start
   ``b = max(0, e - 63)`` and frame ``e`` but not yet between ``b`` and ``e - 1`` (the first frame it
   counts as done); a second detection of the same task within 64 frames is the same completion.
2. The window is ``[b, e]``: it ends at the completion frame and starts up to 64 frames before.
3. If any task's rule already holds between ``b`` and ``b + 32`` (something was under way or done in
   the first half), the window starts ``prior_steps`` ~ U[16, 32) frames later, as CALVIN does.
4. The window is kept only if exactly one task (``t``) holds between its start and ``e``, and it has at
   least ``min_len`` frames.

Only tasks with a state rule take part (all play-table tasks have one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from limt_lerobot.data import has_state_rule
from limt_lerobot.tasks.registry import PLAY_TASKS, get_task

MAX_WINDOW = 64
HALF = 32
PRIOR_STEPS = (16, 32)
MIN_LEN = 16


@dataclass(frozen=True)
class AnnotatedWindow:
    start: int  # inclusive
    end: int  # inclusive: the completion frame
    task: str

    @property
    def length(self) -> int:
        return self.end - self.start + 1


def annotate(
    scene_obs: np.ndarray,
    rng: np.random.Generator,
    tasks=PLAY_TASKS,
    max_window: int = MAX_WINDOW,
    min_len: int = MIN_LEN,
) -> list[AnnotatedWindow]:
    """Windows of one sequence ``scene_obs`` (T, 24) in which exactly one of ``tasks`` was completed."""
    s = np.asarray(scene_obs, np.float64)
    T = s.shape[0]
    tasks = [t for t in tasks if has_state_rule(t)]
    if T < 2:
        return []
    e = np.arange(1, T)
    b = np.maximum(0, e - max_window + 1)
    events: list[tuple[int, str]] = []
    for name in tasks:
        task = get_task(name)
        now = task.success_batch(s[b], s[e])
        before = task.success_batch(s[b], s[e - 1])
        last = -(10**9)
        for frame in e[now & ~before].tolist():
            if frame - last >= max_window:
                events.append((frame, name))
                last = frame
    events.sort()
    out = []
    for frame, name in events:
        start = max(0, frame - max_window + 1)
        mid = min(start + HALF, frame)
        if any(get_task(u).success(s[start], s[mid]) for u in tasks):
            start = start + int(rng.integers(*PRIOR_STEPS))
        if frame - start + 1 < min_len:
            continue
        holding = [u for u in tasks if get_task(u).success(s[start], s[frame])]
        if holding != [name]:
            continue
        out.append(AnnotatedWindow(start, frame, name))
    return out
