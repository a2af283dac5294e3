"""CALVIN backend: calvin_env's ``PlayTableSimEnv`` (scene D) behind the play table's gymnasium API.

``CalvinEnv`` exposes what ``PlayTableEnv`` exposes, so the LeRobot config (``--env.type=calvin``), the
evaluation and the online loop treat both alike:

* observations ``pixels`` (H, W, 3) uint8 from CALVIN's static camera rendered at ``image_size`` (or rendered
  at ``render_size``, e.g. CALVIN's native 200, and box-resized to ``image_size`` the way
  ``limt-dataset convert-calvin`` resizes), ``agent_pos`` (7,) = ``robot_obs[:7]``, ``robot_obs`` (15,) and
  ``scene_obs`` (24,) with the blocks in red, blue, pink order (the project's layout);
* 7-d relative Cartesian actions in [-1, 1], the gripper binarised to exactly -1 / +1 (calvin_env asserts
  it), applied by calvin_env's own ``step``: ``robot.apply_action``, 8 physics substeps, then
  ``scene.step()`` (which is what updates the lightbulb and the LED);
* ``reset(options={"task": ...})`` draws a start state in which the task is feasible by the task
  registry's ``Task.feasible`` in scene D's geometry (rejection sampling over the fixture joints, lights
  consistent with the switch, blocks on scene D's surfaces, robot at CALVIN's neutral evaluation pose);
* instructions are CALVIN's own (``limt_lerobot.tasks.calvin_language``): a training directive per episode, or the
  validation directive with ``instruction_split="test"`` (the paper's evaluation); ``"dev"`` draws this
  project's development instructions of the task and ``"val"`` is the first of them (never the test set);
* ``info["is_success"]`` and the reward (1.0 on successful steps) come from the registry's success rule
  on the scene state at the episode start (or the last ``set_task``) and now, as in the play table;
  ``tests/test_calvin_real.py`` and ``studies/calvin_oracle.py`` check that rule against calvin_env's own
  ``Tasks`` oracle. Rewards in datasets recorded here use scene D's positions (geometry ``calvin_d``).

calvin_env is not on PyPI (``make calvin`` installs it); without it, building the env raises
``CalvinNotInstalledError`` whose message says how to install it (``INSTALL_HELP``).
"""

from __future__ import annotations

import importlib.util
import inspect
import math
import os
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from limt_lerobot.tasks import registry as task_registry
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.geometry import CALVIN_D

GYM_ID = "limt/Calvin-v0"
DEFAULT_MAX_EPISODE_STEPS = 360  # CALVIN's EP_LEN
STATE_BOUND = 10.0
DATA_PATH_ENV = "CALVIN_ENV_DATA"  # optional: where the scene assets live (default: the checkout's data/)

# Tasks whose success rule reads only scene_obs (the others need CALVIN's contact information).
CALVIN_TASKS: tuple[str, ...] = task_registry.TARGET_TASKS + ("turn_off_lightbulb", "turn_off_led")
GEOMETRY = CALVIN_D.name  # whose positions rewards, feasibility and the scripted expert use here
# What the scripted expert performs in scene D (it cannot reach the top of the switch bar to push it down, so
# turn_off_lightbulb is judged here but not recorded in play).
CALVIN_PLAY_TASKS: tuple[str, ...] = task_registry.TARGET_TASKS + ("turn_off_led",)

# Scene D's block surfaces (calvin_scene_D.yaml); used only when the sim does not expose its own.
DEFAULT_SURFACES = {
    "table": ((0.0, -0.15, 0.46), (0.35, -0.03, 0.46)),
    "slider_left": ((-0.32, 0.05, 0.46), (-0.16, 0.12, 0.46)),
    "slider_right": ((-0.05, 0.05, 0.46), (0.13, 0.12, 0.46)),
}
MIN_BLOCK_GAP = 0.08  # m between block centres at reset

INSTALL_HELP = """\
--env.type=calvin needs calvin_env, which is not installed (it is not on PyPI). In this project:

    make calvin                                  # a vendored copy, when scripts/install_calvin.sh finds one
    make calvin CALVIN_SRC=/path/to/calvin_env   # your own git clone, or a .tar.gz of one

A clone: git clone --recursive https://github.com/mees/calvin_env.git (calvin_env reads its git commit and
its scene assets from the checkout, so it is installed editable where it is). By hand, in another
environment: pip install -e tacto && pip install -e . inside the clone, plus hydra-colorlog.

Environment D's assets are the checkout's data/ folder (about 30 MB for all four tables; scene D needs
calvin_table_D/, franka_panda/, blocks/ and plane.urdf). To use a copy elsewhere, pass
--env.data_path=/path/to/data or set CALVIN_ENV_DATA. Rendering runs on the CPU (use_egl=false) unless
--env.use_egl=true. Without calvin_env, use the built-in play table: --env.type=limt_playtable."""


