"""The play table's PyBullet world (no gym API): the desk with its fixtures, the Panda, three blocks and the
static camera, built once per client; its state is set, stepped and read here (``PlayTableEnv`` wraps it)."""

from __future__ import annotations

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

from limt_lerobot.envs.playtable_assets import COLORS, desk_urdf, lowpoly_panda_urdf
from limt_lerobot.tasks import scene as S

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

# ---------------------------------------------------------------- fixtures
FIXTURE_JOINTS = ("base__slide", "base__drawer", "base__button", "base__switch")  # scene_obs[0:4] order
JOINT_FRICTION = {"base__slide": 4.0, "base__drawer": 4.0, "base__switch": 2.0}  # N, held by a velocity motor
BUTTON_SPRING_FORCE = 6.0  # N, a position motor that returns the button when released
BLOCK_MASS = 0.2
BLOCK_FRICTION = 0.6

# ---------------------------------------------------------------- camera (CALVIN's static camera)
CAMERA_EYE = (2.871, -2.167, 2.555)
CAMERA_TARGET = (-0.026, -0.030, 0.392)
CAMERA_FOV = 10.0
CAMERA_NEAR, CAMERA_FAR = 1.0, 10.0
LIGHT_DIRECTION = (1.0, -2.0, 3.0)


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
        self.desk = p.loadURDF(desk_urdf(), useFixedBase=True)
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
