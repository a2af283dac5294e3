"""The built-in play table: a PyBullet scene shaped like CALVIN's environment D.

``PlayTableEnv`` is a gymnasium env (registered as ``limt/PlayTable-v0``): a Franka Panda from
``pybullet_data`` (rendered through a low-polygon visual model: its visual meshes are pointed at the
collision meshes, about ten times faster with the tiny renderer) in front of a desk with a drawer, a
sliding door, a button that toggles a green LED and a switch that lights a lightbulb, plus three
blocks (red, blue, pink: scene D's sizes). One static camera looks at the desk from the front right
like CALVIN's static camera.

Control follows CALVIN (reference/calvin.md §2.4): 7-d relative Cartesian actions in [-1, 1]
(position x 0.02 m, euler x 0.05 rad) added to an internal target pose, the gripper binarised
(>= 0 open, < 0 close), 30 Hz control over 240 Hz physics (8 substeps), the fixtures' lights updated
once per step after physics. Two guards CALVIN lacks keep the target pose meaningful: it is clipped to
a workspace box and to ``max_target_lead`` (metres / radians) around the measured TCP pose, so an
arm pushing against a fixture cannot wind the target up far out of sight of the observation.

Observations: ``pixels`` (H, W, 3) uint8, ``agent_pos`` (7,) = ``robot_obs[:7]``, ``robot_obs`` (15,)
and ``scene_obs`` (24,) in CALVIN's layouts (``limt_lerobot.tasks.scene``). ``info`` carries
``is_success`` (the task registry's predicate on the state at the episode start or the last
``set_task`` and the current state) and ``task`` (the canonical task name).

The reward is 1.0 on steps where the task has succeeded (the paper's rewards live in
``limt_lerobot.tasks.rewards``); the episode terminates at the first success unless
``terminate_on_success=False`` (play recording). The arm's IK is PyBullet's null-space IK towards
CALVIN's neutral joints; at those joints this Panda's TCP is 3.5 cm higher than CALVIN's
longer-finger one, so ``robot_obs[7:14]`` and the TCP pose relate as for this robot, not CALVIN's.

The world geometry is built from the numbers in ``limt_lerobot.tasks.scene``; the contact points there are
where the scripted controller and the rewards put the TCP. Generated URDFs (the low-poly Panda, the
desk) are cached in ``$LIMT_CACHE_DIR/playtable`` or a per-user temp folder, never in the tree.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pybullet
import pybullet_data
from gymnasium import spaces
from pybullet_utils.bullet_client import BulletClient

from limt_lerobot.io import atomic_write_text
from limt_lerobot.tasks import registry as task_registry
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.rules import Rule, StartDraw

GYM_ID = "limt/PlayTable-v0"
DEFAULT_MAX_EPISODE_STEPS = 360  # CALVIN's EP_LEN
DEFAULT_MAX_TARGET_LEAD = 0.05  # m (x 5 in rad): how far the target pose may run ahead of the TCP
STATE_BOUND = 10.0  # |robot_obs|, |scene_obs| bound of the observation space

# ---------------------------------------------------------------- robot (pybullet_data Panda)
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
TCP_LINK = 11  # panda_grasptarget
ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_FORCE = 40.0
FINGER_OPEN = 0.04  # per finger; the width is the sum of both
# null-space IK arrays: one entry per movable DoF (7 arm + 2 fingers; shorter arrays are ignored)
_IK_LOWER = (-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671, 0.0, 0.0)
_IK_UPPER = (2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671, 0.04, 0.04)
_IK_RANGES = tuple(u - lo for u, lo in zip(_IK_UPPER, _IK_LOWER))
NEUTRAL_JOINTS = tuple(S.NEUTRAL_ROBOT_OBS[7:14])
_IK_REST = NEUTRAL_JOINTS + (FINGER_OPEN, FINGER_OPEN)
# target-pose workspace (world frame): keeps the IK target in front of the robot, above the floor
WORKSPACE_LOW = np.array([-0.55, -0.65, 0.30])
WORKSPACE_HIGH = np.array([0.45, 0.25, 0.85])

# ---------------------------------------------------------------- fixtures
FIXTURE_JOINTS = ("base__slide", "base__drawer", "base__button", "base__switch")  # scene_obs[0:4] order
JOINT_FRICTION = {"base__slide": 4.0, "base__drawer": 4.0, "base__switch": 2.0}  # N, held by a velocity motor
BUTTON_SPRING_FORCE = 6.0  # N, a position motor that returns the button when released
BLOCK_MASS = 0.2
BLOCK_FRICTION = 0.6

COLORS = {
    "floor": (0.33, 0.33, 0.36, 1.0),
    "desk": (0.62, 0.45, 0.28, 1.0),
    "desk_dark": (0.48, 0.34, 0.21, 1.0),
    "cabinet": (0.74, 0.62, 0.46, 1.0),
    "door": (0.36, 0.46, 0.60, 1.0),
    "drawer": (0.55, 0.38, 0.22, 1.0),
    "handle": (0.12, 0.12, 0.12, 1.0),
    "button_base": (0.25, 0.25, 0.25, 1.0),
    "button": (0.08, 0.08, 0.08, 1.0),
    "led_off": (0.88, 0.88, 0.88, 1.0),
    "led_on": (0.0, 1.0, 0.0, 1.0),
    "bulb_off": (0.90, 0.90, 0.90, 1.0),
    "bulb_on": (1.0, 1.0, 0.0, 1.0),
    "stand": (0.22, 0.22, 0.24, 1.0),
    "arm": (0.92, 0.92, 0.92, 1.0),
    "hand": (0.30, 0.30, 0.32, 1.0),
    "red": (1.0, 0.0, 0.0, 1.0),
    "blue": (0.0, 0.0, 1.0, 1.0),
    "pink": (1.0, 0.0, 1.0, 1.0),
}

# ---------------------------------------------------------------- camera (CALVIN's static camera)
CAMERA_EYE = (2.871, -2.167, 2.555)
CAMERA_TARGET = (-0.026, -0.030, 0.392)
CAMERA_FOV = 10.0
CAMERA_NEAR, CAMERA_FAR = 1.0, 10.0
LIGHT_DIRECTION = (1.0, -2.0, 3.0)

# Where blocks may rest, as (x, y) footprint limits per spawn area: the table area stays in front of
# the sliding door, the two slider areas inside the cabinet.
_BLOCK_CONTAINERS = {
    "table": ((-0.43, 0.43), (-0.22, 0.0)),
    "slider_left": ((-0.40, 0.17), (0.02, 0.17)),
    "slider_right": ((-0.40, 0.17), (0.02, 0.17)),
}


def _cache_dir() -> Path:
    root = os.environ.get("LIMT_CACHE_DIR")
    path = Path(root) / "playtable" if root else Path(tempfile.gettempdir()) / f"limt_lerobot_{os.getuid()}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _write_cached(name: str, text: str) -> str:
    """Write ``text`` to a content-addressed file in the cache (atomic, safe across processes)."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = _cache_dir() / f"{name}_{digest}.urdf"
    if not path.exists():
        atomic_write_text(path, text)
    return str(path)


