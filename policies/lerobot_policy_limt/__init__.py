"""LeRobot plugin for LIMT: registers ``--policy.type=limt``, the paper's baselines (``mtsac``, ``mbrl_st``,
``lcbc``), ``--env.type=limt_playtable`` and ``--env.type=calvin``.

Every policy follows LeRobot's file conventions: ``configuration_X`` (the config, registered),
``modeling_X`` (the policy over the method's modules in ``limt_lerobot``) and ``processor_X``.

* ``limt``: LIMT; LIMT:nl and LIMT:nlac are configs of it (``language.encoder`` /
  ``language.actor_critic_encoder``);
* ``mtsac``: multi-task SAC on raw images (``encoder=raw``, MT-SAC:raw) or on a frozen pretrained LIMT
  tokenizer's token embeddings (``encoder=token``, MT-SAC:token);
* ``mbrl_st``: MBRL-ST, one LIMT per target task, no sharing;
* ``lcbc``: language-conditioned behaviour cloning on the offline play data.

LeRobot's CLIs import this package automatically (its distribution name starts with
``lerobot_policy_``); in a plain script, ``import lerobot_policy_limt`` before ``from_pretrained``.
"""

from .configuration_lcbc import LCBCConfig
from .configuration_limt import LIMTConfig
from .configuration_mbrl_st import MBRLSTConfig
from .configuration_mtsac import MTSACConfig
from .env_calvin import CalvinEnvConfig  # noqa: F401  (registers calvin; needs calvin_env only to make envs)
from .env_playtable import PlayTableEnvConfig  # noqa: F401  (registers limt_playtable)
from .modeling_limt import LIMTPolicy
from .processor_limt import make_limt_pre_post_processors

__all__ = [
    "LIMTConfig",
    "LIMTPolicy",
    "make_limt_pre_post_processors",
    "MTSACConfig",
    "MBRLSTConfig",
    "LCBCConfig",
    "PlayTableEnvConfig",
    "CalvinEnvConfig",
]
