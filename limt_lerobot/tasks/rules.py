"""Success rules of the tasks, one small dataclass per kind, each owning everything its kind decides.

A rule answers three questions about its task so that no other module has to switch on task names:

* ``success(start, now)``: CALVIN's predicate (``calvin_env/envs/tasks.py`` semantics) on the scene state at
  the episode start (or last task switch) and now;
* ``feasible(scene_obs, geometry)``: whether the task can succeed from a start state in an environment;
* ``start_draw(draw, rng)``: how the play table changes its uniform start-state draw so the task is
  feasible from it.

The env and the scripted controller dispatch on the rule's type and fields (a door rule's ``door``
and direction, a light rule's ``light`` and target state, a push rule's block and side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar, Literal

import numpy as np

from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.geometry import Geometry

# CALVIN's thresholds
DOOR_THRESHOLDS = {"drawer": 0.12, "slider": 0.15}
PUSH_DISTANCE = 0.10
ROTATE_DEGREES = 60.0
LIFT_HEIGHT = 0.05
ON_SURFACE_TOLERANCE = 0.02  # a pushed block must stay on the surface (no lifting)
_DOOR_INDEX = {"drawer": S.DRAWER, "slider": S.SLIDER}
_LIGHT_INDEX = {"lightbulb": S.LIGHTBULB, "led": S.LED}
NO_STATE_RULE = (
    "no state-based success rule: CALVIN decides it with contact information, so its success "
    "comes from the dataset's annotations"
)


@dataclass(frozen=True)
class StartDraw:
    """The play table's start state before physics: fixture joints, the LED state and, for a push task,
    the block that starts in the push start area of ``push_side`` (``"left"`` or ``"right"``)."""

    slider: float
    drawer: float
    switch: float
    led: int
    pushed: str | None = None
    push_side: str | None = None


@dataclass(frozen=True)
class Rule:
    """Base of the rule kinds; ``state_based`` is False where CALVIN decides success with contacts."""

    kind: ClassVar[str]
    state_based: ClassVar[bool] = True

    def success(self, start: np.ndarray, now: np.ndarray) -> np.ndarray:
        """(..., 24) float64 start and current scene states -> (...,) bool."""
        raise NotImplementedError

    def feasible(self, s: np.ndarray, geo: Geometry) -> bool:
        return True

    def start_draw(self, draw: StartDraw, rng: np.random.Generator) -> StartDraw:
        """``draw`` (uniform over the scene) changed where this task needs it (its own draws from ``rng``)."""
        return draw


@dataclass(frozen=True)
class ContactRule(Rule):
    """No state-based rule: CALVIN's annotations decide success (place, stack, unstack, push into drawer)."""

    kind: ClassVar[str] = "contact"
    state_based: ClassVar[bool] = False

    def success(self, start, now):
        raise ValueError(NO_STATE_RULE)


@dataclass(frozen=True)
class DoorRule(Rule):
    """move_door_rel: the drawer or slider joint moves by more than ``threshold`` (its sign is the direction).
    The play table starts the joint in ``start`` (a range)."""

    kind: ClassVar[str] = "door"
    door: Literal["drawer", "slider"]
    threshold: float
    start: tuple[float, float]

    @property
    def index(self) -> int:
        return _DOOR_INDEX[self.door]

    @property
    def opening(self) -> bool:
        """True when the joint must grow (drawer out, slider to the left)."""
        return self.threshold > 0

    def success(self, start, now):
        delta = now[..., self.index] - start[..., self.index]
        return delta > self.threshold if self.threshold > 0 else delta < self.threshold

    def feasible(self, s, geo):
        lo, hi = S.JOINT_RANGES[self.door]
        th, q = self.threshold, s[self.index]
        return bool(q + th < hi - geo.door_margin) if th > 0 else bool(q + th > lo + geo.door_margin)

    def start_draw(self, draw, rng):
        return replace(draw, **{self.door: rng.uniform(*self.start)})


@dataclass(frozen=True)
class LightRule(Rule):
    """toggle_light: the light is in state ``frm`` at the start and ``to`` now. The play table starts the
    lightbulb's switch in ``switch_start`` (a range) and the LED (toggled by the button) in state ``frm``."""

    kind: ClassVar[str] = "light"
    light: Literal["lightbulb", "led"]
    frm: int
    to: int
    switch_start: tuple[float, float] | None = None

    @property
    def index(self) -> int:
        return _LIGHT_INDEX[self.light]

    def success(self, start, now):
        return (np.round(start[..., self.index]) == self.frm) & (np.round(now[..., self.index]) == self.to)

    def feasible(self, s, geo):
        return bool(round(s[self.index]) == self.frm)

    def start_draw(self, draw, rng):
        if self.light == "led":
            return replace(draw, led=self.frm)
        return replace(draw, switch=rng.uniform(*self.switch_start))


@dataclass(frozen=True)
class BlockRule(Rule):
    """Base of the rules on one block's pose (``scene_obs[BLOCK_SLICES[block]]``: x, y, z, euler)."""

    block: str

    @property
    def sl(self) -> slice:
        return S.BLOCK_SLICES[self.block]

    def feasible(self, s, geo):
        """On the table area (5 cm slack): where CALVIN's rotate and lift tasks start."""
        (x0, x1), (y0, y1) = geo.block_areas["table"]
        x, y = s[self.sl.start], s[self.sl.start + 1]
        return bool(x0 - 0.05 <= x <= x1 + 0.05 and y0 - 0.05 <= y <= y1 + 0.05)


@dataclass(frozen=True)
class PushRule(BlockRule):
    """The block moves more than ``PUSH_DISTANCE`` along x in ``direction`` (-1 left, +1 right) and stays on
    the surface; it starts in the geometry's push start area of that side (room for the push, hand clear)."""

    kind: ClassVar[str] = "push"
    direction: float

    @property
    def side(self) -> str:
        return "left" if self.direction < 0 else "right"

    def success(self, start, now):
        i = self.sl.start
        on_surface = np.abs(now[..., i + 2] - start[..., i + 2]) < ON_SURFACE_TOLERANCE
        return (self.direction * (now[..., i] - start[..., i]) > PUSH_DISTANCE) & on_surface

    def feasible(self, s, geo):
        (x0, x1), (y0, y1) = geo.push_start_areas[self.side]
        return bool(x0 <= s[self.sl.start] <= x1 and y0 <= s[self.sl.start + 1] <= y1)

    def start_draw(self, draw, rng):
        return replace(draw, pushed=self.block, push_side=self.side)


@dataclass(frozen=True)
class RotateRule(BlockRule):
    """The block's yaw turns by more than ``ROTATE_DEGREES`` in ``direction`` (+1: counter-clockwise)."""

    kind: ClassVar[str] = "rotate"
    direction: float

    def success(self, start, now):
        dyaw = _wrap(now[..., self.sl.start + 5] - start[..., self.sl.start + 5])
        return self.direction * np.degrees(dyaw) > ROTATE_DEGREES


@dataclass(frozen=True)
class LiftRule(BlockRule):
    """The block rises more than ``LIFT_HEIGHT`` above its start."""

    kind: ClassVar[str] = "lift"

    def success(self, start, now):
        return now[..., self.sl.start + 2] - start[..., self.sl.start + 2] > LIFT_HEIGHT


def _wrap(angle):
    return (angle + math.pi) % (2 * math.pi) - math.pi