def lowpoly_panda_urdf() -> str:
    """Path of the pybullet_data Panda URDF with its visual meshes replaced by the collision meshes."""
    src = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    collision_dir = (src.parent / "meshes" / "collision").as_posix() + "/"
    text = src.read_text()
    text = text.replace("package://meshes/visual/", collision_dir).replace(
        "package://meshes/collision/", collision_dir
    )
    return _write_cached("panda_lowpoly", text)


# ---------------------------------------------------------------- desk URDF
def _box(lo, hi, color: str, collide: bool = True) -> str:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, size = (lo + hi) / 2, hi - lo
    geom = f'<geometry><box size="{size[0]:.4f} {size[1]:.4f} {size[2]:.4f}"/></geometry>'
    origin = f'<origin xyz="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}"/>'
    rgba = " ".join(f"{v:.3f}" for v in COLORS[color])
    out = f'<visual>{origin}{geom}<material name="{color}"><color rgba="{rgba}"/></material></visual>'
    if collide:
        out += f"<collision>{origin}{geom}</collision>"
    return out


def _sphere(center, radius: float, color: str) -> str:
    c = center
    rgba = " ".join(f"{v:.3f}" for v in COLORS[color])
    return (
        f'<visual><origin xyz="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}"/><geometry><sphere radius="{radius}"/>'
        f'</geometry><material name="{color}"><color rgba="{rgba}"/></material></visual>'
    )


def _inertial(mass: float, center) -> str:
    c = center
    return (
        f'<inertial><origin xyz="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}"/><mass value="{mass}"/>'
        '<inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial>'
    )


