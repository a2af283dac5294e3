"""LeRobot's own policy checks (tests/policies/test_policies.py of lerobot v0.6.1), for this project's policies.

LeRobot's wheel ships no tests, so the cases that apply to a third-party policy are restated here:

* class lookup: ``get_policy_class(name)`` / ``make_policy_config(name)`` give the plugin's classes, the policy's
  ``name`` is its type, and the config class satisfies the ``config`` annotation of the policy's ``__init__``;
* defaults: a default config with LeRobot's test features (one 84x84 camera ``observation.images.laptop``, a 6-d
  ``observation.state``, a 6-d ``action``) builds the policy;
* save / load: ``save_pretrained`` then ``from_pretrained(path, config=cfg)`` gives identical parameters;
* a forward (training loss) on a batch of those features, which must not change the batch, and a ``select_action``
  on an observation of them, which must not change the observation.

The features come from LeRobot's ``dataset_to_policy_features`` on a dataset-style feature dict, as LeRobot's
fixture builds them. Forward / acting use tiny sizes (CPU seconds); class lookup, defaults and save / load use the
defaults, as LeRobot's tests do.
"""

import copy
import inspect

import pytest
import torch
from lerobot.configs.types import FeatureType
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features

import lerobot_policy_limt  # noqa: F401  (registers limt and the baselines)
from limt_lerobot.tasks.registry import get_task

POLICIES = ["limt", "mtsac", "mbrl_st", "lcbc"]
CAMERA = "observation.images.laptop"
MOTORS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
# LeRobot's test dataset features (its ``dummy_dataset_metadata`` fixture): one square camera, 6-d state and action
DATASET_FEATURES = {
    CAMERA: {"dtype": "video", "shape": (84, 84, 3), "names": ["height", "width", "channels"], "info": None},
    "action": {"dtype": "float32", "shape": (6,), "names": MOTORS},
    "observation.state": {"dtype": "float32", "shape": (6,), "names": MOTORS},
}
TINY = {
    "limt": dict(
        vocab_size=16,
        tokenizer_embed_dim=8,
        tokenizer_channels=4,
        tokenizer_res_blocks=1,
        tokenizer_attn_resolutions=(),
        tokenizer_batch_size=4,
        perceptual_weight=0.0,
        wm_embed_dim=16,
        wm_layers=1,
        wm_heads=2,
        ac_hidden_layers=1,
        ac_width=16,
        horizon=2,
        tokenizer_steps=1,
        world_model_steps=1,
        filtered_steps=1,
    ),
    "mtsac": dict(conv_channels=(4, 4, 4, 8), hidden_layers=1, hidden_dim=16),
    "lcbc": dict(conv_channels=(4, 4, 4, 8), hidden_layers=1, hidden_dim=16),
}
TINY["mbrl_st"] = dict(TINY["limt"], target_tasks=("open_drawer", "turn_on_led"), task_weights=(1.0, 1.0))


def configured(name: str, **kw):
    """``make_policy_config(name)`` with the features LeRobot's tests give it."""
    from factories import make_config

    cfg = make_config(name, device="cpu", push_to_hub=False, **kw)
    features = dataset_to_policy_features(DATASET_FEATURES)
    cfg.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    cfg.input_features = {k: ft for k, ft in features.items() if k not in cfg.output_features}
    return cfg


@pytest.fixture(autouse=True, scope="module")
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("name", POLICIES)
def test_get_policy_and_config_classes(name):
    policy_cls = get_policy_class(name)
    cfg = make_policy_config(name)
    assert policy_cls.name == name and cfg.type == name
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert inspect.isclass(annotation) and issubclass(cfg.__class__, annotation)


@pytest.mark.parametrize("name", POLICIES)
def test_policy_defaults_and_save_load(name, tmp_path):
    """The defaults build on LeRobot's features, and a saved policy loads back with the same parameters."""
    policy_cls = get_policy_class(name)
    # MBRL-ST's default is six paper-sized LIMTs (~1e9 parameters): two target tasks keep it in CPU seconds
    cfg = configured(
        name,
        **(
            {"target_tasks": ("open_drawer", "turn_on_led"), "task_weights": (1.0, 1.0)}
            if name == "mbrl_st"
            else {}
        ),
    )
    torch.manual_seed(0)
    policy = policy_cls(cfg)
    policy.save_pretrained(tmp_path / name)
    loaded = policy_cls.from_pretrained(tmp_path / name, config=cfg)
    torch.testing.assert_close(list(policy.parameters()), list(loaded.parameters()), rtol=0, atol=0)
    assert loaded.config.input_features == cfg.input_features