class CalvinNotInstalledError(ImportError):
    """calvin_env (or one of its own dependencies) cannot be imported; the message says how to install it."""


class CalvinAssetsError(ValueError):
    """The scene assets folder (``--env.data_path`` / ``$CALVIN_ENV_DATA``) is missing or incomplete; the message
    names the folder and what it lacks."""


def calvin_available() -> bool:
    return importlib.util.find_spec("calvin_env") is not None


def require_calvin_env():
    """Import calvin_env or raise ``CalvinNotInstalledError`` with the install instructions."""
    if not calvin_available():
        raise CalvinNotInstalledError(INSTALL_HELP)
    try:
        with warnings.catch_warnings():  # hydra's version_base notice on calvin_env's own decorator
            warnings.simplefilter("ignore")
            import calvin_env
            import calvin_env.envs.play_table_env  # noqa: F401
        import hydra  # noqa: F401  (calvin_env builds its env through hydra)
    except ImportError as exc:
        raise CalvinNotInstalledError(
            f"calvin_env is installed but does not import ({exc}).\n\n{INSTALL_HELP}"
        ) from None
    return calvin_env


def calvin_conf_dir() -> Path:
    """calvin_env's hydra config folder (in its checkout, beside the package)."""
    calvin_env = require_calvin_env()
    conf_dir = Path(calvin_env.__file__).resolve().parents[1] / "conf"
    if not (conf_dir / "config_data_collection.yaml").is_file():
        raise CalvinNotInstalledError(
            f"calvin_env's configs are not at {conf_dir}: install calvin_env editable from "
            f"its git checkout.\n\n{INSTALL_HELP}"
        )
    return conf_dir


def check_data_path(data_path: str | Path, scene: str = "calvin_scene_D") -> Path:
    """``data_path`` as an absolute folder holding scene D's assets; a ValueError names what is missing where."""
    root = Path(data_path).expanduser().absolute()
    table = {
        "calvin_scene_A": "calvin_table_A",
        "calvin_scene_B": "calvin_table_B",
        "calvin_scene_C": "calvin_table_C",
        "calvin_scene_D": "calvin_table_D",
    }.get(scene, "calvin_table_D")
    if not root.is_dir():
        raise CalvinAssetsError(
            f"CALVIN assets path {root} (--env.data_path / ${DATA_PATH_ENV}) does not exist"
        )
    missing = [n for n in (table, "franka_panda", "blocks") if not (root / n).is_dir()]
    if missing:
        raise CalvinAssetsError(
            f"CALVIN assets path {root} (--env.data_path / ${DATA_PATH_ENV}) lacks {', '.join(missing)}/: "
            "it must be calvin_env's data/ folder"
        )
    return root


def resolve_data_path(data_path: str | None = None, scene: str = "calvin_scene_D") -> Path:
    """The assets folder to use: ``data_path``, else ``$CALVIN_ENV_DATA``, else the calvin_env checkout's ``data/``
    (checked: ``CalvinAssetsError`` names what is missing)."""
    data_path = data_path or os.environ.get(DATA_PATH_ENV)
    return check_data_path(data_path if data_path else calvin_conf_dir().parent / "data", scene)


def build_calvin_sim(
    data_path: str | None = None,
    seed: int = 0,
    use_egl: bool = False,
    scene: str = "calvin_scene_D",
    image_size: int = 200,
):
    """calvin_env's ``PlayTableSimEnv`` for ``scene`` with only the static camera (rendered at ``image_size``),
    no GUI, no VR and scene info on (the task checks need it), composed from calvin_env's own hydra configs."""
    require_calvin_env()
    import hydra
    from hydra import compose, initialize_config_dir
    from omegaconf import open_dict

    data_root = resolve_data_path(data_path, scene)
    conf_dir = calvin_conf_dir()
    kw = (
        {"version_base": None}
        if "version_base" in inspect.signature(initialize_config_dir).parameters
        else {}
    )
    # colorlog logging needs the hydra-colorlog plugin; the default logging keeps hydra quiet without it
    overrides = [
        f"scene={scene}",
        "cameras=static_and_gripper",
        "use_vr=false",
        "hydra/job_logging=default",
        "hydra/hydra_logging=default",
    ]
    with initialize_config_dir(config_dir=str(conf_dir), **kw), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # calvin_env's defaults list predates hydra 1.1's `_self_`
        cfg = compose(config_name="config_data_collection", overrides=overrides)
    with open_dict(cfg):
        for cam in [c for c in cfg.cameras if c != "static"]:
            del cfg.cameras[cam]
        cfg.cameras.static.width = int(image_size)
        cfg.cameras.static.height = int(image_size)
        cfg.data_path = str(data_root)
        cfg.env.update(
            show_gui=False, use_vr=False, use_scene_info=True, use_egl=bool(use_egl), seed=int(seed)
        )
    return hydra.utils.instantiate(cfg.env)


