"""LIMT on LeRobot datasets this project did not write, through LeRobot's own tools.

* a generic dataset built with LeRobot's API: camera ``observation.image`` at 96x96, a 4-d state, a 3-d action,
  ``next.reward``, four free-form instructions: lerobot-train runs every stage, the relabeling switches itself
  off with a message, and the checkpoint acts at the dataset's image size;
* the feature layout of the Hub's CALVIN datasets (camera ``observation.images.top``, 15-d ``observation.state``,
  ``observation.environment_state``), frames recorded in the play table, no ``next.reward`` (the registry
  computes rewards from the states) and relabeling on;
* LIMT:nl (task ids in world model and actor-critic) on a dataset whose instructions are not the registry's
  (CALVIN-style free text) and which carries ``observation.task_id``;
* the errors for a dataset without an image or without actions.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import TINY, run
from lerobot.configs.types import FeatureType, PolicyFeature

import lerobot_policy_limt  # noqa: F401
from lerobot_policy_limt import LIMTConfig, LIMTPolicy

BIN = Path(sys.executable).parent
LIMT_TRAIN = [
    str(BIN / "lerobot-train"),
    "--policy.type=limt",
    "--policy.push_to_hub=false",
    "--batch_size=4",
    "--num_workers=0",
    "--log_freq=1",
    "--env_eval_freq=0",
    "--wandb.enable=false",
    "--save_freq=100",
    *TINY,
]
FREE_TEXT = ["stack the cups on the tray", "wipe the table clean", "open the blue box", "hand me the marker"]


def write_dataset(root: Path, features: dict, episodes: list[list[dict]], fps: int = 30) -> Path:
    """A LeRobot v3 dataset written with LeRobot's own API (``LeRobotDataset.create`` / ``add_frame``)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(f"local/{root.name}", fps=fps, features=features, root=root, use_videos=False)
    for frames in episodes:
        for frame in frames:
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


def generic_episodes(n_eps: int = 4, length: int = 10, size: int = 96, seed: int = 0) -> list[list[dict]]:
    """A square moving over a plain background; state = its position and velocity, action = its next move."""
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_eps):
        pos, frames = rng.uniform(0.2, 0.8, 2), []
        for _t in range(length):
            act = rng.uniform(-1, 1, 3).astype(np.float32)
            img = np.full((size, size, 3), 40, np.uint8)
            x, y = (pos * (size - 12)).astype(int)
            img[y : y + 12, x : x + 12] = (200, 60 + 40 * e, 30)
            vel = act[:2] * 0.03
            frames.append(
                {
                    "observation.image": img,
                    "observation.state": np.concatenate([pos, vel]).astype(np.float32),
                    "action": act,
                    "next.reward": np.array([-float(np.abs(pos - 0.5).sum())], np.float32),
                    "task": FREE_TEXT[e % 4],
                }
            )
            pos = np.clip(pos + vel, 0, 1)
        eps.append(frames)
    return eps


GENERIC_FEATURES = {
    "observation.image": {"dtype": "image", "shape": (96, 96, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "vx", "vy"]},
    "action": {"dtype": "float32", "shape": (3,), "names": ["dx", "dy", "grip"]},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
}


def act_from_checkpoint(ckpt: Path, obs: dict) -> torch.Tensor:
    """``select_action`` from a lerobot-train checkpoint through its saved processors, as lerobot-eval does."""
    from lerobot.policies.factory import make_pre_post_processors

    policy = LIMTPolicy.from_pretrained(ckpt).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    with torch.inference_mode():
        return post(policy.select_action(pre(obs)))


def test_lerobot_train_on_a_generic_lerobot_dataset(tmp_path):
    root = write_dataset(tmp_path / "generic", GENERIC_FEATURES, generic_episodes())
    out = tmp_path / "run"
    p = run(
        [
            *LIMT_TRAIN,
            "--dataset.repo_id=local/generic",
            f"--dataset.root={root}",
            "--steps=8",
            "--policy.tokenizer_steps=2",
            "--policy.world_model_steps=2",
            "--policy.filtered_steps=2",
            f"--output_dir={out}",
        ]
    )
    log = p.stdout + p.stderr
    for stage in range(4):
        assert f"stage:{stage}.000" in log, f"stage {stage} never ran:\n{log[-3000:]}"
    assert "relabeling and D_filtered are off" in log and "not in the task registry" in log
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["input_features"]["observation.image"]["shape"] == [3, 96, 96]
    assert cfg["output_features"]["action"]["shape"] == [3]
    obs = {
        "observation.image": torch.rand(1, 3, 96, 96),
        "observation.state": torch.zeros(1, 4),
        "task": [FREE_TEXT[1]],
    }
    a = act_from_checkpoint(ckpt, obs)
    assert a.shape == (1, 3) and torch.isfinite(a).all() and a.abs().max() <= 1
    # no gripper in a 3-d action space: the last value is not binarised
    assert json.loads((ckpt / "config.json").read_text())["binary_gripper"] is None