def desk_urdf_text() -> str:
    """The desk as one fixed-base multibody: drawer, sliding door, button and switch on prismatic joints
    (ranges from ``scene.JOINT_RANGES``) and LED / lightbulb links whose colour shows their state.
    Geometry is in world coordinates at joint value 0 (every joint origin is the world origin)."""
    top, front = S.DESK_TOP_Z, S.DESK_FRONT_Y
    cab_y, shelf = S.CABINET_FRONT_Y, S.SHELF_TOP_Z
    cab_z = shelf - 0.02  # underside of the shelf
    # drawer: handle bar in front of the drawer face; the TCP hooks into the gap between them
    hx, hy, hz = S.DRAWER_HANDLE[0]
    face_y = front - 0.01  # closed drawer face (front side), 1 cm proud of the desk top
    bar_back = hy - 0.02  # bar's rear face, 2 cm in front of the TCP
    # sliding door and its handle
    sx, sy, sz = S.SLIDER_HANDLE[0]
    door_x = (sx - 0.145, sx + 0.145)
    door_y = (cab_y - 0.015, cab_y)
    # button and switch
    bx, by, bz = S.BUTTON_TOP[0]
    btn_top = bz - 0.007
    wx, wy, wz = S.SWITCH_HANDLE[0]
    tower_x = (wx - 0.05, wx + 0.08)
    lx, ly, lz = S.LED_POS
    ux, uy, uz = S.LIGHTBULB_POS

    base = "".join(
        [
            _box((-0.45, front, top - 0.03), (0.45, 0.22, top), "desk"),  # desk top
            _box((-0.45, front + 0.01, 0.0), (-0.41, front + 0.05, top - 0.03), "desk_dark"),  # legs
            _box((-0.45, 0.18, 0.0), (-0.41, 0.22, top - 0.03), "desk_dark"),
            _box((0.41, front + 0.01, 0.0), (0.45, front + 0.05, top - 0.03), "desk_dark"),
            _box((0.41, 0.18, 0.0), (0.45, 0.22, top - 0.03), "desk_dark"),
            _box(
                (hx - 0.16, front, top - 0.20), (hx + 0.16, 0.20, top - 0.03), "desk_dark"
            ),  # drawer carcass
            _box((-0.42, cab_y, top), (-0.40, 0.19, cab_z), "cabinet"),  # cabinet left wall
            _box((-0.42, 0.17, top), (tower_x[1], 0.19, cab_z), "cabinet"),  # back wall
            _box((door_x[1], cab_y, top), (tower_x[1], 0.19, cab_z), "cabinet"),  # switch tower
            _box((-0.42, cab_y, cab_z), (tower_x[1], 0.19, shelf), "cabinet"),  # shelf
            _box(
                (-0.42, cab_y - 0.02, top), (door_x[1], cab_y - 0.015, top + 0.008), "handle", collide=False
            ),  # rail
            _box((bx - 0.035, by - 0.035, top), (bx + 0.035, by + 0.035, btn_top - 0.02), "button_base"),
            _box(
                (wx - 0.015, cab_y - 0.006, wz - 0.03),
                (wx + 0.015, cab_y, wz + 0.115),
                "handle",
                collide=False,
            ),
            _box((ux - 0.02, uy - 0.02, shelf), (ux + 0.02, uy + 0.02, uz - 0.025), "stand", collide=False),
            _box(
                (-0.42, -0.54, 0.0), (-0.26, -0.38, S.ROBOT_BASE_POS[2]), "stand", collide=False
            ),  # robot stand
        ]
    )
    drawer = "".join(
        [
            _box((hx - 0.14, face_y - 0.015, 0.25), (hx + 0.14, face_y, hz + 0.03), "drawer"),  # front
            _box(
                (hx - 0.06, bar_back - 0.015, hz - 0.005), (hx + 0.06, bar_back, hz + 0.02), "handle"
            ),  # bar
            _box(
                (hx - 0.06, bar_back, hz - 0.005), (hx - 0.045, face_y - 0.015, hz + 0.02), "handle"
            ),  # standoffs
            _box((hx + 0.045, bar_back, hz - 0.005), (hx + 0.06, face_y - 0.015, hz + 0.02), "handle"),
            _box(
                (hx - 0.13, face_y, 0.25), (hx + 0.13, face_y + 0.23, 0.26), "drawer", collide=False
            ),  # body
            _box((hx - 0.14, face_y, 0.25), (hx - 0.13, face_y + 0.23, hz + 0.025), "drawer", collide=False),
            _box((hx + 0.13, face_y, 0.25), (hx + 0.14, face_y + 0.23, hz + 0.025), "drawer", collide=False),
            _box(
                (hx - 0.13, face_y + 0.22, 0.25),
                (hx + 0.13, face_y + 0.23, hz + 0.025),
                "drawer",
                collide=False,
            ),
        ]
    )
    door = "".join(
        [
            _box((door_x[0], door_y[0], top + 0.01), (door_x[1], door_y[1], cab_z - 0.01), "door"),
            _box((sx - 0.01, sy - 0.025, sz - 0.03), (sx + 0.01, door_y[0], sz + 0.025), "handle"),
        ]
    )
    button = _box((bx - 0.025, by - 0.025, btn_top - 0.02), (bx + 0.025, by + 0.025, btn_top), "button")
    switch = "".join(
        [
            _box((wx - 0.0125, wy - 0.02, wz - 0.01), (wx + 0.0125, cab_y, wz + 0.01), "handle"),
        ]
    )
    led = _box(
        (lx - 0.03, ly - 0.03, lz - 0.015), (lx + 0.03, ly + 0.03, lz + 0.015), "led_off", collide=False
    )
    bulb = _sphere((ux, uy, uz), 0.03, "bulb_off")

    def link(name, body, mass, center):
        return f'<link name="{name}">{_inertial(mass, center)}{body}</link>'

    def joint(name, child, kind, axis, limit):
        lim = f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="1000" velocity="2"/>' if limit else ""
        return (
            f'<joint name="{name}" type="{kind}"><parent link="base"/><child link="{child}"/>'
            f'<origin xyz="0 0 0"/><axis xyz="{axis}"/>{lim}<dynamics damping="1.0"/></joint>'
        )

    R = S.JOINT_RANGES
    return "".join(
        [
            '<?xml version="1.0"?><robot name="playtable">',
            link("base", base, 0.0, (0, 0, 0)),
            link("drawer", drawer, 1.0, (hx, face_y + 0.1, 0.3)),
            link("slide", door, 0.5, (sx, cab_y, sz)),
            link("button", button, 0.05, (bx, by, btn_top - 0.01)),
            link("switch", switch, 0.05, (wx, wy, wz)),
            link("led", led, 0.0, (lx, ly, lz)),
            link("lightbulb", bulb, 0.0, (ux, uy, uz)),
            joint("base__drawer", "drawer", "prismatic", "0 -1 0", R["drawer"]),
            joint("base__slide", "slide", "prismatic", "-1 0 0", R["slider"]),
            joint("base__button", "button", "prismatic", "0 0 -1", R["button"]),
            joint("base__switch", "switch", "prismatic", "0 0 1", R["switch"]),
            joint("base__led", "led", "fixed", "0 0 1", None),
            joint("base__lightbulb", "lightbulb", "fixed", "0 0 1", None),
            "</robot>",
        ]
    )


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


