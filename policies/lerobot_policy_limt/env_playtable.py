"""LeRobot env plugin for the built-in play table: ``--env.type=limt_playtable``.

``PlayTableEnvConfig`` builds ``limt/PlayTable-v0`` vector envs for ``lerobot-eval`` and the online
loop. ``task`` is one play-table task (default ``open_drawer``), ``"multi"`` (the six target tasks of
the paper) or a comma-separated list; ``create_envs`` returns ``{"limt_playtable": {i: vec_env}}``
with one vector env per task, in that order (LeRobot's multi-task layout, as for LIBERO).

Observation keys: the env returns ``pixels`` (H, W, 3) uint8, ``agent_pos`` (7,), ``robot_obs`` (15,)
and ``scene_obs`` (24,). LeRobot's ``preprocess_observation`` turns them into ``observation.image``,
``observation.state``, ``observation.robot_obs`` and ``observation.scene_obs``; this config's env
preprocessor renames the first and the last to the project's dataset keys
``observation.images.static`` and ``observation.scene_state`` (DESIGN.md, data contract).

Evaluation uses the validation instruction by default (``instruction_split="val"``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import PolicyProcessorPipeline, RenameObservationsProcessorStep
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE, OBS_STR

from limt_lerobot.data.keys import IMAGE_KEY, SCENE_KEY

# GYM_ID = "limt/PlayTable-v0". make_playtable_env is a light module-level factory: AsyncVectorEnv's
# forkserver workers unpickle it without importing this plugin package (and with it the policy).
from limt_lerobot.envs.playtable import GYM_ID, make_playtable_env


def _target_tasks() -> tuple[str, ...]:
    from limt_lerobot.tasks.registry import TARGET_TASKS

    return TARGET_TASKS


@EnvConfig.register_subclass("limt_playtable")
@dataclass
class PlayTableEnvConfig(EnvConfig):
    """The play table (a PyBullet scene shaped like CALVIN's environment D) as a LeRobot env."""

    task: str | None = "open_drawer"
    fps: int = 30
    episode_length: int = 360  # CALVIN's EP_LEN; the online loop's rollouts use their own T
    image_size: int = 64
    instruction_split: str = "val"
    terminate_on_success: bool = True
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(7,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": IMAGE_KEY}
    )

    def __post_init__(self):
        self.features["pixels"] = PolicyFeature(
            type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
        )
        self.task_names()  # validate early, with the list of known tasks

    @property
    def package_name(self) -> str:
        return "limt_lerobot.envs"

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def reward_geometry(self) -> str:
        """Whose positions the rewards of this env's transitions use (``limt_lerobot.tasks.geometry``)."""
        return "playtable"

    def task_names(self) -> tuple[str, ...]:
        """The canonical task names this config evaluates (one vector env each)."""
        from limt_lerobot.tasks.registry import PLAY_TASKS

        if self.task in (None, "", "multi"):
            names = _target_tasks() if self.task == "multi" else ("open_drawer",)
        else:
            names = tuple(t.strip() for t in str(self.task).split(",") if t.strip())
        unknown = [t for t in names if t not in PLAY_TASKS]
        if unknown or not names:
            raise ValueError(
                f"env.task={self.task!r}: unknown play-table task(s) {unknown}; use 'multi', one of "
                f"{', '.join(PLAY_TASKS)}, or a comma-separated list"
            )
        return names

    def gym_kwargs_for(self, task: str) -> dict:
        return {
            "task": task,
            "image_size": self.image_size,
            "instruction_split": self.instruction_split,
            "terminate_on_success": self.terminate_on_success,
            "render_mode": self.render_mode,
            "max_episode_steps": self.episode_length,
        }

    @property
    def gym_kwargs(self) -> dict:
        return self.gym_kwargs_for(self.task_names()[0])

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs!r}")
        use_async = use_async_envs and n_envs > 1
        env_cls = gym.vector.AsyncVectorEnv if use_async else gym.vector.SyncVectorEnv
        extra = {"context": "forkserver"} if use_async else {}
        from gymnasium.vector import AutoresetMode

        out: dict[int, gym.vector.VectorEnv] = {}
        for i, task in enumerate(self.task_names()):
            fn = functools.partial(make_playtable_env, self.disable_env_checker, **self.gym_kwargs_for(task))
            out[i] = env_cls([fn] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP, **extra)
        return {self.type: out}

    def get_env_processors(self):
        rename = RenameObservationsProcessorStep(
            rename_map={OBS_IMAGE: IMAGE_KEY, f"{OBS_STR}.scene_obs": SCENE_KEY}
        )
        return PolicyProcessorPipeline(steps=[rename]), PolicyProcessorPipeline(steps=[])