def _play_frames(play_dataset: Path, episodes: int):
    """Frames of the first ``episodes`` episodes of the session's play-table dataset (real PyBullet)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/play", root=play_dataset, episodes=list(range(episodes)), video_backend="pyav")
    eps: dict[int, list[dict]] = {}
    for i in range(len(ds)):
        it = ds[i]
        img = it["observation.images.static"]
        img = (img * 255).round().to(torch.uint8) if img.is_floating_point() else img
        eps.setdefault(int(it["episode_index"]), []).append(
            {
                "image": img.permute(1, 2, 0).numpy(),
                "robot_obs": it["observation.robot_obs"].numpy(),
                "scene": it["observation.scene_state"].numpy(),
                "action": it["action"].numpy(),
                "task_id": it["observation.task_id"].reshape(1).numpy(),
                "reward": it["next.reward"].reshape(1).numpy(),
                "task": it["task"],
            }
        )
    return [eps[k] for k in sorted(eps)]


def test_lerobot_train_on_the_hub_calvin_layout(play_dataset, tmp_path):
    """Camera observation.images.top (at 96x96 here), 15-d observation.state (CALVIN's robot_obs), 24-d
    observation.environment_state (scene_obs), relative actions, registry instructions and no next.reward."""
    from PIL import Image

    feats = {
        "observation.images.top": {
            "dtype": "image",
            "shape": (96, 96, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (15,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (24,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }
    eps = [
        [
            {
                "observation.images.top": np.asarray(Image.fromarray(f["image"]).resize((96, 96))),
                "observation.state": f["robot_obs"],
                "observation.environment_state": f["scene"],
                "action": f["action"],
                "task": f["task"],
            }
            for f in ep
        ]
        for ep in _play_frames(play_dataset, 3)
    ]
    root = write_dataset(tmp_path / "calvin_hub", feats, eps)
    out = tmp_path / "run"
    p = run(
        [
            *LIMT_TRAIN,
            "--dataset.repo_id=local/calvin_hub",
            f"--dataset.root={root}",
            "--steps=8",
            "--policy.tokenizer_steps=2",
            "--policy.world_model_steps=2",
            "--policy.filtered_steps=2",
            f"--output_dir={out}",
        ]
    )
    log = p.stdout + p.stderr
    for stage in range(4):
        assert f"stage:{stage}.000" in log, f"stage {stage} never ran:\n{log[-3000:]}"
    assert (
        "relabeling and D_filtered are off" not in log and "relabeled_frac" in log and "filtered_frac" in log
    )
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    obs = {
        "observation.images.top": torch.rand(1, 3, 96, 96),
        "observation.state": torch.zeros(1, 15),
        "task": ["open the drawer"],
    }
    a = act_from_checkpoint(ckpt, obs)
    assert a.shape == (1, 7) and set(a[:, -1].tolist()) <= {-1.0, 1.0}


def test_the_hubs_calvin_layout_trains_on_its_relative_actions(play_dataset, tmp_path):
    """The Hub's CALVIN conversions (Traly/calvin_abc_d-lerobot's layout): default ``action`` the absolute pose
    (outside [-1, 1]), the same under ``action.absolute``, the relative actions under ``action.relative``. LIMT
    refuses the absolute ones, naming the range and the fix; ``limt-dataset rename`` makes the relative ones
    ``action`` (frame for frame, in [-1, 1], images untouched) and LIMT trains on them through every stage."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from PIL import Image

    from dataset_tools import cli as dataset_cli

    vec = {"dtype": "float32", "names": None}
    feats = {
        "observation.images.top": {
            "dtype": "image",
            "shape": (96, 96, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {**vec, "shape": (15,)},
        "observation.environment_state": {**vec, "shape": (24,)},
        "action": {**vec, "shape": (7,)},
        "action.absolute": {**vec, "shape": (7,)},
        "action.relative": {**vec, "shape": (7,)},
    }
    eps = []
    for ep in _play_frames(play_dataset, 3):
        frames = []
        for f in ep:
            absolute = np.concatenate([f["robot_obs"][:6], f["action"][6:]]).astype(np.float32)
            absolute[3:6] += np.float32(np.pi)  # CALVIN's euler angles sit near pi: well outside [-1, 1]
            frames.append(
                {
                    "observation.images.top": np.asarray(Image.fromarray(f["image"]).resize((96, 96))),
                    "observation.state": f["robot_obs"],
                    "observation.environment_state": f["scene"],
                    "action": absolute,
                    "action.absolute": absolute,
                    "action.relative": f["action"],
                    "task": f["task"],
                }
            )
        eps.append(frames)
    root = write_dataset(tmp_path / "calvin_hub", feats, eps)
    train = [*LIMT_TRAIN, "--steps=8", "--policy.tokenizer_steps=2", "--policy.world_model_steps=2"]
    train += ["--policy.filtered_steps=2"]
    p = subprocess_run(
        [
            *train,
            "--dataset.repo_id=local/calvin_hub",
            f"--dataset.root={root}",
            f"--output_dir={tmp_path / 'abs'}",
        ]
    )
    assert p.returncode != 0 and "outside the [-1, 1]" in p.stderr and "limt-dataset rename" in p.stderr

    rel = tmp_path / "calvin_hub_rel"
    args = [
        "rename",
        f"--src={root}",
        f"--out={rel}",
        "--drop=[action]",
        '--rename={"action.relative": "action"}',
    ]
    assert dataset_cli.main([*args, "--progress=false"]) == 0
    src, out = LeRobotDataset("local/a", root=root), LeRobotDataset("local/b", root=rel)
    assert "action.relative" not in out.meta.features and out.meta.total_frames == src.meta.total_frames
    for i in (0, len(src) // 2, len(src) - 1):
        torch.testing.assert_close(out[i]["action"], src[i]["action.relative"])
        torch.testing.assert_close(out[i]["action.absolute"], src[i]["action.absolute"])
        torch.testing.assert_close(out[i]["observation.images.top"], src[i]["observation.images.top"])
    assert float(torch.as_tensor(out.meta.stats["action"]["max"]).max()) <= 1.0
    assert float(torch.as_tensor(out.meta.stats["action"]["min"]).min()) >= -1.0

    p = run(
        [
            *train,
            "--dataset.repo_id=local/calvin_hub_rel",
            f"--dataset.root={rel}",
            f"--output_dir={tmp_path / 'rel'}",
        ]
    )
    log = p.stdout + p.stderr
    for stage in range(4):
        assert f"stage:{stage}.000" in log, f"stage {stage} never ran:\n{log[-3000:]}"
    # a bad request is named, and nothing is written
    assert (
        dataset_cli.main(
            ["rename", f"--src={root}", f"--out={tmp_path / 'bad'}", '--rename={"actions": "action"}']
        )
        == 2
    )
    assert not (tmp_path / "bad").exists()


def subprocess_run(cmd: list[str]):
    """A command that is expected to fail: its completed process (offline)."""
    import os
    import subprocess

    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)


# CALVIN-style annotations: none of them is a registry instruction (nor one of CALVIN's own directives, which the
# registry knows for the CALVIN backend's tasks)
CALVIN_TEXT = {
    "open_drawer": "grasp the handle of the drawer and open it up",
    "close_drawer": "push the drawer shut now",
    "move_slider_left": "slide the door over to the left side",
    "move_slider_right": "slide the door over to the right side",
    "turn_on_lightbulb": "turn on the yellow lamp now",
    "turn_on_led": "press the button to turn on the green light",
}


def test_task_id_encoders_on_instructions_the_registry_does_not_know(play_dataset, tmp_path):
    """LIMT:nl (task ids in world model and actor-critic) trains on free-text instructions from the episodes'
    observation.task_id: a world-model update (relabeling on) and an actor-critic update. The checkpoint (its
    camera is observation.images.top) then runs in lerobot-eval on the play table, whose env processor names
    its camera observation.images.static, through LeRobot's --rename_map."""
    from limt_lerobot.tasks.registry import ALL_TASKS, task_of_instruction

    assert all(task_of_instruction(t) is None for t in CALVIN_TEXT.values())
    feats = {
        "observation.images.top": {
            "dtype": "image",
            "shape": (64, 64, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "observation.scene_state": {"dtype": "float32", "shape": (24,), "names": None},
        "observation.task_id": {"dtype": "int64", "shape": (1,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    }
    eps = [
        [
            {
                "observation.images.top": f["image"],
                "observation.state": f["robot_obs"][:7],
                "observation.scene_state": f["scene"],
                "observation.task_id": f["task_id"].astype(np.int64),
                "action": f["action"],
                "next.reward": f["reward"],
                "task": CALVIN_TEXT.get(ALL_TASKS[int(f["task_id"][0])], "do the other thing"),
            }
            for f in ep
        ]
        for ep in _play_frames(play_dataset, 3)
    ]
    root = write_dataset(tmp_path / "calvin_text", feats, eps)
    p = run(
        [
            *LIMT_TRAIN,
            "--dataset.repo_id=local/calvin_text",
            f"--dataset.root={root}",
            "--steps=2",
            "--policy.tokenizer_steps=0",
            "--policy.world_model_steps=1",
            "--policy.filtered_steps=0",
            "--policy.language.encoder=task_id",
            "--policy.language.actor_critic_encoder=task_id",
            f"--output_dir={tmp_path / 'run'}",
        ]
    )
    log = p.stdout + p.stderr
    # the registry tasks come from observation.task_id, so relabeling stays on
    assert "stage:1.000" in log and "stage:3.000" in log and "are off" not in log, log[-3000:]

    ckpt = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model"
    out = tmp_path / "eval"
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--env.type=limt_playtable",
            "--env.task=open_drawer",
            "--env.episode_length=4",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            '--rename_map={"observation.images.static": "observation.images.top"}',
            f"--output_dir={out}",
        ]
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1, info["overall"]


def _features(**drop):
    feats = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
    }
    out = {"action": PolicyFeature(FeatureType.ACTION, (3,))}
    for k in drop:
        feats.pop(k.replace("__", "."), None)
        out.pop(k, None)
    return feats, out


@pytest.mark.parametrize(
    "drop, named", [("observation__image", "an image"), ("action", "action (the robot action")]
)
def test_a_dataset_without_an_image_or_actions_is_named(drop, named):
    inputs, outputs = _features(**{drop: True})
    with pytest.raises(ValueError) as err:
        LIMTPolicy(
            LIMTConfig(input_features=inputs, output_features=outputs, device="cpu", push_to_hub=False)
        )
    msg = str(err.value)
    assert (
        msg.startswith("LIMT needs these features, which the dataset/env does not provide: ") and named in msg
    )
    assert "Features present: " in msg
    print(msg)


def _calvin_directive(task: str) -> str:
    """CALVIN's own training directive for ``task`` (its annotation files' wording; the registry knows those of the
    CALVIN backend's tasks, not the others': e.g. "go push the red block to the right")."""
    from limt_lerobot.tasks import calvin_language

    if task in calvin_language.CALVIN_TRAIN:
        return calvin_language.CALVIN_TRAIN[task][0]
    if task.startswith("push_"):
        _, color, _, side = task.split("_")
        return f"go push the {color} block to the {side}"
    return {"stack_block": "stack the blocks", "unstack_block": "unstack the blocks"}.get(
        task, task.replace("_", " ")
    )


def test_limt_nl_on_a_converted_calvin_split_with_calvins_strings(tmp_path):
    """The reported failure: lerobot-train with task-id encoders on a converted CALVIN-format split whose windows
    carry CALVIN's own annotation strings (some of which the registry does not hold) stopped at its first update.
    Now the task ids come from the converted episodes' observation.task_id."""
    import numpy as np

    from dataset_tools.calvin_format import ANN_FILE, write_split_meta
    from dataset_tools.convert_calvin import convert_calvin
    from dataset_tools.synthetic import make_synthetic_split
    from limt_lerobot.tasks.registry import task_of_instruction

    split = tmp_path / "training"
    info = make_synthetic_split(split, n_recordings=2, frames_per_recording=200, seed=6, compressed=False)
    windows = [(a, b, _calvin_directive(task), task) for a, b, _, task in info["windows"]]
    ann = np.load(split / ANN_FILE, allow_pickle=True).item()
    ends = np.load(split / "ep_start_end_ids.npy")
    write_split_meta(split, [tuple(map(int, e)) for e in ends], windows)
    assert np.load(split / ANN_FILE, allow_pickle=True).item()["language"]["ann"] != ann["language"]["ann"]
    assert any(task_of_instruction(w[2]) is None for w in windows)  # strings the registry does not hold
    out = tmp_path / "converted"
    convert_calvin(split, out, progress=False)
    p = run(
        [
            *LIMT_TRAIN,
            "--dataset.repo_id=local/converted",
            f"--dataset.root={out}",
            "--steps=2",
            "--policy.tokenizer_steps=0",
            "--policy.world_model_steps=1",
            "--policy.filtered_steps=0",
            "--policy.language.encoder=task_id",
            "--policy.language.actor_critic_encoder=task_id",
            f"--output_dir={tmp_path / 'run'}",
        ]
    )
    log = p.stdout + p.stderr
    assert "stage:1.000" in log and "stage:3.000" in log, log[-3000:]
    assert (tmp_path / "run" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
