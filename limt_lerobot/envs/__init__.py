"""Environments: the built-in play table and the CALVIN backend.

Importing this package registers the play table with gymnasium as ``limt/PlayTable-v0``
(``gym.make("limt/PlayTable-v0", task="open_drawer", image_size=64)``; ``max_episode_steps``
defaults to CALVIN's 360 and can be overridden in ``gym.make``).
"""

import gymnasium as gym

PLAYTABLE_GYM_ID = "limt/PlayTable-v0"
PLAYTABLE_MAX_EPISODE_STEPS = 360

if PLAYTABLE_GYM_ID not in gym.registry:
    gym.register(
        id=PLAYTABLE_GYM_ID,
        entry_point="limt_lerobot.envs.playtable:PlayTableEnv",
        max_episode_steps=PLAYTABLE_MAX_EPISODE_STEPS,
    )