def lerobot_batch(cfg, b: int = 2, seed: int = 0) -> dict:
    """A training batch shaped as lerobot-train gives it for these features (windows of the config's delta
    indices, ``*_is_pad`` masks, the task strings and LeRobot's task_index), with free-form instructions."""
    g = torch.Generator().manual_seed(seed)

    def steps(indices):
        return None if indices is None else len(indices)

    t_obs, t_act, t_rew = (
        steps(cfg.observation_delta_indices),
        steps(cfg.action_delta_indices),
        steps(cfg.reward_delta_indices),
    )

    def shaped(t, *shape):
        return (b,) if t is None else (b, t)

    batch = {
        CAMERA: torch.rand(*shaped(t_obs), 3, 84, 84, generator=g),
        "observation.state": torch.randn(*shaped(t_obs), 6, generator=g),
        "action": torch.rand(*shaped(t_act), 6, generator=g) * 2 - 1,
        "next.reward": torch.randn(*shaped(t_rew), generator=g),
        "task": ["fold the towel", "wave at the camera"][:b],
        "task_index": torch.arange(b),
        "index": torch.arange(b),
        "episode_index": torch.arange(b),
    }
    for key, t in (("observation.state", t_obs), (CAMERA, t_obs), ("action", t_act), ("next.reward", t_rew)):
        if t is not None:
            batch[f"{key}_is_pad"] = torch.zeros(b, t, dtype=torch.bool)
    return batch


@pytest.mark.parametrize("name", POLICIES)
def test_forward_and_select_action_on_lerobot_features(name):
    """One training update and one action on LeRobot's features, through the policy's own preprocessor (which
    resizes the 84x84 camera); neither changes its input."""
    cfg = configured(name, **TINY[name])
    torch.manual_seed(0)
    policy = get_policy_class(name)(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(lerobot_batch(cfg))
    assert batch[CAMERA].shape[-2:] == (cfg.image_size, cfg.image_size)
    before = copy.deepcopy(batch)
    policy.train()
    loss, out = policy.forward(batch)
    assert loss.dim() == 0 and torch.isfinite(loss) and isinstance(out, dict)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
    assert set(batch) == set(before)
    assert all(
        torch.equal(batch[k], before[k]) if torch.is_tensor(batch[k]) else batch[k] == before[k]
        for k in batch
    )

    policy.eval()
    policy.reset()
    # an env observation: one frame, the instruction (a registry one: MBRL-ST routes by its task)
    obs = {
        CAMERA: torch.rand(1, 3, 84, 84),
        "observation.state": torch.randn(1, 6),
        "task": [get_task("open_drawer").train_instructions[0]],
    }
    obs_in = pre(obs)
    seen = copy.deepcopy(obs_in)
    with torch.inference_mode():
        action = post(policy.select_action(obs_in))
    assert action.shape == (1, 6) and torch.isfinite(action).all()
    assert set(obs_in) == set(seen) and all(
        torch.equal(obs_in[k], seen[k]) if torch.is_tensor(obs_in[k]) else obs_in[k] == seen[k]
        for k in obs_in
    )


def test_the_admitted_lerobot_publishes_through_the_hook_the_policies_override():
    """pyproject admits only the LeRobot release tested here, whose trainer publishes a trained policy with
    ``policy.push_model_to_hub(cfg, ...)``: the hook LIMT overrides (its model card and its Hub errors). A
    release that publishes some other way (LeRobot's main: ``publish_trained_model``) fails this test before it
    silently skips the override."""
    import importlib.metadata as md
    import inspect
    import re
    from pathlib import Path

    import lerobot.scripts.lerobot_train as trainer

    from lerobot_policy_limt import LIMTPolicy

    req = next(
        line
        for line in (Path(__file__).parents[1] / "pyproject.toml").read_text().splitlines()
        if '"lerobot[' in line
    )
    lo, hi = re.search(r">=([\d.]+),<([\d.]+)", req).groups()
    assert tuple(map(int, md.version("lerobot").split(".")[:3])) >= tuple(map(int, lo.split(".")))
    assert (lo, hi) == ("0.6.1", "0.6.2"), req
    src = inspect.getsource(trainer.train)
    assert ".push_model_to_hub(cfg" in src and "publish_trained_model" not in src
    assert "push_model_to_hub" in vars(LIMTPolicy) and "generate_model_card" in vars(LIMTPolicy)
    assert "gradient_accumulation" not in inspect.getsource(
        trainer
    )  # the stage counter counts optimizer steps
