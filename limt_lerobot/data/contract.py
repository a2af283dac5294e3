"""The data contract: what every dataset the project writes holds (the dataset tools and the online buffer),
its ``meta/limt.json``, and what a policy checks of a dataset a user brings (``check_training_dataset``).

Every key is per frame (DESIGN.md, "Data contract"; the names are defined in ``limt_lerobot.data.keys``):

=========================  ===============  ============================================================
key                        dtype, shape     meaning
=========================  ===============  ============================================================
observation.images.static  image (H, W, 3)  static camera, 64x64 by default (``video`` with --video)
observation.state          float32 (7,)     robot_obs[:7]: TCP position, TCP euler, gripper width
observation.robot_obs      float32 (15,)    CALVIN's robot_obs
observation.scene_state    float32 (24,)    CALVIN's scene_obs (blocks in scene D order red, blue, pink)
observation.task_id        int64 (1,)       ``tasks.task_index(name)`` of the frame's canonical task
action                     float32 (7,)     relative Cartesian action, gripper -1 or +1 (``gripper_command``)
next.reward                float32 (1,)     the paper's reward of the frame's task (see below)
next.done                  bool (1,)        True on the episode's last frame
next.success               bool (1,)        the task's success rule holds after the step (see below)
task                       string           the instruction (LeRobot's task)
=========================  ===============  ============================================================

Rewards and success are functions of the stored states only, so that relabeling and training recompute
exactly the stored values: ``next.reward[t] = R(task, state[t+1], scene[t+1], scene[t])`` and
``next.success[t] = rule(scene[start], scene[t+1])`` with ``start`` the episode's first frame (for play
sequences: the frame the current sub-task began). On the last frame of an episode there is no stored
``t+1``; the frame itself stands in (no progress term). Annotated episodes (a window that, by its
annotation, ends with the task completed) have ``next.success`` True on the last frame; tasks without a
state rule (CALVIN's contact-based ones) are True only there (``limt_lerobot.data.episodes``).

``observation.task_id`` is int64: LeRobot 0.6.1's writer, statistics and loader handle it (stats come
out as float64 arrays, the loader returns an int64 tensor of shape ``()``, as for every ``(1,)``
feature). It is named ``observation.*`` so that lerobot-train's preprocessor keeps it; a policy must
not normalise it (it is an index).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from limt_lerobot.tasks import scene as S
from limt_lerobot.data.errors import BadInputError
from limt_lerobot.data.keys import (
    ACTION_KEY,
    DONE_KEY,
    IMAGE_KEY,
    IMITATE_KEY,
    REWARD_KEY,
    ROBOT_OBS_KEY,
    SCENE_KEY,
    STATE_KEY,
    SUCCESS_KEY,
    TASK_ID_KEY,
)
from limt_lerobot.tasks.geometry import get_geometry
from limt_lerobot.io import json_default
from limt_lerobot.tasks.registry import ALL_TASKS

FPS = S.CONTROL_HZ  # 30
LIMT_META = "meta/limt.json"
FORMAT_VERSION = 1
KINDS = ("annotated", "play", "filtered", "relabeled")
DEFAULT_IMAGE_SIZE = 64
REWARD_RULE = "next.reward[t] = R(task, state[t+1], scene[t+1], scene[t]); the last frame uses itself as t+1"


def contract_features(image_hw: tuple[int, int], video: bool = False, imitate: bool = False) -> dict[str, dict]:
    """LeRobot ``features`` of the data contract for images of ``image_hw`` = (H, W); ``imitate`` adds the
    optional per-frame ``limt.imitate`` flag (False: a random action, not to be imitated)."""
    h, w = (int(image_hw[0]), int(image_hw[1]))
    optional = {IMITATE_KEY: {"dtype": "bool", "shape": (1,), "names": None}} if imitate else {}
    return {
        IMAGE_KEY: {"dtype": "video" if video else "image", "shape": (h, w, 3),
                    "names": ["height", "width", "channels"]},
        STATE_KEY: {"dtype": "float32", "shape": (7,), "names": [
            "tcp_x", "tcp_y", "tcp_z", "tcp_roll", "tcp_pitch", "tcp_yaw", "gripper_width"]},
        ROBOT_OBS_KEY: {"dtype": "float32", "shape": (S.ROBOT_OBS_DIM,), "names": None},
        SCENE_KEY: {"dtype": "float32", "shape": (S.SCENE_OBS_DIM,), "names": None},
        TASK_ID_KEY: {"dtype": "int64", "shape": (1,), "names": None},
        ACTION_KEY: {"dtype": "float32", "shape": (7,),
                     "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]},
        REWARD_KEY: {"dtype": "float32", "shape": (1,), "names": None},
        DONE_KEY: {"dtype": "bool", "shape": (1,), "names": None},
        SUCCESS_KEY: {"dtype": "bool", "shape": (1,), "names": None},
        **optional,
    }


CONTRACT_KEYS = tuple(contract_features((1, 1)))


# ------------------------------------------------------------------------------------------------ limt.json
def write_limt_meta(root: Path, kind: str, source: dict, image_hw: tuple[int, int],
                    reward_geometry: str | None = None, **extra) -> dict:
    """Write ``meta/limt.json`` (the project's own metadata, beside LeRobot's ``meta/info.json``);
    ``reward_geometry`` names the environment whose positions ``next.reward`` was computed with."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "source": source,
        "task_names": list(ALL_TASKS),
        "task_id_key": TASK_ID_KEY,
        "image_key": IMAGE_KEY,
        "image_size": [int(image_hw[0]), int(image_hw[1])],
        "fps": FPS,
        "reward": REWARD_RULE,
        "reward_geometry": get_geometry(reward_geometry).name,
        **extra,
    }
    path = Path(root) / LIMT_META
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(meta, indent=2, default=json_default) + "\n")
    return meta


