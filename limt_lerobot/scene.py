"""Geometry and state layout of the play table (shaped like CALVIN's environment D).

One place for the facts that the environment, the task registry, the rewards and the scripted
controller all need: CALVIN's ``scene_obs`` / ``robot_obs`` layouts, the joint ranges of scene D
(URDF limits x 0.8 global scaling) and the world positions the end effector must reach to work each
fixture. World frame: the table is at the origin, the robot base sits at (-0.34, -0.46, 0.24) and
faces +y; "left" from the robot's view is -x. Positions are metres, angles radians.

The contact points below are where the tool-centre point (TCP) goes to manipulate a fixture, as a
point at the joint's zero position plus a direction the point travels per metre of joint motion.
"""

from __future__ import annotations

import math

# ---------------------------------------------------------------- scene_obs layout (24,)
SLIDER = 0  # sliding door joint, 0 = right, 0.28 = left
DRAWER = 1  # drawer joint, 0 = closed, 0.22 = open
BUTTON = 2  # button joint (pressed depth)
SWITCH = 3  # switch joint, > SWITCH_THRESHOLD = lightbulb on
LIGHTBULB = 4  # lightbulb logical state (1 on, 0 off)
LED = 5  # green LED logical state (1 on, 0 off)
BLOCKS = ("red", "blue", "pink")  # scene D order
BLOCK_SLICES = {name: slice(6 + 6 * i, 12 + 6 * i) for i, name in enumerate(BLOCKS)}  # xyz + euler xyz
SCENE_OBS_DIM = 24

# ---------------------------------------------------------------- robot_obs layout (15,)
TCP_POS = slice(0, 3)
TCP_EULER = slice(3, 6)
GRIPPER_WIDTH = 6
ARM_JOINTS = slice(7, 14)
GRIPPER_ACTION = 14
ROBOT_OBS_DIM = 15
PROPRIO_DIM = 7  # robot_obs[:7]: the paper's proprioception

# ---------------------------------------------------------------- joint ranges (scene D, x0.8)
JOINT_RANGES = {
    "slider": (0.0, 0.28),
    "drawer": (0.0, 0.22),
    "button": (0.0, 0.02),
    "switch": (0.0, 0.088),
}
SWITCH_THRESHOLD = 0.5 * (JOINT_RANGES["switch"][0] + JOINT_RANGES["switch"][1])  # lightbulb on above
BUTTON_THRESHOLD = 0.5 * (JOINT_RANGES["button"][0] + JOINT_RANGES["button"][1])  # LED toggles on rising edge

# ---------------------------------------------------------------- robot
ROBOT_BASE_POS = (-0.34, -0.46, 0.24)
# CALVIN's neutral evaluation pose (robot_obs layout).
NEUTRAL_ROBOT_OBS = (
    0.02587, -0.23131, 0.57128, 3.09045, -0.02909, 1.50014, 0.08,
    -1.21779, 1.03988, 2.11978, -2.34205, -0.87016, 1.64119, 0.55345, 1.0,
)
EULER_DOWN = (math.pi, 0.0, math.pi / 2)  # gripper pointing down, fingers closing along world x
CONTROL_HZ = 30
PHYSICS_HZ = 240
ACTION_REPEAT = PHYSICS_HZ // CONTROL_HZ
MAX_REL_POS = 0.02  # metres per step at |action| = 1 (CALVIN)
MAX_REL_ORN = 0.05  # radians per step at |action| = 1 (CALVIN)

# ---------------------------------------------------------------- desk and fixtures
DESK_TOP_Z = 0.44
# TCP contact points: (point at joint = 0, world direction the point moves per metre of joint)
DRAWER_HANDLE = ((0.18, -0.28, 0.36), (0.0, -1.0, 0.0))
SLIDER_HANDLE = ((0.04, -0.03, 0.55), (-1.0, 0.0, 0.0))
BUTTON_TOP = ((-0.12, -0.12, 0.47), (0.0, 0.0, -1.0))
SWITCH_HANDLE = ((0.30, 0.02, 0.52), (0.0, 0.0, 1.0))
LED_POS = (-0.12, 0.16, 0.648)
LIGHTBULB_POS = (0.30, 0.132, 0.648)

# Block spawn areas (x, y ranges at desk height), from scene D.
BLOCK_AREAS = {
    "table": ((0.0, 0.35), (-0.15, -0.03)),
    "slider_left": ((-0.32, -0.16), (0.05, 0.12)),
    "slider_right": ((-0.05, 0.13), (0.05, 0.12)),
}


def contact_point(fixture: tuple, joint_value: float) -> tuple[float, float, float]:
    """World position of a fixture's contact point when its joint is at ``joint_value``."""
    (px, py, pz), (dx, dy, dz) = fixture
    return (px + dx * joint_value, py + dy * joint_value, pz + dz * joint_value)
