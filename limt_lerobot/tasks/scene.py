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
    0.02587,
    -0.23131,
    0.57128,
    3.09045,
    -0.02909,
    1.50014,
    0.08,
    -1.21779,
    1.03988,
    2.11978,
    -2.34205,
    -0.87016,
    1.64119,
    0.55345,
    1.0,
)
EULER_DOWN = (math.pi, 0.0, math.pi / 2)  # gripper pointing down, fingers closing along world x
CONTROL_HZ = 30
PHYSICS_HZ = 240
ACTION_REPEAT = PHYSICS_HZ // CONTROL_HZ
MAX_REL_POS = 0.02  # metres per step at |action| = 1 (CALVIN)
MAX_REL_ORN = 0.05  # radians per step at |action| = 1 (CALVIN)

# ---------------------------------------------------------------- desk and fixtures
# The play table's geometry (built by limt_lerobot/envs/playtable.py from these numbers). It follows
# scene D's layout, moved where the pybullet_data Panda (whose TCP sits 3.5 cm higher than CALVIN's
# longer-finger Panda at the same joints) can reach: the switch tower stands at x = 0.22 instead of
# CALVIN's 0.30, which the arm reaches only with a tilted hand.
DESK_TOP_Z = 0.44  # blocks rest on this surface (their centres at about 0.46, as in scene D)
DESK_FRONT_Y = -0.23  # front edge of the desk top; the closed drawer's face is 1 cm in front of it
CABINET_FRONT_Y = 0.02  # the cabinet under the shelf (sliding door in front of it)
SHELF_TOP_Z = 0.64  # top of the shelf carrying the LED and the lightbulb

# TCP contact points: (TCP position at joint = 0, world direction the point moves per metre of joint).
# The TCP is the pybullet_data Panda's ``panda_grasptarget`` with the hand pointing down (EULER_DOWN):
# the fingers reach from 7 mm below it to the hand, whose underside is 3.9 cm above it. Handles stand
# far enough out of the cabinet, and high enough, that the hand (+-3.2 cm in y, +-10 cm in x) and the
# wrist (+-4.4 cm in y, 10.5-16 cm above the TCP) clear the door, the tower and the shelf.
# - drawer: closed fingers in the 4.5 cm gap between the drawer face and its handle bar;
# - slider: the centre of the door's handle (the fingers push it from the side, 4.6 cm away in x);
# - button: closed fingertips on its top (scene D has it at (-0.12, -0.12); here it sits 5 cm nearer
#   the desk front so that the arm at its neutral pose does not hide it from the camera);
# - switch: open fingers around the knob, which they grasp and lift (its top is 1.7 cm higher).
DRAWER_HANDLE = ((0.18, -0.28, 0.325), (0.0, -1.0, 0.0))
SLIDER_HANDLE = ((0.025, -0.04, 0.555), (-1.0, 0.0, 0.0))
BUTTON_TOP = ((-0.10, -0.17, 0.482), (0.0, 0.0, -1.0))
SWITCH_HANDLE = ((0.22, -0.015, 0.555), (0.0, 0.0, 1.0))
LED_POS = (-0.12, 0.11, 0.655)
LIGHTBULB_POS = (0.235, 0.12, 0.675)

# Block spawn areas (x, y ranges at desk height), from scene D.
BLOCK_AREAS = {
    "table": ((0.0, 0.35), (-0.15, -0.03)),
    "slider_left": ((-0.32, -0.16), (0.05, 0.12)),
    "slider_right": ((-0.05, 0.11), (0.05, 0.12)),  # scene D: x up to 0.13; here the switch tower is nearer
}
# Where a block can start for push_<color>_block_<side> (block centre x, y ranges): 0.1 m of free desk
# in that direction (clear of the button and of the desk's right end), within the arm's reach, and
# far enough from the cabinet that the hand passes in front of the switch knob. A block elsewhere on
# the table area may not be pushable 0.1 m that way.
PUSH_START_AREAS = {
    "left": ((0.12, 0.32), (-0.15, -0.085)),
    "right": ((0.0, 0.25), (-0.15, -0.085)),
}
# Block sizes (full extents x, y, z, metres): scene D's URDF boxes x 0.8 global scaling.
BLOCK_SIZES = {
    "red": (0.056, 0.04, 0.04),  # block_red_middle
    "blue": (0.04, 0.04, 0.04),  # block_blue_small
    "pink": (0.08, 0.04, 0.04),  # block_pink_big
}


def contact_point(fixture: tuple, joint_value: float) -> tuple[float, float, float]:
    """World position of a fixture's contact point when its joint is at ``joint_value``."""
    (px, py, pz), (dx, dy, dz) = fixture
    return (px + dx * joint_value, py + dy * joint_value, pz + dz * joint_value)


# ---------------------------------------------------------------- action (7,): relative TCP motion, gripper
ACTION_GRIPPER = 6
GRIPPER_OPEN = 1.0
GRIPPER_CLOSE = -1.0


def gripper_command(g):
    """The gripper command a continuous value ``g`` means: open (+1) where ``g >= 0``, else close (-1, NaN
    included), the only values calvin_env's robot accepts. For floats, numpy arrays and torch tensors alike
    (the same kind back: bools times floats), so every boundary (env, dataset, policy) applies one rule."""
    return (g >= 0) * (GRIPPER_OPEN - GRIPPER_CLOSE) + GRIPPER_CLOSE
