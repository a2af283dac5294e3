"""The feature keys of the project's datasets and batches: the one place that names them.

Where LeRobot has a name for the same key (``lerobot.utils.constants``), the value is LeRobot's;
``LEROBOT_NAMES`` records which, and the test suite checks that they stay equal. The values are written out
rather than imported: importing ``lerobot.utils`` imports torch, which the dataset tools, the writer and the
environments do without.
"""

from __future__ import annotations

OBS_PREFIX = "observation."
STATE_KEY = "observation.state"
IMAGES_PREFIX = "observation.images"
IMAGE_KEY = f"{IMAGES_PREFIX}.static"  # the project's camera (a policy reads any camera: its image_key)
ROBOT_OBS_KEY = "observation.robot_obs"
SCENE_KEY = "observation.scene_state"  # CALVIN's scene_obs, under the project's name
ENV_STATE_KEY = "observation.environment_state"  # LeRobot's name, as in the Hub's CALVIN datasets
SCENE_KEYS = (SCENE_KEY, ENV_STATE_KEY)
TASK_ID_KEY = "observation.task_id"
ACTION_KEY = "action"
REWARD_KEY = "next.reward"
DONE_KEY = "next.done"
SUCCESS_KEY = "next.success"
TASK_KEY = "task"  # LeRobot's per-frame instruction
TASK_INDEX_KEY = "task_index"  # LeRobot's per-frame index into the dataset's task table

# (H + 1,) bool per window, whether the recorded action of a frame is worth imitating: an online rollout's only
# before its success (the online sampler adds it); offline play's always, unless the dataset stores it per frame
# (``limt-dataset record-play --random_segments``: False on the random-action frames).
IMITATE_KEY = "limt.imitate"
# Not stored: (B, T) int64, the row each window frame was read from (with the owner's offset, unique within a
# sampler), so that a consumer can cache per-frame work (LIMT's tokens) across batches.
FRAME_ID_KEY = "limt.frame_id"
# The registry name of the preprocessor step that completes lerobot-train's batches from the training dataset
# (the plugin's ``DatasetWindowsStep``); pipelines fed by other sources (the online sampler, an env) drop it.
DATASET_WINDOWS_STEP = "limt_dataset_windows"

LEROBOT_NAMES = {  # lerobot.utils.constants' name -> the key here
    "OBS_PREFIX": OBS_PREFIX, "OBS_STATE": STATE_KEY, "OBS_IMAGES": IMAGES_PREFIX,
    "OBS_ENV_STATE": ENV_STATE_KEY, "ACTION": ACTION_KEY, "REWARD": REWARD_KEY, "DONE": DONE_KEY,
    "SUCCESS": SUCCESS_KEY,
}