def check_calvin_install(data_path: str | None = None) -> str:
    """Build scene D, reset and step it once; a one-line description (raises if anything is missing)."""
    sim = build_calvin_sim(data_path, image_size=64)
    obs = sim.reset()
    obs, *_ = sim.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    shape = tuple(obs["rgb_obs"]["rgb_static"].shape)
    del sim  # its __del__ disconnects
    return (
        f"calvin_env {Path(require_calvin_env().__file__).resolve().parents[1]} builds scene D: static camera "
        f"{shape}, robot_obs {tuple(obs['robot_obs'].shape)}, scene_obs {tuple(obs['scene_obs'].shape)}"
    )


def calvin_task(name) -> task_registry.Task:
    """The registry's task ``name`` if the CALVIN backend can judge it; a ValueError says why not otherwise."""
    if name in CALVIN_TASKS:
        return task_registry.get_task(name)
    task_registry.get_task(name)  # unknown names: the registry's error
    raise ValueError(
        f"task {name!r} is not available in the CALVIN env: CALVIN decides its success with contact "
        f"information (calvin_env's Tasks), which the scene state does not carry; the CALVIN env's "
        f"tasks: {', '.join(CALVIN_TASKS)}"
    )


def calvin_oracle():
    """calvin_env's own success oracle: ``Tasks`` built from ``conf/tasks/new_playtable_tasks.yaml``; call
    ``get_task_info_for_set(start_info, end_info, {task})`` on ``sim.get_info()`` dicts."""
    import hydra
    from omegaconf import OmegaConf

    return hydra.utils.instantiate(OmegaConf.load(calvin_conf_dir() / "tasks" / "new_playtable_tasks.yaml"))


def binarize_gripper(action: np.ndarray) -> np.ndarray:
    """(7,) float64 copy with the gripper exactly +1 or -1 (``S.gripper_command``), as calvin_env's robot
    asserts."""
    a = np.array(action, dtype=np.float64)
    a[S.ACTION_GRIPPER] = S.gripper_command(a[S.ACTION_GRIPPER])
    return a