class PlayScene:
    """The PyBullet world of the play table (no gym API): built once per client, state set and read here.

    ``PlayTableEnv`` wraps it; the benchmark's bare loop drives it directly.
    """

    def __init__(self, image_size: int = 64):
        self.image_size = int(image_size)
        self.p = BulletClient(connection_mode=pybullet.DIRECT)
        p = self.p
        p.setGravity(0, 0, -9.81)
        p.setTimeStep(1.0 / S.PHYSICS_HZ)
        floor_col = p.createCollisionShape(p.GEOM_PLANE)
        floor_vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=(3, 3, 0.005),
            visualFramePosition=(0, 0, -0.005),
            rgbaColor=COLORS["floor"],
        )
        self.floor = p.createMultiBody(0, floor_col, floor_vis)
        self.desk = p.loadURDF(_write_cached("playtable_desk", desk_urdf_text()), useFixedBase=True)
        names = {p.getJointInfo(self.desk, j)[1].decode(): j for j in range(p.getNumJoints(self.desk))}
        self.fixture_joints = [names[n] for n in FIXTURE_JOINTS]
        self.led_link, self.bulb_link = names["base__led"], names["base__lightbulb"]
        for n, f in JOINT_FRICTION.items():
            p.setJointMotorControl2(self.desk, names[n], p.VELOCITY_CONTROL, targetVelocity=0.0, force=f)
        p.setJointMotorControl2(
            self.desk,
            names["base__button"],
            p.POSITION_CONTROL,
            targetPosition=0.0,
            force=BUTTON_SPRING_FORCE,
        )
        self.robot = p.loadURDF(lowpoly_panda_urdf(), S.ROBOT_BASE_POS, useFixedBase=True)
        for link in range(-1, p.getNumJoints(self.robot)):
            p.changeVisualShape(self.robot, link, rgbaColor=COLORS["hand" if link >= 8 else "arm"])
        for j in FINGER_JOINTS:
            p.changeDynamics(self.robot, j, lateralFriction=1.0)
        self.blocks = []
        for name in S.BLOCKS:
            half = [s / 2 for s in S.BLOCK_SIZES[name]]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=COLORS[name])
            body = p.createMultiBody(BLOCK_MASS, col, vis, basePosition=(0, 0, 1.0))
            p.changeDynamics(body, -1, lateralFriction=BLOCK_FRICTION)
            self.blocks.append(body)
        self.view = p.computeViewMatrix(CAMERA_EYE, CAMERA_TARGET, (0, 0, 1))
        self.proj = p.computeProjectionMatrixFOV(CAMERA_FOV, 1.0, CAMERA_NEAR, CAMERA_FAR)
        self.lights = [0, 0]  # lightbulb, led (logical)
        self._shown = [None, None]
        self._button_pressed = False
        self.gripper_action = 1.0
        self.set_lights(0, 0)
        self.saved_state = p.saveState()

    # ------------------------------------------------------------ state
    def set_state(self, joints: np.ndarray, fixtures, led: int, block_poses, gripper_open: bool = True):
        """Reset the world: arm joints (7,), fixture joints (slider, drawer, button, switch), LED state,
        block poses [(xyz, euler)] * 3. Restores the saved world first, so a reset is deterministic."""
        p = self.p
        p.restoreState(self.saved_state)
        for j, q in zip(ARM_JOINTS, joints):
            p.resetJointState(self.robot, j, float(q))
        width = FINGER_OPEN if gripper_open else 0.0
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, width)
        for j, q in zip(self.fixture_joints, fixtures):
            p.resetJointState(self.desk, j, float(q))
        for body, (pos, euler) in zip(self.blocks, block_poses):
            p.resetBasePositionAndOrientation(body, pos, p.getQuaternionFromEuler(euler))
        self.gripper_action = 1.0 if gripper_open else -1.0
        self.command_joints(joints)
        self._button_pressed = fixtures[2] > S.BUTTON_THRESHOLD
        self.set_lights(int(fixtures[3] > S.SWITCH_THRESHOLD), int(led))

    def set_lights(self, lightbulb: int, led: int):
        self.lights = [int(lightbulb), int(led)]
        p = self.p
        if self._shown[0] != self.lights[0]:
            p.changeVisualShape(
                self.desk, self.bulb_link, rgbaColor=COLORS["bulb_on" if lightbulb else "bulb_off"]
            )
        if self._shown[1] != self.lights[1]:
            p.changeVisualShape(self.desk, self.led_link, rgbaColor=COLORS["led_on" if led else "led_off"])
        self._shown = list(self.lights)

    def command_joints(self, joints, gripper_action: float | None = None):
        """Position targets for the arm (7,) and the fingers (open for action >= 0, closed otherwise)."""
        p = self.p
        if gripper_action is not None:
            self.gripper_action = float(S.gripper_command(gripper_action))
        p.setJointMotorControlArray(
            self.robot, ARM_JOINTS, p.POSITION_CONTROL, targetPositions=list(joints[:7]), forces=ARM_FORCES
        )
        width = FINGER_OPEN if self.gripper_action > 0 else 0.0
        p.setJointMotorControlArray(
            self.robot,
            FINGER_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=(width, width),
            forces=(FINGER_FORCE, FINGER_FORCE),
        )

    def ik(self, pos, quat) -> tuple:
        return self.p.calculateInverseKinematics(
            self.robot, TCP_LINK, pos, quat, _IK_LOWER, _IK_UPPER, _IK_RANGES, _IK_REST, maxNumIterations=20
        )

    def simulate(self):
        """Run the physics substeps of one control step, then update the lights (CALVIN's scene.step)."""
        for _ in range(S.ACTION_REPEAT):
            self.p.stepSimulation()

    def update_lights(self, fixtures):
        pressed = fixtures[2] > S.BUTTON_THRESHOLD
        led = self.lights[1] ^ int(pressed and not self._button_pressed)  # toggle on each rising edge
        self._button_pressed = pressed
        self.set_lights(int(fixtures[3] > S.SWITCH_THRESHOLD), led)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(robot_obs (15,), scene_obs (24,)) float32 in CALVIN's layouts; updates the lights first."""
        p = self.p
        fixtures = [s[0] for s in p.getJointStates(self.desk, self.fixture_joints)]
        self.update_lights(fixtures)
        robot = np.empty(S.ROBOT_OBS_DIM, np.float64)
        tcp = p.getLinkState(self.robot, TCP_LINK, computeForwardKinematics=True)
        robot[0:3] = tcp[4]
        robot[3:6] = p.getEulerFromQuaternion(tcp[5])
        joints = p.getJointStates(self.robot, ARM_JOINTS + FINGER_JOINTS)
        robot[6] = joints[7][0] + joints[8][0]
        robot[7:14] = [s[0] for s in joints[:7]]
        robot[14] = self.gripper_action
        scene = np.empty(S.SCENE_OBS_DIM, np.float64)
        scene[0:4] = fixtures
        scene[4], scene[5] = self.lights
        for i, body in enumerate(self.blocks):
            pos, quat = p.getBasePositionAndOrientation(body)
            scene[6 + 6 * i : 9 + 6 * i] = pos
            scene[9 + 6 * i : 12 + 6 * i] = p.getEulerFromQuaternion(quat)
        return robot.astype(np.float32), scene.astype(np.float32)

    def render(self, size: int | None = None) -> np.ndarray:
        size = size or self.image_size
        img = self.p.getCameraImage(
            size,
            size,
            self.view,
            self.proj,
            shadow=0,
            lightDirection=LIGHT_DIRECTION,
            renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_NO_SEGMENTATION_MASK,
        )[2]
        return np.asarray(img, dtype=np.uint8).reshape(size, size, 4)[:, :, :3]

    def close(self):
        try:
            self.p.disconnect()
        except pybullet.error:
            pass


