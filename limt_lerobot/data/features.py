"""What the policies read from a LeRobot dataset's (or env's) features, and where each sample's task comes from.

LeRobot fills ``config.input_features`` / ``output_features`` from the dataset; LIMT and the baselines read
their inputs from there, as LeRobot's own policies do:

* one camera: ``image_key`` when the config names one, else the first visual feature (any size: images are
  resized to the tokenizer's resolution by the preprocessor, ``limt_lerobot.data.processing``);
* ``observation.state`` of any size: the proprio token input (LeRobot's ``robot_state_feature``);
* ``action`` of any size.

What LIMT needs beyond that is optional and named here:

* a scene state in CALVIN's 24-d ``scene_obs`` layout (``observation.scene_state``, the project's datasets,
  or ``observation.environment_state``, LeRobot's name, as in the Hub's CALVIN datasets) for relabeling;
* the registry's rewards and success rules read the first 7 state values as TCP position, TCP euler and
  gripper width (CALVIN's ``robot_obs[:7]``: the project's 7-d state and CALVIN's 15-d one both begin so);
* task identity (``batch_tasks``): ``observation.task_id`` (the registry index the project's datasets store),
  else the registry task of each instruction, else LeRobot's own ``task_index`` (a dataset-local id: enough
  for the task-id encoders, not for relabeling, which needs the registry's tasks).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from limt_lerobot.tasks import scene as S
from limt_lerobot.data.keys import REWARD_KEY, SCENE_KEYS, STATE_KEY, TASK_ID_KEY, TASK_INDEX_KEY
from limt_lerobot.tasks.registry import ALL_TASKS, task_index, task_of_instruction

REGISTRY_STATE_DIM = S.PROPRIO_DIM  # 7: what the registry's rewards read from the state
SCENE_DIM = S.SCENE_OBS_DIM  # 24


def _type_name(ft) -> str:
    return getattr(ft.type, "value", str(ft.type))


def visual_keys(input_features: dict) -> list[str]:
    return [k for k, ft in (input_features or {}).items() if _type_name(ft) == "VISUAL"]


def describe_features(input_features: dict, output_features: dict | None = None) -> str:
    feats = {**(input_features or {}), **(output_features or {})}
    return ", ".join(f"{k} {_type_name(ft)}{tuple(ft.shape)}" for k, ft in sorted(feats.items())) or "none"


@dataclass(frozen=True)
class InputSpec:
    """The features a policy reads, resolved from its config: camera key, state and action sizes, and the
    scene-state key (None: no 24-d scene state, so no relabeling)."""

    image_key: str
    image_shape: tuple[int, ...]  # (C, H, W) as the dataset stores it
    state_dim: int
    action_dim: int
    scene_key: str | None

    @property
    def registry_state(self) -> bool:
        """Whether the state carries the 7 values the registry's rewards read."""
        return self.state_dim >= REGISTRY_STATE_DIM


def resolve_inputs(
    config, policy: str, image_key: str | None = None, scene_key: str | None = None
) -> InputSpec:
    """The ``InputSpec`` of a config's features; a ValueError names what is missing and what is there."""
    inputs = dict(config.input_features or {})
    outputs = dict(config.output_features or {})
    cams = visual_keys(inputs)
    missing = []
    if not cams:
        missing.append("an image (a visual feature such as observation.image or observation.images.<camera>)")
    elif image_key is not None and image_key not in cams:
        missing.append(f"the camera image_key={image_key!r} (visual features: {', '.join(cams)})")
    if STATE_KEY not in inputs:
        missing.append(f"{STATE_KEY} (the robot state, any size)")
    action = outputs.get("action")
    if action is None:
        missing.append("action (the robot action, any size)")
    if missing:
        raise ValueError(
            f"{policy} needs these features, which the dataset/env does not provide: {'; '.join(missing)}. "
            f"Features present: {describe_features(inputs, outputs)}. (A camera under another name is "
            "picked with --policy.image_key, or renamed with --rename_map.)"
        )
    key = image_key or cams[0]
    shape = tuple(inputs[key].shape)
    if len(shape) != 3 or shape[0] != 3:
        raise ValueError(f"{policy}: the camera {key} must be an RGB image (3, H, W), got shape {shape}")
    state_shape, action_shape = tuple(inputs[STATE_KEY].shape), tuple(action.shape)
    if len(state_shape) != 1 or len(action_shape) != 1:
        raise ValueError(
            f"{policy}: {STATE_KEY} and action must be vectors, got shapes {state_shape} and {action_shape}"
        )
    if scene_key is not None:
        if scene_key not in inputs:
            raise ValueError(
                f"{policy}: scene_state_key={scene_key!r} is not an input feature; features present: "
                f"{describe_features(inputs)}"
            )
        scene = scene_key if tuple(inputs[scene_key].shape) == (SCENE_DIM,) else None
    else:
        scene = next((k for k in SCENE_KEYS if k in inputs and tuple(inputs[k].shape) == (SCENE_DIM,)), None)
    return InputSpec(key, shape, int(state_shape[0]), int(action_shape[0]), scene)


