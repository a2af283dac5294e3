"""LeRobot plugin for LIMT: registers ``--policy.type=limt`` and ``--env.type=limt_playtable``.

LeRobot's CLIs import this package automatically (its distribution name starts with
``lerobot_policy_``); in a plain script, ``import lerobot_policy_limt`` before ``from_pretrained``.
"""

from .configuration_limt import LIMTConfig
from .env_playtable import PlayTableEnvConfig  # noqa: F401  (registers limt_playtable)
from .modeling_limt import LIMTPolicy
from .processor_limt import make_limt_pre_post_processors

__all__ = ["LIMTConfig", "LIMTPolicy", "make_limt_pre_post_processors", "PlayTableEnvConfig"]
