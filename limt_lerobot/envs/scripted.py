"""Scripted controller of the play table: performs every play task from any state.

``ScriptedController`` is a waypoint state machine on privileged state (``robot_obs`` and
``scene_obs`` from the observation): from the task's rule (``limt_lerobot.tasks.rules``: which door
and which way, which light, which block to push) it plans phases (prepare the gripper, clear
upwards, approach above the contact point, make contact, push / pull / lift / press until the scene
shows the effect, release, retreat). Waypoints follow the scene (a drawer handle moves with the
drawer), so the plan stays valid while the fixture moves. Each action is a proportional step towards
the current waypoint in the env's action space (relative Cartesian in [-1, 1], gripper exactly -1 or
+1), with optional Gaussian noise on the motion dimensions. The controller steers the env's internal
target pose, which it tracks by replaying its own actions through the env's update rule (so the lag
of the arm behind the target causes no overshoot), plus a small bounded integral term on the measured
TCP error that removes the IK's steady-state error of a few millimetres.

Usage (re-plannable at any time, e.g. to chain tasks into long play sequences)::

    ctrl = ScriptedController(noise_std=0.1, seed=0)
    ctrl.reset("open_drawer")
    while not ctrl.done:
        obs, *_ = env.step(ctrl.act(obs))

``done`` turns true when the plan has finished (after the retreat); if the task's success predicate
(from the registry, measured from the state at ``reset``) does not hold by then, the controller
re-plans, up to ``max_attempts`` times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from limt_lerobot.envs.playtable import DEFAULT_MAX_TARGET_LEAD, WORKSPACE_HIGH, WORKSPACE_LOW
from limt_lerobot.tasks import registry as task_registry
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.geometry import Geometry, get_geometry
from limt_lerobot.tasks.rules import DoorRule, LightRule, PushRule

OPEN, CLOSE = 1.0, -1.0
FINGER_HALF_X = 0.026  # closed finger pair, half extent along the closing direction (world x)
DOWN = np.asarray(S.EULER_DOWN)

Vec = np.ndarray
Target = Callable[[np.ndarray, np.ndarray], Vec]  # (robot_obs, scene_obs) -> TCP position (3,)
Until = Callable[[np.ndarray, np.ndarray], bool]


@dataclass
class Phase:
    """Drive the TCP to ``target`` with the gripper at ``gripper`` until ``until`` holds (default:
    the target is reached within ``tol``), for at most ``max_steps`` steps; ``min_steps`` holds a
    phase (e.g. to let the fingers close)."""

    name: str
    target: Target
    gripper: float
    until: Until | None = None
    tol: float = 0.01
    max_steps: int = 60
    min_steps: int = 0
    speed: float = 1.0  # cap on |action| of the position part


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _block(scene: np.ndarray, name: str) -> tuple[Vec, float]:
    sl = S.BLOCK_SLICES[name]
    pose = np.asarray(scene[sl], np.float64)
    return pose[:3], float(pose[5])


def _block_half_x(name: str, yaw: float) -> float:
    sx, sy, _ = S.BLOCK_SIZES[name]
    return (abs(math.cos(yaw)) * sx + abs(math.sin(yaw)) * sy) / 2


class ScriptedController:
    """Waypoint expert for the play tasks (``limt_lerobot.tasks.registry.PLAY_TASKS``); see the module docstring.

    Args:
        noise_std: standard deviation of Gaussian noise added to the 6 motion dimensions (in action
            units, i.e. x 0.02 m / x 0.05 rad); the gripper stays exact.
        seed: seed of the noise generator.
        gain: proportional gain (1 = cover the whole error in one step when not saturated).
        max_attempts: how many times a plan is run before ``done`` is set without success.
        geometry: the environment's positions (``limt_lerobot.tasks.geometry``; default the play table's).
        max_target_lead / workspace: the env's rule for its internal target pose (the play table clips the
            target to ``workspace`` and to ``max_target_lead`` around the TCP; CALVIN's robot does neither:
            pass ``None`` for both).
    """

    def __init__(
        self,
        noise_std: float = 0.0,
        seed: int | None = None,
        gain: float = 1.0,
        max_attempts: int = 3,
        max_target_lead: float | None = DEFAULT_MAX_TARGET_LEAD,
        geometry: str | Geometry | None = None,
        workspace: tuple[np.ndarray, np.ndarray] | None = (WORKSPACE_LOW, WORKSPACE_HIGH),
    ):
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std!r}")
        self.noise_std = float(noise_std)
        self.gain = float(gain)
        self.max_attempts = int(max_attempts)
        self.max_target_lead = None if max_target_lead is None else float(max_target_lead)
        self.workspace = workspace
        self.geo = get_geometry(geometry)
        self.rng = np.random.default_rng(seed)
        self.task: str | None = None
        self._phases: list[Phase] = []
        self._done = True

    # ------------------------------------------------------------ public API
    def reset(self, task: str, seed: int | None = None) -> None:
        """Start task ``task``; the next ``act`` plans from whatever state the env is in."""
        if task not in task_registry.PLAY_TASKS:
            raise ValueError(
                f"unknown play-table task {task!r}; known tasks: {', '.join(task_registry.PLAY_TASKS)}"
            )
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.task = task
        self._task = task_registry.get_task(task)
        self._start_scene: np.ndarray | None = None
        self._phases = []
        self._attempt = 0
        self._done = False
        self._est: np.ndarray | None = None  # estimate of the env's internal target position
        self._bias = np.zeros(3)

    @property
    def done(self) -> bool:
        """True once the plan has finished (successfully, or after ``max_attempts`` plans)."""
        return self._done

    def act(self, obs: dict) -> np.ndarray:
        """Action (7,) float32 for observation ``obs`` (needs ``robot_obs`` and ``scene_obs``)."""
        if self.task is None:
            raise RuntimeError("call reset(task) before act(obs)")
        robot = np.asarray(obs["robot_obs"], np.float64)
        scene = np.asarray(obs["scene_obs"], np.float64)
        if self._start_scene is None:
            self._start_scene = scene.copy()
        if self._done:
            return self._action(robot, robot[:3], OPEN if robot[S.GRIPPER_ACTION] >= 0 else CLOSE, 1.0)
        if not self._phases:
            self._plan(robot, scene)
        while True:
            ph = self._phases[0]
            self._steps += 1
            target = ph.target(robot, scene)
            finished = (
                ph.until(robot, scene)
                if ph.until is not None
                else np.linalg.norm(target - robot[:3]) < ph.tol
            )
            if (finished and self._steps > ph.min_steps) or self._steps > ph.max_steps:
                self._phases.pop(0)
                self._steps = 0
                if not self._phases:
                    if self._task.success(self._start_scene, scene) or self._attempt >= self.max_attempts:
                        self._done = True
                        return self._action(robot, robot[:3], ph.gripper, 1.0)
                    self._plan(robot, scene)
                continue
            return self._action(robot, target, ph.gripper, ph.speed)

    # ------------------------------------------------------------ actions
    def _action(self, robot: np.ndarray, target: Vec, gripper: float, speed: float) -> np.ndarray:
        tcp = robot[:3]
        if self._est is None:
            self._est = tcp.copy()
        err = target - tcp
        if np.linalg.norm(err) < 0.015:  # near the waypoint: integrate the residual (IK) error
            self._bias = np.clip(self._bias + 0.3 * err, -0.01, 0.01)
        elif np.linalg.norm(err) > 0.03:
            self._bias *= 0.8
        a = np.empty(7, np.float64)
        a[:3] = np.clip(self.gain * (target + self._bias - self._est) / S.MAX_REL_POS, -speed, speed)
        a[3:6] = np.clip(0.8 * _wrap(DOWN - robot[3:6]) / S.MAX_REL_ORN, -1.0, 1.0)
        if self.noise_std > 0:
            a[:6] += self.rng.normal(0.0, self.noise_std, 6)
        a[:6] = np.clip(a[:6], -1.0, 1.0)
        a[6] = gripper
        # the env's update of its target pose (PlayTableEnv.step; CALVIN's Robot.relative_to_absolute)
        est = self._est + a[:3] * S.MAX_REL_POS
        if self.workspace is not None:
            est = np.clip(est, *self.workspace)
        if self.max_target_lead is not None:
            est = np.clip(est, tcp - self.max_target_lead, tcp + self.max_target_lead)
        self._est = est
        return a.astype(np.float32)

    # ------------------------------------------------------------ planning
    def _plan(self, robot: np.ndarray, scene: np.ndarray) -> None:
        self._attempt += 1
        self._steps = 0
        body, grip = self._body(scene)
        gripper_now = OPEN if robot[S.GRIPPER_ACTION] >= 0 else CLOSE
        hold = robot[:3].copy()
        self._phases = []
        if gripper_now == CLOSE and grip == OPEN:  # let go in place first (e.g. of the switch knob)
            self._phases.append(
                Phase(
                    "release",
                    lambda r, s, h=hold: h,
                    OPEN,
                    until=lambda r, s: r[S.GRIPPER_WIDTH] > 0.07,
                    max_steps=8,
                )
            )
        first_xy = body[0].target(robot, scene)[:2]
        near = np.linalg.norm(first_xy - robot[:2]) < 0.02
        safe_z = self.geo.travel_z
        if robot[2] < safe_z - 0.03 and not near:  # clear upwards before travelling
            self._phases.append(
                Phase(
                    "clear", lambda r, s, h=hold: np.array([h[0], h[1], safe_z]), grip, tol=0.03, max_steps=30
                )
            )
        self._phases.extend(body)

    def _body(self, scene: np.ndarray) -> tuple[list[Phase], float]:
        """The task's own phases and the gripper state it travels with, chosen by its rule."""
        match self._task.rule:
            case DoorRule(door="drawer") as rule:
                return self._drawer(scene, rule.opening), CLOSE
            case DoorRule(door="slider") as rule:
                return self._slider(scene, rule.opening), CLOSE
            case LightRule(light="lightbulb", to=1):
                return self._switch_up(), OPEN if self.geo.switch_grasp else CLOSE
            case LightRule(light="lightbulb", to=0):
                return self._switch_down(), CLOSE
            case LightRule(light="led"):
                return self._button(), CLOSE
            case PushRule() as rule:
                return self._push(scene, rule.block, rule.direction < 0), CLOSE
        raise ValueError(f"no scripted plan for task {self.task!r}")  # pragma: no cover - play tasks have one

    # ------------------------------------------------------------ per-task plans
    def _drawer(self, scene: np.ndarray, opening: bool) -> list[Phase]:
        handle = self.geo.drawer_handle
        up = self.geo.drawer_above_z - handle.point[2]
        start = float(scene[S.DRAWER])

        def at(q, dz=0.0):
            return handle.at(q) + (0.0, 0.0, dz)

        goal = S.JOINT_RANGES["drawer"][1] - 0.01 if opening else 0.0
        reached = (
            (lambda r, s: s[S.DRAWER] >= min(start + 0.15, goal))
            if opening
            else (lambda r, s: s[S.DRAWER] <= max(start - 0.15, 0.005))
        )
        return [
            Phase("above", lambda r, s: at(s[S.DRAWER], up), CLOSE, tol=0.015),
            Phase("down", lambda r, s: at(s[S.DRAWER]), CLOSE, tol=0.008, max_steps=30),
            Phase(
                "pull" if opening else "push",
                lambda r, s: at(goal + (-0.02 if not opening else 0.02)),
                CLOSE,
                until=reached,
                max_steps=40,
            ),
            Phase("retreat", lambda r, s: at(s[S.DRAWER], up) + (0, -0.02, 0), CLOSE, tol=0.02, max_steps=20),
        ]

    def _slider(self, scene: np.ndarray, left: bool) -> list[Phase]:
        start = float(scene[S.SLIDER])
        side = 1.0 if left else -1.0  # stand on the +x side of the handle to push it left (-x)
        offset = np.array([side * (0.01 + FINGER_HALF_X + 0.01), 0.0, 0.0])
        goal = S.JOINT_RANGES["slider"][1] - 0.01 if left else 0.01
        z_above = self.geo.travel_z + 0.02
        handle = self.geo.slider_handle

        def at(q):
            return handle.at(q) + offset

        def above(r, s):
            p = at(s[S.SLIDER])
            return np.array([p[0], p[1], z_above])

        reached = (
            (lambda r, s: s[S.SLIDER] >= min(start + 0.17, goal))
            if left
            else (lambda r, s: s[S.SLIDER] <= max(start - 0.17, goal))
        )
        return [
            Phase("above", above, CLOSE, tol=0.012),
            Phase("down", lambda r, s: at(s[S.SLIDER]), CLOSE, tol=0.01, max_steps=30),
            Phase("push", lambda r, s: at(goal + side * 0.02), CLOSE, until=reached, max_steps=40),
            Phase("retreat", lambda r, s: np.array([r[0], r[1], z_above]), CLOSE, tol=0.02, max_steps=20),
        ]

    def _switch_up(self) -> list[Phase]:
        lift_to = S.JOINT_RANGES["switch"][1] - 0.008
        knob = self.geo.switch_handle

        def at(q, dz=0.0):
            return knob.at(q) + (0.0, 0.0, dz)

        if not self.geo.switch_grasp:  # push the bar's front face up its rail with closed fingers
            # press into the face (+y) at the knob's current height: the rail turns the push into the climb
            into = np.array([0.0, 0.03, 0.004])
            return [
                Phase("above", lambda r, s: at(s[S.SWITCH], 0.07) - (0.0, 0.02, 0.0), CLOSE, tol=0.012),
                Phase(
                    "down", lambda r, s: at(s[S.SWITCH]) - (0.0, 0.005, 0.0), CLOSE, tol=0.008, max_steps=30
                ),
                Phase(
                    "push",
                    lambda r, s: at(s[S.SWITCH]) + into,
                    CLOSE,
                    until=lambda r, s: s[S.SWITCH] >= lift_to - 0.005,
                    max_steps=50,
                ),
                Phase(
                    "retreat",
                    lambda r, s: at(s[S.SWITCH], 0.04) - (0.0, 0.05, 0.0),
                    CLOSE,
                    tol=0.02,
                    max_steps=20,
                ),
            ]
        return [
            Phase("above", lambda r, s: at(s[S.SWITCH], 0.07), OPEN, tol=0.012),
            Phase("down", lambda r, s: at(s[S.SWITCH]), OPEN, tol=0.01, max_steps=30),
            Phase(
                "grasp",
                lambda r, s: at(s[S.SWITCH]),
                CLOSE,
                until=lambda r, s: r[S.GRIPPER_WIDTH] < 0.03,
                min_steps=3,
                max_steps=10,
            ),
            Phase(
                "lift",
                lambda r, s: at(lift_to + 0.01),
                CLOSE,
                until=lambda r, s: s[S.SWITCH] >= lift_to - 0.005,
                max_steps=30,
            ),
            Phase(
                "release",
                lambda r, s: at(s[S.SWITCH]),
                OPEN,
                until=lambda r, s: r[S.GRIPPER_WIDTH] > 0.07,
                min_steps=2,
                max_steps=10,
            ),
            Phase("retreat", lambda r, s: at(s[S.SWITCH], 0.07), OPEN, tol=0.02, max_steps=20),
        ]

    def _switch_down(self) -> list[Phase]:
        top = np.asarray(
            self.geo.switch_press_offset
        )  # the knob's top plus the fingertips' reach below the TCP
        knob = self.geo.switch_handle

        def at(q, dz=0.0):
            return knob.at(q) + top + (0.0, 0.0, dz)

        return [
            Phase("above", lambda r, s: at(s[S.SWITCH], 0.04), CLOSE, tol=0.012),
            Phase(
                "press", lambda r, s: at(-0.01), CLOSE, until=lambda r, s: s[S.SWITCH] <= 0.012, max_steps=30
            ),
            Phase("retreat", lambda r, s: at(s[S.SWITCH], 0.06), CLOSE, tol=0.02, max_steps=20),
        ]

    def _button(self) -> list[Phase]:
        button = self.geo.button_top

        def at(dz):
            return button.at(0.0) + (0.0, 0.0, dz)

        full = S.JOINT_RANGES["button"][1]
        state = {"pressed": False}

        def pressed(r, s):
            state["pressed"] |= s[S.BUTTON] >= 0.8 * full
            return state["pressed"]

        return [
            Phase("above", lambda r, s: at(0.05), CLOSE, tol=0.012),
            Phase("press", lambda r, s: at(-full - 0.01), CLOSE, until=pressed, max_steps=30),
            Phase("retreat", lambda r, s: at(0.06), CLOSE, tol=0.02, max_steps=20),
        ]

    def _push(self, scene: np.ndarray, color: str, left: bool) -> list[Phase]:
        pos0, yaw0 = _block(scene, color)
        d = -1.0 if left else 1.0
        distance = 0.14

        def behind(s):
            pos, yaw = _block(s, color)
            return np.array(
                [pos[0] - d * (_block_half_x(color, yaw) + FINGER_HALF_X + 0.012), pos[1], pos[2] - 0.006]
            )

        def moved(r, s):
            return d * (_block(s, color)[0][0] - pos0[0]) > 0.125

        contact = behind(scene)

        def push_target(r, s):
            pos, _ = _block(s, color)
            return np.array([contact[0] + d * (distance + 0.02), pos[1], contact[2]])

        return [
            Phase("above", lambda r, s: np.r_[behind(s)[:2], self.geo.travel_z - 0.04], CLOSE, tol=0.012),
            Phase("down", lambda r, s: behind(s), CLOSE, tol=0.008, max_steps=30),
            Phase("push", push_target, CLOSE, until=moved, max_steps=40, speed=0.6),
            Phase(
                "retreat",
                lambda r, s: np.array([r[0], r[1], self.geo.travel_z - 0.04]),
                CLOSE,
                tol=0.02,
                max_steps=20,
            ),
        ]
