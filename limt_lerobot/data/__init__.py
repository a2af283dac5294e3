"""The project's datasets: the data contract, writing, reading, validating and publishing LeRobot v3 datasets.

One module per concern; this package re-exports their public names, so ``from limt_lerobot.data import X``
works for each of them:

* ``keys``: the feature keys (the one place that names them);
* ``contract``: what every dataset the project writes holds, its ``meta/limt.json``, and what a policy
  checks of a dataset a user brings (``check_training_dataset``);
* ``episodes``: one episode's arrays and the columns and labels stored for it;
* ``schema`` and ``stats``: LeRobot v3's on-disk layout and its per-feature statistics;
* ``writer``: writing episodes (``LeRobotV3Writer`` directly, ``EpisodeWriter`` for the contract);
* ``readers``, ``validation``: reading and checking a written dataset;
* ``publishing``: atomic publishing (a temporary sibling renamed into place once complete);
* ``libraries``: running ``datasets``/LeRobot quietly; ``lerobot_patch``: a faster image embedding for
  LeRobot's writer, in place only around the project's own ``save_episode`` calls;
* ``errors``: the errors the dataset tools report.
"""

from limt_lerobot.data.contract import (
    CONTRACT_KEYS,
    DEFAULT_IMAGE_SIZE,
    FORMAT_VERSION,
    FPS,
    KINDS,
    LIMT_META,
    REWARD_RULE,
    check_training_dataset,
    contract_features,
    read_limt_meta,
    reward_geometry_of,
    task_names_of,
    write_limt_meta,
)
from limt_lerobot.data.episodes import (
    EpisodeData,
    binarize_gripper,
    compute_labels,
    episode_columns,
    episode_frames,
    has_state_rule,
    resize_image,
)
from limt_lerobot.data.errors import (
    BadInputError,
    DatasetToolError,
    OutputExistsError,
)
from limt_lerobot.data.keys import (
    ACTION_KEY,
    DONE_KEY,
    ENV_STATE_KEY,
    FRAME_ID_KEY,
    IMAGE_KEY,
    IMAGES_PREFIX,
    IMITATE_KEY,
    LEROBOT_NAMES,
    OBS_PREFIX,
    REWARD_KEY,
    ROBOT_OBS_KEY,
    SCENE_KEY,
    SCENE_KEYS,
    STATE_KEY,
    SUCCESS_KEY,
    TASK_ID_KEY,
    TASK_INDEX_KEY,
    TASK_KEY,
)
from limt_lerobot.data.lerobot_patch import (
    batched_image_embedding,
)
from limt_lerobot.data.libraries import (
    VIDEO_BACKEND,
    quiet_libraries,
    scratch_hf_cache,
)
from limt_lerobot.data.publishing import (
    Summary,
    atomic_dataset,
    check_output,
    default_repo_id,
    pid_alive,
    publish,
    temp_sibling,
)
from limt_lerobot.data.readers import (
    EPISODE_COLUMNS,
    ImitateFlags,
    LightMeta,
    data_files,
    episode_table,
    load_meta,
    read_columns,
    read_light_meta,
)
from limt_lerobot.data.schema import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_MB,
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    LEROBOT_DEFAULT_FEATURES,
    QUANTILES,
    STAT_NAMES,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILES_SIZE_MB,
    data_schema,
    episodes_schema,
    info_dict,
    lerobot_features,
    next_chunk_file,
    read_tasks,
    write_json,
    write_tasks,
)
from limt_lerobot.data.stats import (
    aggregate_stats,
    image_stats,
    numeric_stats,
    read_stats,
    stats_to_json,
    write_stats,
)
from limt_lerobot.data.validation import (
    validate_dataset,
)
from limt_lerobot.data.writer import (
    PNG_COMPRESS_LEVEL,
    WRITER_FORMAT,
    EpisodeWriter,
    LeRobotV3Writer,
    encode_png,
)

__all__ = [
    "ACTION_KEY", "BadInputError", "CHUNKS_SIZE", "CODEBASE_VERSION", "CONTRACT_KEYS", "DATA_FILES_SIZE_MB",
    "DATA_PATH", "DEFAULT_IMAGE_SIZE", "DONE_KEY", "DatasetToolError", "ENV_STATE_KEY", "EPISODES_PATH",
    "EPISODE_COLUMNS", "EpisodeData", "EpisodeWriter", "FORMAT_VERSION", "FPS", "FRAME_ID_KEY",
    "IMAGES_PREFIX", "IMAGE_KEY", "IMITATE_KEY", "ImitateFlags", "INFO_PATH", "KINDS", "LEROBOT_DEFAULT_FEATURES",
    "LEROBOT_NAMES", "LIMT_META", "LeRobotV3Writer", "LightMeta", "OBS_PREFIX", "OutputExistsError",
    "PNG_COMPRESS_LEVEL", "QUANTILES", "REWARD_KEY", "REWARD_RULE", "ROBOT_OBS_KEY", "SCENE_KEY",
    "SCENE_KEYS", "STATE_KEY", "STATS_PATH", "STAT_NAMES", "SUCCESS_KEY", "Summary", "TASKS_PATH",
    "TASK_ID_KEY", "TASK_INDEX_KEY", "TASK_KEY", "VIDEO_BACKEND", "VIDEO_FILES_SIZE_MB", "WRITER_FORMAT",
    "aggregate_stats", "atomic_dataset", "batched_image_embedding", "binarize_gripper", "check_output",
    "check_training_dataset", "compute_labels", "contract_features", "data_files", "data_schema",
    "default_repo_id", "encode_png",
    "episode_columns", "episode_frames", "episode_table", "episodes_schema", "has_state_rule", "image_stats",
    "info_dict", "lerobot_features", "load_meta", "next_chunk_file", "numeric_stats", "pid_alive", "publish",
    "quiet_libraries", "read_columns", "read_light_meta", "read_limt_meta", "read_stats", "read_tasks",
    "resize_image", "reward_geometry_of", "scratch_hf_cache", "stats_to_json", "task_names_of",
    "temp_sibling", "validate_dataset", "write_json", "write_limt_meta",
    "write_stats", "write_tasks",
]
