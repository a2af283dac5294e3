"""Where things are, per environment: the positions that rewards, feasible resets and the scripted expert use.

The task registry's success rules read joint values and light states only, which CALVIN's scene D and the
built-in play table share. Everything positional differs between them: the play table moved the switch
tower and the button so the pybullet_data Panda can reach them (``scene.py``), while CALVIN's own scene D
and its longer-finger Panda put them elsewhere. A :class:`Geometry` holds one environment's positions;
``GEOMETRIES`` names each one, and a dataset records the name its rewards were computed with
(``meta/limt.json`` ``reward_geometry``).

* ``playtable``: the play table's own numbers (``limt_lerobot.tasks.scene``, which ``envs/playtable.py`` builds).
* ``calvin_d``: CALVIN's scene D, measured once from calvin_env's simulator (commit 797142c) by ray casts against
  the collision geometry of the table's drawer, slide, button and switch links and the robot's finger links;
  ``tests/test_calvin_real.py::test_calvin_geometry_matches_the_sim_and_zeroes_the_distance_term`` casts the
  same rays whenever calvin_env is installed and fails if the numbers below no longer match the sim.

A fixture's contact point is a point at the joint's zero position plus the world direction it travels per
metre of joint motion (``Fixture``); the TCP goes there to work the fixture.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from limt_lerobot.tasks import scene as S


@dataclass(frozen=True)
class Fixture:
    """A contact point: ``point`` at joint value 0, moving ``direction`` (world, per metre of joint)."""

    point: tuple[float, float, float]
    direction: tuple[float, float, float]

    def at(self, joint_value: float) -> np.ndarray:
        return np.asarray(self.point, np.float64) + float(joint_value) * np.asarray(
            self.direction, np.float64
        )


@dataclass(frozen=True)
class Geometry:
    """One environment's positions (metres, world frame; see the module docstring).

    ``slider_push_offset``: how far beside the door handle (in x) the closed fingers stand to push it.
    ``switch_press_offset``: where the TCP sits to press the switch down, relative to its contact point.
    ``switch_grasp``: whether the expert grasps the switch knob and lifts it (the play table's upright knob)
    or pushes the knob's front face along its rail with closed fingers (CALVIN's wide slanted bar).
    ``block_areas`` / ``push_start_areas``: (x range, y range) where blocks spawn / where a block can start
    for a push task with room for 0.1 m that way. ``door_margin``: how far a door's threshold must stay
    inside its joint range for a start state to count as feasible. ``tcp_euler``: the hand pointing down.
    ``travel_z``: the scripted expert's travel height (above blocks, button and handles, below the shelf);
    ``drawer_above_z``: the height from which it descends onto the drawer handle.
    """

    name: str
    drawer_handle: Fixture
    slider_handle: Fixture
    button_top: Fixture
    switch_handle: Fixture
    slider_push_offset: float
    switch_press_offset: tuple[float, float, float]
    switch_grasp: bool = True
    block_areas: dict = field(default_factory=dict)
    push_start_areas: dict = field(default_factory=dict)
    door_margin: float = 0.03
    tcp_euler: tuple[float, float, float] = S.EULER_DOWN
    travel_z: float = 0.60
    drawer_above_z: float = 0.47
    source: str = ""


PLAYTABLE = Geometry(
    name="playtable",
    drawer_handle=Fixture(*S.DRAWER_HANDLE),
    slider_handle=Fixture(*S.SLIDER_HANDLE),
    button_top=Fixture(*S.BUTTON_TOP),
    switch_handle=Fixture(*S.SWITCH_HANDLE),
    slider_push_offset=0.046,
    switch_press_offset=(0.0, 0.0, 0.017),
    block_areas=dict(S.BLOCK_AREAS),
    push_start_areas=dict(S.PUSH_START_AREAS),
    source="limt_lerobot/tasks/scene.py (the play table is built from these numbers)",
)

# CALVIN's scene D (calvin_env 797142c, global_scaling 0.8), measured from the sim's collision geometry (ray casts
# against the table's links at joint value 0) and its robot (the panda_longer_finger's fingertips reach 1.9 cm
# below its ``tcp`` link with the hand pointing down):
# - drawer: the closed fingers in the 5.5 cm gap between the handle bar (y -0.262..-0.238, z 0.345..0.381,
#   x 0.06..0.30) and the drawer's face (y -0.183); the drawer opens towards -y;
# - slide: the handle (x 0.020..0.062, y -0.031..0.0, z 0.50..0.54); the door moves -x as the joint grows;
# - button: its top at z 0.485 around (-0.12, -0.12), pressed along -z;
# - switch: a 12 cm wide bar (x 0.24..0.36) whose front face is at y 0.003..0.017, bottom z 0.505 and top z
#   0.546, sliding along its rail (0, 0.5, 0.866) (the joint's axis through its rpy); the TCP stands in front of
#   the face (at x 0.26, where the arm reaches it with the hand down) to push it up, and on its top (press
#   offset) to push it down.
CALVIN_D = Geometry(
    name="calvin_d",
    drawer_handle=Fixture((0.18, -0.21, 0.365), (0.0, -1.0, 0.0)),
    slider_handle=Fixture((0.041, -0.015, 0.53), (-1.0, 0.0, 0.0)),
    button_top=Fixture((-0.12, -0.12, 0.504), (0.0, 0.0, -1.0)),
    switch_handle=Fixture((0.26, -0.016, 0.525), (0.0, 0.5, 0.866)),
    slider_push_offset=0.046,
    switch_press_offset=(0.0, 0.036, 0.04),
    switch_grasp=False,
    block_areas={
        "table": ((0.0, 0.35), (-0.15, -0.03)),
        "slider_left": ((-0.32, -0.16), (0.05, 0.12)),
        "slider_right": ((-0.05, 0.13), (0.05, 0.12)),
    },
    push_start_areas={
        "left": ((0.12, 0.32), (-0.15, -0.085)),
        "right": ((0.0, 0.25), (-0.15, -0.085)),
    },
    source="calvin_env 797142c scene D: ray casts against its collision geometry (tests/test_calvin_real.py)",
)

GEOMETRIES: dict[str, Geometry] = {g.name: g for g in (PLAYTABLE, CALVIN_D)}
DEFAULT_GEOMETRY = PLAYTABLE.name


def get_geometry(name: str | Geometry | None = None) -> Geometry:
    """The geometry called ``name`` (None: the play table's); a ValueError names the known ones otherwise."""
    if isinstance(name, Geometry):
        return name
    if name is None:
        return PLAYTABLE
    try:
        return GEOMETRIES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown geometry {name!r}; known: {', '.join(GEOMETRIES)}") from None