def read_limt_meta(root: Path) -> dict | None:
    path = Path(root) / LIMT_META
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def reward_geometry_of(meta: dict | None) -> str:
    """The geometry a dataset's rewards were computed with (datasets written before it was recorded: the
    play table's)."""
    return get_geometry((meta or {}).get("reward_geometry")).name


def task_names_of(root: Path) -> tuple[str, ...]:
    """The task-name table a dataset's ``observation.task_id`` indexes (its limt.json, else ALL_TASKS)."""
    meta = read_limt_meta(root)
    return tuple(meta["task_names"]) if meta and "task_names" in meta else ALL_TASKS


# ------------------------------------------------------------------------------------------- a user's dataset
def check_training_dataset(dataset_meta, policy_config, who: str) -> None:
    """What a policy checks of its training dataset's ``meta/limt.json`` (``dataset_meta``: LeRobot's
    metadata, with ``root``; datasets without limt.json pass): a dataset converted from CALVIN's *validation*
    split is refused unless ``policy_config.allow_validation_data`` (its episodes are the paper's evaluation
    data), and the rewards computed inside the policy take the geometry the dataset's rewards were computed
    with. Any dataset: actions outside [-1, 1] need the ``ACTION: MIN_MAX`` normalisation (the policies act in
    [-1, 1]); a BadInputError names the range and the key otherwise (e.g. the Hub's CALVIN conversions, whose
    default ``action`` is the absolute pose: ``limt-dataset rename`` makes their relative actions ``action``)."""
    check_action_range(dataset_meta, policy_config, who)
    root = getattr(dataset_meta, "root", None)
    meta = read_limt_meta(Path(root)) if root is not None else None
    if not meta:
        return
    source = meta.get("source") or {}
    split = source.get("calvin_split") or (source.get("source") or {}).get("calvin_split")
    if split == "validation" and not getattr(policy_config, "allow_validation_data", False):
        where = source.get("path") or "see meta/limt.json"
        raise BadInputError(f"{root}: converted from CALVIN's validation split ({where}); {who} refuses to "
                            "train on evaluation data. Pass --policy.allow_validation_data=true if that is "
                            "what you want.")
    geometry = meta.get("reward_geometry")
    if geometry and hasattr(policy_config, "reward_geometry") and policy_config.reward_geometry != geometry:
        logging.getLogger(__name__).info("%s: the dataset's rewards use the %s geometry; the policy's do too "
                                         "(reward_geometry %s -> %s)", who, geometry,
                                         policy_config.reward_geometry, geometry)
        policy_config.reward_geometry = get_geometry(geometry).name


def check_action_range(dataset_meta, policy_config, who: str) -> None:
    """A BadInputError when the dataset's ``action`` leaves [-1, 1] (by its statistics) and the policy does not
    normalise actions (``normalization_mapping["ACTION"]`` IDENTITY)."""
    stats = (getattr(dataset_meta, "stats", None) or {}).get("action") or {}
    if "min" not in stats or "max" not in stats:
        return
    lo, hi = np.asarray(stats["min"], np.float64), np.asarray(stats["max"], np.float64)
    mapping = getattr(policy_config, "normalization_mapping", None) or {}
    mode = getattr(mapping.get("ACTION"), "value", mapping.get("ACTION"))
    if mode not in (None, "IDENTITY") or (lo.min() >= -1.0 - 1e-6 and hi.max() <= 1.0 + 1e-6):
        return
    root = getattr(dataset_meta, "root", "the dataset")
    raise BadInputError(
        f"{root}: its action ranges over [{lo.min():.3g}, {hi.max():.3g}] (per dimension min {np.round(lo, 3).tolist()}, "
        f"max {np.round(hi, 3).tolist()}), outside the [-1, 1] that {who} acts in. If these are absolute poses, "
        "train on the relative actions (limt-dataset rename --rename='{\"action.relative\": \"action\"}' "
        "--drop='[action]'); otherwise normalise them: --policy.normalization_mapping='{\"VISUAL\": "
        "\"IDENTITY\", \"STATE\": \"IDENTITY\", \"ENV\": \"IDENTITY\", \"ACTION\": \"MIN_MAX\"}'"
    )