def _block_footprint_ok(name: str, x: float, y: float, yaw: float, container) -> bool:
    sx, sy, _ = S.BLOCK_SIZES[name]
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    ex, ey = (c * sx + s * sy) / 2, (s * sx + c * sy) / 2
    (x0, x1), (y0, y1) = container
    return x0 <= x - ex and x + ex <= x1 and y0 <= y - ey and y + ey <= y1


class PlayTableEnv(gym.Env):
    """Gymnasium env of the play table; see the module docstring.

    Args:
        task: canonical task name from ``limt_lerobot.tasks.registry.PLAY_TASKS`` (default ``open_drawer``).
        image_size: side of the square static-camera image (64 = the paper's input; 200 = CALVIN's).
        render_mode: only ``"rgb_array"`` (``render()`` returns the last camera frame).
        instruction_split: which instructions an episode draws from (``limt_lerobot.tasks.registry``): ``"train"``
            (a random training paraphrase per episode), ``"dev"`` / ``"test"`` (a random development / test
            instruction per episode) or ``"val"`` (the one validation instruction, the first of ``dev``).
        terminate_on_success: end the episode (``terminated=True``) at the first successful step.
        max_target_lead: how far (metres, and x 5 in radians) the internal target pose may run ahead of
            the measured TCP pose.
        robot_noise: half-width (rad) of the uniform noise on the neutral arm joints at reset.

    ``reset(options=...)`` takes ``task``, ``instruction``, and ``robot_obs`` with ``scene_obs`` (a recorded
    state, as CALVIN's ``reset(robot_obs, scene_obs)``: the controller's target starts at the restored pose).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": S.CONTROL_HZ}

    def __init__(
        self,
        task: str = "open_drawer",
        image_size: int = 64,
        render_mode: str | None = "rgb_array",
        instruction_split: str = "train",
        terminate_on_success: bool = True,
        max_target_lead: float = DEFAULT_MAX_TARGET_LEAD,
        robot_noise: float = 0.04,
    ):
        super().__init__()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use 'rgb_array' (or None)")
        if instruction_split not in task_registry.INSTRUCTION_SPLITS:
            raise ValueError(
                f"instruction_split {instruction_split!r} must be one of "
                f"{', '.join(task_registry.INSTRUCTION_SPLITS)}"
            )
        if int(image_size) < 8:
            raise ValueError(f"image_size {image_size!r} is too small; use e.g. 64 or 200")
        self._task = self._play_task(task)
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self.instruction_split = instruction_split
        self.terminate_on_success = bool(terminate_on_success)
        self.max_target_lead = float(max_target_lead)
        self.robot_noise = float(robot_noise)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        lim = STATE_BOUND  # loose finite bounds: metres, radians, 0/1 light states all lie well inside
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8),
                "agent_pos": spaces.Box(-lim, lim, (S.PROPRIO_DIM,), np.float32),
                "robot_obs": spaces.Box(-lim, lim, (S.ROBOT_OBS_DIM,), np.float32),
                "scene_obs": spaces.Box(-lim, lim, (S.SCENE_OBS_DIM,), np.float32),
            }
        )
        self.scene = PlayScene(self.image_size)
        # until the first reset: the split's first instruction
        self.task_description = self.split_instructions[0]
        self._start_scene = np.zeros(S.SCENE_OBS_DIM, np.float32)
        self._robot = np.zeros(S.ROBOT_OBS_DIM, np.float32)
        self._scene_obs = np.zeros(S.SCENE_OBS_DIM, np.float32)
        self._pixels = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        self._target_pos = np.zeros(3)
        self._target_euler = np.zeros(3)
        self._success = False

    # ------------------------------------------------------------ task and instruction
    @staticmethod
    def _play_task(name) -> task_registry.Task:
        if name not in task_registry.PLAY_TASKS:
            raise ValueError(
                f"unknown play-table task {name!r}; known tasks: {', '.join(task_registry.PLAY_TASKS)}"
            )
        return task_registry.get_task(name)

    @property
    def task_name(self) -> str:
        """Canonical name of the current task (e.g. ``open_drawer``)."""
        return self._task.name

    @property
    def task(self) -> str:
        """The current instruction (LeRobot falls back to ``task`` when ``task_description`` is missing)."""
        return self.task_description

    def _pick_instruction(self, instruction: str | None) -> str:
        if instruction is not None:
            if not isinstance(instruction, str) or not instruction.strip():
                raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
            return instruction
        texts = self.split_instructions
        return texts[int(self.np_random.integers(len(texts)))]

    @property
    def split_instructions(self) -> tuple[str, ...]:
        """The instructions of the current task in this env's ``instruction_split``."""
        texts = self._task.instructions_of(self.instruction_split)
        if not texts:
            raise ValueError(f"task {self._task.name!r} has no {self.instruction_split!r} instructions")
        return texts

    def set_task(self, name: str, instruction: str | None = None) -> None:
        """Switch to task ``name`` mid-episode; success is then measured from the current state."""
        self._task = self._play_task(name)
        self.task_description = self._pick_instruction(instruction)
        self._start_scene = self._scene_obs.copy()
        self._success = False

    # ------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        # LeRobot's rollout marks a new rollout with this flag; it needs no action here.
        options.pop("lerobot_new_rollout", None)
        unknown = set(options) - {"task", "instruction", "robot_obs", "scene_obs"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; accepted: 'task', 'instruction', 'robot_obs', 'scene_obs'"
            )
        if options.get("task") is not None:
            self._task = self._play_task(options["task"])
        if options.get("robot_obs") is not None or options.get("scene_obs") is not None:
            self._restore(options.get("robot_obs"), options.get("scene_obs"))
        else:
            self._sample_start()
        self._target_pos = self._robot[0:3].astype(np.float64)
        self._target_euler = self._robot[3:6].astype(np.float64)
        self.task_description = self._pick_instruction(options.get("instruction"))
        self._start_scene = self._scene_obs.copy()
        self._success = False
        self._pixels = self.scene.render()
        return self._obs(), self._info()

    def _restore(self, robot_obs, scene_obs) -> None:
        """Put the world in a recorded state (CALVIN's ``reset(robot_obs, scene_obs)``): arm joints and gripper
        from ``robot_obs`` (15,), fixtures, LED and block poses from ``scene_obs`` (24,); the lightbulb follows
        the switch, as it does when the scene steps."""
        if robot_obs is None or scene_obs is None:
            raise ValueError("reset options 'robot_obs' and 'scene_obs' restore a state together; pass both")
        robot = np.asarray(robot_obs, np.float64).reshape(-1)
        scene = np.asarray(scene_obs, np.float64).reshape(-1)
        if robot.shape != (S.ROBOT_OBS_DIM,) or scene.shape != (S.SCENE_OBS_DIM,):
            raise ValueError(
                f"reset option 'robot_obs' must hold {S.ROBOT_OBS_DIM} values and 'scene_obs' {S.SCENE_OBS_DIM}; "
                f"got {robot.size} and {scene.size}"
            )
        blocks = [(scene[6 + 6 * i : 9 + 6 * i], scene[9 + 6 * i : 12 + 6 * i]) for i in range(3)]
        self.scene.set_state(
            robot[7:14], scene[0:4], int(scene[5] > 0.5), blocks, gripper_open=robot[14] >= 0
        )
        self._robot, self._scene_obs = self.scene.read()

    def _sample_start(self) -> None:
        rng = self.np_random
        for _ in range(100):
            fixtures, led, blocks = self._sample_scene(self._task.rule, rng)
            joints = np.asarray(NEUTRAL_JOINTS) + rng.uniform(-self.robot_noise, self.robot_noise, 7)
            self.scene.set_state(joints, fixtures, led, blocks)
            self._robot, self._scene_obs = self.scene.read()
            if self._task.feasible(self._scene_obs) and not self._task.success(
                self._scene_obs, self._scene_obs
            ):
                break
        else:  # pragma: no cover - the samplers below are built to be feasible
            raise RuntimeError(f"could not sample a feasible start state for task {self._task.name!r}")

    def step(self, action):
        a = self._check_action(action)
        robot = self._robot
        lead = self.max_target_lead
        self._target_pos = np.clip(self._target_pos + a[:3] * S.MAX_REL_POS, WORKSPACE_LOW, WORKSPACE_HIGH)
        self._target_pos = np.clip(self._target_pos, robot[0:3] - lead, robot[0:3] + lead)
        euler = robot[3:6]
        self._target_euler = euler + np.clip(
            _wrap(self._target_euler + a[3:6] * S.MAX_REL_ORN - euler), -5 * lead, 5 * lead
        )
        sc = self.scene
        quat = sc.p.getQuaternionFromEuler(self._target_euler)
        sc.command_joints(sc.ik(self._target_pos, quat), float(S.gripper_command(a[S.ACTION_GRIPPER])))
        sc.simulate()
        self._robot, self._scene_obs = sc.read()
        self._success = self._task.success(self._start_scene, self._scene_obs)
        self._pixels = sc.render()
        terminated = self._success and self.terminate_on_success
        return self._obs(), float(self._success), terminated, False, self._info()

    def render(self):
        return self._pixels.copy() if self.render_mode == "rgb_array" else None

    def close(self):
        if getattr(self, "scene", None) is not None:
            self.scene.close()
            self.scene = None

    # ------------------------------------------------------------ helpers
    def _obs(self) -> dict:
        return {
            "pixels": self._pixels,
            "agent_pos": self._robot[: S.PROPRIO_DIM].copy(),
            "robot_obs": self._robot.copy(),
            "scene_obs": self._scene_obs.copy(),
        }

    def _info(self) -> dict:
        return {"is_success": bool(self._success), "task": self._task.name}

    @staticmethod
    def _check_action(action) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action {action!r} is not a numeric array of shape (7,)") from None
        if a.shape != (7,):
            raise ValueError(
                f"action {action!r} has shape {a.shape}; expected (7,): dpos (3), deuler (3), gripper"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {action!r} contains NaN or inf")
        return np.clip(a, -1.0, 1.0)

    # ------------------------------------------------------------ start-state sampling
    def _sample_scene(self, rule: Rule, rng: np.random.Generator):
        """Fixture joints (slider, drawer, button, switch), LED state and block poses: uniform, then
        changed by the task's ``rule`` (``Rule.start_draw``) where the task needs it to be feasible."""
        R = S.JOINT_RANGES
        draw = StartDraw(
            slider=rng.uniform(*R["slider"]),
            drawer=rng.uniform(*R["drawer"]),
            switch=rng.uniform(*R["switch"]),
            led=int(rng.integers(2)),
        )
        draw = rule.start_draw(draw, rng)
        switch = draw.switch
        if abs(switch - S.SWITCH_THRESHOLD) < 0.01:  # no switch resting right at the threshold
            switch = S.SWITCH_THRESHOLD + math.copysign(0.01, switch - S.SWITCH_THRESHOLD)
        blocks = self._sample_blocks(rng, draw.pushed, draw.push_side)
        return (draw.slider, draw.drawer, 0.0, switch), draw.led, blocks

    @staticmethod
    def _sample_blocks(rng, pushed: str | None, push_side: str | None):
        """Non-overlapping block poses on scene D's spawn areas (uniform yaw); a block to push starts in
        ``scene.PUSH_START_AREAS[push_side]`` (room to move 0.1 m that way), the others in the cabinet."""
        placed: list[tuple[float, float]] = []
        poses = []
        areas = tuple(S.BLOCK_AREAS)
        for name in S.BLOCKS:
            for _ in range(1000):
                if pushed is not None:
                    area = "table" if name == pushed else areas[1 + int(rng.integers(2))]
                else:
                    area = areas[int(rng.integers(len(areas)))]
                (x0, x1), (y0, y1) = S.BLOCK_AREAS[area]
                if name == pushed:
                    (x0, x1), (y0, y1) = S.PUSH_START_AREAS[push_side]
                x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
                yaw = rng.uniform(-math.pi, math.pi)
                if not _block_footprint_ok(name, x, y, yaw, _BLOCK_CONTAINERS[area]):
                    continue
                if any((x - px) ** 2 + (y - py) ** 2 < 0.09**2 for px, py in placed):
                    continue
                break
            placed.append((x, y))
            z = S.DESK_TOP_Z + S.BLOCK_SIZES[name][2] / 2 + 1e-4
            poses.append(((x, y, z), (0.0, 0.0, yaw)))
        return poses


def make_playtable_env(disable_env_checker: bool = True, **gym_kwargs) -> gym.Env:
    """``gym.make("limt/PlayTable-v0", **gym_kwargs)`` after importing the registration. A module-level
    function, so vector envs can pickle it (AsyncVectorEnv's forkserver workers import only this light
    module, not the LeRobot plugin)."""
    import limt_lerobot.envs  # noqa: F401  (registers the gym id)

    return gym.make(GYM_ID, disable_env_checker=disable_env_checker, **gym_kwargs)