class CalvinEnv(gym.Env):
    """Gymnasium env around calvin_env's ``PlayTableSimEnv``; see the module docstring.

    Args: as ``PlayTableEnv`` (``task`` from ``CALVIN_TASKS``, ``image_size``, ``render_mode``,
    ``instruction_split``, ``terminate_on_success``), plus ``data_path`` (scene assets; default the
    calvin_env checkout's ``data/`` or ``$CALVIN_ENV_DATA``), ``use_egl``, ``render_size`` (the static
    camera's resolution; default ``image_size``, 200 renders CALVIN's native view and box-resizes it) and
    ``sim`` (an already built ``PlayTableSimEnv``-like object). Instructions are CALVIN's own directives
    (``limt_lerobot.tasks.calvin_language``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": S.CONTROL_HZ}
    geometry = GEOMETRY  # whose positions rewards of this env's transitions use

    def __init__(
        self,
        task: str = "open_drawer",
        image_size: int = 64,
        render_mode: str | None = "rgb_array",
        instruction_split: str = "train",
        terminate_on_success: bool = True,
        data_path: str | None = None,
        use_egl: bool = False,
        render_size: int | None = None,
        sim=None,
    ):
        super().__init__()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use 'rgb_array' (or None)")
        if instruction_split not in task_registry.INSTRUCTION_SPLITS:
            raise ValueError(
                f"instruction_split {instruction_split!r} must be one of "
                f"{', '.join(task_registry.INSTRUCTION_SPLITS)}"
            )
        self._task = self._calvin_task(task)
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self.instruction_split = instruction_split
        self.terminate_on_success = bool(terminate_on_success)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        lim = STATE_BOUND
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8),
                "agent_pos": spaces.Box(-lim, lim, (S.PROPRIO_DIM,), np.float32),
                "robot_obs": spaces.Box(-lim, lim, (S.ROBOT_OBS_DIM,), np.float32),
                "scene_obs": spaces.Box(-lim, lim, (S.SCENE_OBS_DIM,), np.float32),
            }
        )
        self.render_size = int(render_size or image_size)
        self.sim = (
            sim
            if sim is not None
            else build_calvin_sim(data_path, use_egl=use_egl, image_size=self.render_size)
        )
        names = [obj.name for obj in self.sim.scene.movable_objects]
        try:  # CALVIN's scene_obs lists blocks in the scene yaml's order; ours is red, blue, pink
            self._calvin_block = [names.index(f"block_{c}") for c in S.BLOCKS]
        except ValueError:
            raise ValueError(
                f"the CALVIN scene's movable objects are {names}; expected block_red, block_blue and "
                "block_pink (scene D)"
            ) from None
        surfaces = getattr(self.sim.scene, "surfaces", None) or DEFAULT_SURFACES
        self._surfaces = {
            k: np.asarray([list(map(float, v[0])), list(map(float, v[1]))]) for k, v in surfaces.items()
        }
        self.task_description = task_registry.calvin_instructions_of(self._task.name, instruction_split)[0]
        self._start_scene = np.zeros(S.SCENE_OBS_DIM, np.float32)
        self._robot = np.zeros(S.ROBOT_OBS_DIM, np.float32)
        self._scene_obs = np.zeros(S.SCENE_OBS_DIM, np.float32)
        self._pixels = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        self._success = False
        # calvin_env's info dicts (robot and scene info) now and at the episode start / last set_task: what
        # calvin_env's own Tasks oracle compares (studies/calvin_oracle.py)
        self.sim_info: dict | None = None
        self.start_sim_info: dict | None = None

    # ------------------------------------------------------------ task and instruction (as PlayTableEnv)
    @staticmethod
    def _calvin_task(name) -> task_registry.Task:
        return calvin_task(name)

    @property
    def task_name(self) -> str:
        return self._task.name

    @property
    def task(self) -> str:
        return self.task_description

    def _pick_instruction(self, instruction: str | None) -> str:
        if instruction is not None:
            return instruction
        texts = self.split_instructions
        return texts[int(self.np_random.integers(len(texts)))]

    @property
    def split_instructions(self) -> tuple[str, ...]:
        """The instructions of the current task in this env's ``instruction_split`` (CALVIN's lists)."""
        return task_registry.calvin_instructions_of(self._task.name, self.instruction_split)

    def set_task(self, name: str, instruction: str | None = None) -> None:
        """Switch to task ``name`` mid-episode; success is then measured from the current state."""
        self._task = self._calvin_task(name)
        self.task_description = self._pick_instruction(instruction)
        self._start_scene = self._scene_obs.copy()
        self.start_sim_info = self.sim_info
        self._success = False

    # ------------------------------------------------------------ block order
    def _to_project_order(self, scene_obs: np.ndarray) -> np.ndarray:
        s = np.asarray(scene_obs, np.float32).copy()
        blocks = np.asarray(scene_obs, np.float32)[6:24].reshape(3, 6)
        s[6:24] = blocks[self._calvin_block].reshape(-1)
        return s

    def _to_calvin_order(self, scene_obs: np.ndarray) -> np.ndarray:
        s = np.asarray(scene_obs, np.float64).copy()
        ours = np.asarray(scene_obs, np.float64)[6:24].reshape(3, 6)
        blocks = np.empty_like(ours)
        blocks[self._calvin_block] = ours
        s[6:24] = blocks.reshape(-1)
        return s

    # ------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        options.pop("lerobot_new_rollout", None)
        unknown = set(options) - {"task", "instruction"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; accepted: 'task', 'instruction'")
        if options.get("task") is not None:
            self._task = self._calvin_task(options["task"])
        for _ in range(100):
            wanted = sample_start_scene(self._task, self.np_random, self._surfaces)
            obs = self.sim.reset(
                robot_obs=np.asarray(S.NEUTRAL_ROBOT_OBS, np.float64), scene_obs=self._to_calvin_order(wanted)
            )
            self._read(obs)
            if self._task.feasible(self._scene_obs, GEOMETRY) and not self._task.success(
                self._scene_obs, self._scene_obs
            ):
                break
        else:
            raise RuntimeError(
                f"could not reach a feasible start state for task {self._task.name!r} in 100 tries"
            )
        self.task_description = self._pick_instruction(options.get("instruction"))
        self._start_scene = self._scene_obs.copy()
        self.sim_info = self.start_sim_info = self.sim.get_info()
        self._success = False
        return self._obs(), self._info()

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action {action!r} must be 7 finite numbers: dpos (3), deuler (3), gripper")
        obs, _, _, self.sim_info = self.sim.step(
            binarize_gripper(np.clip(a, -1.0, 1.0))
        )  # physics, scene.step()
        self._read(obs)
        self._success = self._task.success(self._start_scene, self._scene_obs)
        terminated = self._success and self.terminate_on_success
        return self._obs(), float(self._success), terminated, False, self._info()

    def render(self):
        return self._pixels.copy() if self.render_mode == "rgb_array" else None

    def close(self):
        # dropping the sim disconnects it (PlayTableSimEnv.__del__ closes; closing twice raises in pybullet)
        self.sim = None

    # ------------------------------------------------------------ helpers
    def _read(self, obs: dict) -> None:
        from limt_lerobot.data import resize_image

        self._robot = np.asarray(obs["robot_obs"], np.float32)[: S.ROBOT_OBS_DIM].copy()
        self._scene_obs = self._to_project_order(obs["scene_obs"])
        rgb = np.asarray(obs["rgb_obs"]["rgb_static"], np.uint8)
        self._pixels = rgb if rgb.shape[0] == self.image_size else resize_image(rgb, self.image_size)

    def _obs(self) -> dict:
        return {
            "pixels": self._pixels,
            "agent_pos": self._robot[: S.PROPRIO_DIM].copy(),
            "robot_obs": self._robot.copy(),
            "scene_obs": self._scene_obs.copy(),
        }

    def _info(self) -> dict:
        return {"is_success": bool(self._success), "task": self._task.name}


def sample_start_scene(task: task_registry.Task, rng: np.random.Generator, surfaces=None) -> np.ndarray:
    """A scene_obs (24,) in the project's layout for a reset: fixture joints uniform in scene D's ranges,
    redrawn until ``task.feasible`` holds (up to 100 draws), the lightbulb on exactly when the switch is
    above its threshold, the LED random, blocks on scene D's surfaces (uniform yaw, apart)."""
    R = S.JOINT_RANGES
    s = np.zeros(S.SCENE_OBS_DIM, np.float64)
    for _ in range(100):
        s[S.SLIDER] = rng.uniform(*R["slider"])
        s[S.DRAWER] = rng.uniform(*R["drawer"])
        s[S.BUTTON] = 0.0
        s[S.SWITCH] = rng.uniform(*R["switch"])
        if abs(s[S.SWITCH] - S.SWITCH_THRESHOLD) < 0.01:  # not resting right at the threshold
            s[S.SWITCH] = S.SWITCH_THRESHOLD + math.copysign(0.01, s[S.SWITCH] - S.SWITCH_THRESHOLD)
        s[S.LIGHTBULB] = float(s[S.SWITCH] > S.SWITCH_THRESHOLD)
        s[S.LED] = float(rng.integers(2))
        if task.feasible(s, GEOMETRY):
            break
    surf = {k: np.asarray(v, np.float64) for k, v in (surfaces or DEFAULT_SURFACES).items()}
    names = list(surf)
    placed: list[np.ndarray] = []
    for i in range(len(S.BLOCKS)):
        for _ in range(1000):
            lo, hi = surf[names[int(rng.integers(len(names)))]]
            pos = rng.uniform(lo, hi)
            if all(np.linalg.norm(pos[:2] - p[:2]) >= MIN_BLOCK_GAP for p in placed):
                break
        placed.append(pos)
        s[6 + 6 * i : 9 + 6 * i] = pos
        s[9 + 6 * i : 12 + 6 * i] = (0.0, 0.0, rng.uniform(-math.pi, math.pi))
    return s


def make_calvin_env(disable_env_checker: bool = True, **gym_kwargs) -> gym.Env:
    """``gym.make("limt/Calvin-v0", **gym_kwargs)``; a module-level function so vector envs can pickle it.
    Raises ``CalvinNotInstalledError`` (with the install instructions) when calvin_env is missing."""
    require_calvin_env()
    if GYM_ID not in gym.registry:
        register()
    return gym.make(GYM_ID, disable_env_checker=disable_env_checker, **gym_kwargs)


def register() -> None:
    if GYM_ID not in gym.registry:
        gym.register(
            id=GYM_ID,
            entry_point="limt_lerobot.envs.calvin:CalvinEnv",
            max_episode_steps=DEFAULT_MAX_EPISODE_STEPS,
        )


register()
