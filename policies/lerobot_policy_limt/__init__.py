"""LeRobot plugin for LIMT: registers ``--policy.type=limt``, ``--env.type=limt_playtable``
and ``--env.type=calvin``.

LeRobot's CLIs import this package automatically (its distribution name starts with
``lerobot_policy_``); in a plain script, ``import lerobot_policy_limt`` before ``from_pretrained``.
"""

from .configuration_limt import LIMTConfig
from .env_playtable import PlayTableEnvConfig  # noqa: F401  (registers limt_playtable)
from .env_calvin import CalvinEnvConfig  # noqa: F401  (registers calvin; needs calvin_env only to make envs)
from .modeling_limt import LIMTPolicy
from .processor_limt import make_limt_pre_post_processors

# the baselines (--policy.type=mtsac / mbrl_st / lcbc); after LIMT's own modules, which MBRL-ST builds on
from limt_lerobot.baselines import configuration_lcbc, configuration_mbrl_st, configuration_mtsac  # noqa: E402, F401

__all__ = ["LIMTConfig", "LIMTPolicy", "make_limt_pre_post_processors", "PlayTableEnvConfig",
           "CalvinEnvConfig"]