# ------------------------------------------------------------------------------------------------ task identity
@dataclass
class BatchTasks:
    """(B,) task ids of a batch; ``registry``: they are registry indices (``ALL_TASKS``), else dataset-local
    ``task_index`` values; ``source`` names the key they came from."""

    ids: Tensor
    registry: bool
    source: str


def batch_tasks(batch: dict, device=None) -> BatchTasks:
    """Each sample's task: ``observation.task_id``, else the registry task of its instruction (all of the batch's
    instructions known), else LeRobot's ``task_index``. A KeyError names what the batch lacks."""
    if TASK_ID_KEY in batch:
        t = batch[TASK_ID_KEY]
        ids = t.reshape(t.shape[0], -1)[:, 0].long()
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= len(ALL_TASKS)):
            raise ValueError(
                f"{TASK_ID_KEY} holds {ids.tolist()}, outside the task registry's ids [0, {len(ALL_TASKS)}) "
                "(the data contract: the registry index of the frame's task)"
            )
        return BatchTasks(ids, True, TASK_ID_KEY)
    texts = batch.get("task")
    if isinstance(texts, str):
        texts = [texts]
    names = [task_of_instruction(t) for t in texts] if texts is not None else []
    if texts is not None and names and all(n is not None for n in names):
        return BatchTasks(
            torch.tensor([task_index(n) for n in names], device=device), True, "task (registry)"
        )
    if TASK_INDEX_KEY in batch:
        t = batch[TASK_INDEX_KEY]
        t = torch.as_tensor(t)
        return BatchTasks(
            t.reshape(t.shape[0], -1)[:, 0].long().to(device or t.device), False, TASK_INDEX_KEY
        )
    unknown = [t for t, n in zip(texts or [], names) if n is None][:3]
    raise KeyError(
        f"the batch names no task the policy can identify: no {TASK_ID_KEY}, no {TASK_INDEX_KEY}, and "
        f"instructions not in the task registry (e.g. {unknown}); train from a LeRobot dataset (its "
        f"task_index) or one written by limt-dataset (its {TASK_ID_KEY})"
    )


def relabel_unavailable(spec: InputSpec, dataset_features: dict, tasks, policy: str) -> str | None:
    """Why the registry cannot relabel a dataset (None: it can), from its LeRobot features and task strings.
    Raises a ValueError when the dataset has no ``next.reward`` and the registry cannot compute rewards either."""
    tasks = [str(t) for t in tasks]
    unknown = [t for t in tasks if task_of_instruction(t) is None]
    reasons = []
    if TASK_ID_KEY not in dataset_features and (unknown or not tasks):
        reasons.append(
            f"its tasks are not in the task registry (no {TASK_ID_KEY}; instructions such as {unknown[:2]})"
        )
    if spec.scene_key is None:
        reasons.append(f"it has no 24-d scene state ({' or '.join(SCENE_KEYS)})")
    if not spec.registry_state:
        reasons.append(
            f"its {STATE_KEY} has {spec.state_dim} values, not CALVIN's 7 TCP/gripper values first"
        )
    reason = "; ".join(reasons) or None
    if REWARD_KEY not in dataset_features and reason:
        raise ValueError(
            f"{policy} needs rewards: the dataset has no {REWARD_KEY} feature, and the task registry cannot "
            f"compute them because {reason}. Add a {REWARD_KEY} feature (float32, shape (1,)) to the dataset."
        )
    return reason
