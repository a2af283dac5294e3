"""LeRobot env plugin for CALVIN's environment D: ``--env.type=calvin`` (needs calvin_env, not on PyPI).

``CalvinEnvConfig`` is the play table's config (``PlayTableEnvConfig``: the same fields, observation keys,
features, processors and multi-task layout ``{"calvin": {i: vec_env}}``) over
``limt_lerobot.envs.calvin.CalvinEnv``, so ``lerobot-eval``, ``limt eval`` and ``limt train-online`` run
on it unchanged. ``task`` takes the CALVIN env's tasks (``CALVIN_TASKS``: the paper's six, ``multi``, and
the two light-off tasks). More fields: ``data_path`` (scene assets; default the calvin_env checkout's
``data/`` or ``$CALVIN_ENV_DATA``), ``use_egl`` and ``render_size`` (the static camera's resolution; default
the image size, 200 = CALVIN's native view box-resized like converted CALVIN data). Instructions are CALVIN's
own directives; ``instruction_split=test`` evaluates with CALVIN's validation directive of each task (``dev`` and
``val`` with this project's development wordings).

The config itself needs nothing beyond LeRobot; ``create_envs`` raises ``CalvinNotInstalledError`` with the
install instructions when calvin_env is missing.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import gymnasium as gym
from lerobot.envs.configs import EnvConfig

from limt_lerobot.envs.calvin import (
    CALVIN_TASKS,
    GEOMETRY,
    GYM_ID,
    make_calvin_env,
    require_calvin_env,
    resolve_data_path,
)
from limt_lerobot.tasks.registry import ALL_TASKS, TARGET_TASKS

from .env_playtable import PlayTableEnvConfig


@EnvConfig.register_subclass("calvin")
@dataclass
class CalvinEnvConfig(PlayTableEnvConfig):
    """calvin_env's PlayTableSimEnv (scene D) with the play table's interface."""

    data_path: str | None = None
    use_egl: bool = False
    render_size: int | None = None

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def package_name(self) -> str:
        return "limt_lerobot.envs.calvin"

    @property
    def reward_geometry(self) -> str:
        return GEOMETRY

    def task_names(self) -> tuple[str, ...]:
        if self.task in (None, "", "multi"):
            names = TARGET_TASKS if self.task == "multi" else ("open_drawer",)
        else:
            names = tuple(t.strip() for t in str(self.task).split(",") if t.strip())
        unknown = [t for t in names if t not in CALVIN_TASKS]
        if unknown or not names:
            contact = [t for t in unknown if t in ALL_TASKS]
            why = (
                f" ({', '.join(contact)}: CALVIN decides their success with contact information, which the scene "
                "state does not carry)"
                if contact
                else ""
            )
            raise ValueError(
                f"env.task={self.task!r}: unknown CALVIN task(s) {unknown}{why}; use 'multi', one of "
                f"{', '.join(CALVIN_TASKS)}, or a comma-separated list"
            )
        return names

    def gym_kwargs_for(self, task: str) -> dict:
        return {
            **super().gym_kwargs_for(task),
            "data_path": self.data_path,
            "use_egl": self.use_egl,
            "render_size": self.render_size,
        }

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        require_calvin_env()  # the install instructions, before any vector env starts
        resolve_data_path(self.data_path)  # a wrong assets path, named, before any vector env starts
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs!r}")
        from gymnasium.vector import AutoresetMode

        # One sim per process whenever there are several: calvin_env issues some pybullet calls without a
        # client id (they go to the process's first client), so sims sharing a process may interfere.
        use_async = n_envs > 1
        env_cls = gym.vector.AsyncVectorEnv if use_async else gym.vector.SyncVectorEnv
        extra = {"context": "forkserver"} if use_async else {}
        out: dict[int, gym.vector.VectorEnv] = {}
        for i, task in enumerate(self.task_names()):
            fn = functools.partial(make_calvin_env, self.disable_env_checker, **self.gym_kwargs_for(task))
            out[i] = env_cls([fn] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP, **extra)
        return {self.type: out}
