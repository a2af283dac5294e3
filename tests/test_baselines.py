"""The baselines as LeRobot policies: each one updates and acts, round-trips a checkpoint, and learns.

MT-SAC is checked on fixed buffers where the answer is known: a task-conditioned bandit (the actor must turn
opposite ways for the two instructions, and the critic's error must fall) and constant rewards (the critic must
bootstrap to r / (1 - gamma)). LC-BC must clone task-conditioned actions; MBRL-ST must route every sample to
the model of its task only. Tiny sizes, integer task ids (no MiniLM), one torch thread.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from factories import tiny_limt_fields
from lerobot.configs.types import FeatureType, PolicyFeature

from limt_lerobot.tasks.registry import get_task, task_index

TASKS = ("open_drawer", "turn_on_led")
IMG, STATE, SCENE, TID = (
    "observation.images.static",
    "observation.state",
    "observation.scene_state",
    "observation.task_id",
)
TINY_SAC = dict(
    conv_channels=(4, 4, 4, 8),
    hidden_layers=1,
    hidden_dim=16,
    instruction_encoder="task_id",
    standardize_instructions=True,
)


# the learning tests' MT-SAC: 32-pixel frames, task ids, no augmentation (each test sets its own widths and rates)
SMALL_SAC = dict(
    size=32,
    image_size=32,
    conv_channels=(4, 4, 8),
    instruction_encoder="task_id",
    standardize_instructions=True,
    random_shift=0,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def features(size: int = 64):
    return {
        IMG: PolicyFeature(FeatureType.VISUAL, (3, size, size)),
        STATE: PolicyFeature(FeatureType.STATE, (7,)),
        SCENE: PolicyFeature(FeatureType.STATE, (24,)),
        TID: PolicyFeature(FeatureType.STATE, (1,)),
    }


def make(policy_type: str, size: int = 64, **kw):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    cls = PreTrainedConfig.get_choice_class(policy_type)
    if "task_weights" in {f.name for f in dataclasses.fields(cls)}:
        kw.setdefault("task_weights", (1.0,) * len(TASKS))
    from factories import make_config

    cfg = make_config(
        policy_type,
        input_features=features(size),
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        device="cpu",
        push_to_hub=False,
        target_tasks=TASKS,
        **kw,
    )
    torch.manual_seed(0)
    return get_policy_class(policy_type)(cfg)


def window_batch(b: int = 4, t: int = 2, size: int = 64, tasks=None, seed: int = 0) -> dict:
    """A LeRobot-shaped batch of ``t``-frame windows (t = 0: single frames), alternating the two tasks."""
    g = torch.Generator().manual_seed(seed)
    tasks = tasks or [TASKS[i % 2] for i in range(b)]
    shape = (b, max(t, 1))
    a = torch.rand(*shape, 7, generator=g) * 2 - 1
    a[..., 6] = torch.where(a[..., 6] >= 0, 1.0, -1.0)
    batch = {
        IMG: torch.rand(*shape, 3, size, size, generator=g),
        STATE: torch.randn(*shape, 7, generator=g),
        SCENE: torch.rand(*shape, 24, generator=g) * 0.1,
        "action": a,
        "next.reward": torch.randn(*shape, generator=g),
        f"{STATE}_is_pad": torch.zeros(shape, dtype=torch.bool),
        TID: torch.tensor([task_index(x) for x in tasks])[:, None].expand(shape),
        "task": [get_task(x).train_instructions[i % 3] for i, x in enumerate(tasks)],
    }
    if t == 0:
        batch = {k: (v[:, 0] if torch.is_tensor(v) else v) for k, v in batch.items()}
    return batch


def acting_obs(n: int = 2, size: int = 64, seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        IMG: torch.rand(n, 3, size, size, generator=g),
        STATE: torch.randn(n, 7, generator=g),
        "task": [get_task(TASKS[i % 2]).val_instruction for i in range(n)],
    }


def mtsac_token():
    """MT-SAC:token holding the frozen tokenizer of a tiny LIMT (the experiment's ``tokenizer_from``)."""
    from factories import make_tiny_policy

    from lerobot_policy_limt.configuration_mtsac import mtsac_token_config
    from lerobot_policy_limt.modeling_mtsac import MTSACPolicy

    limt = make_tiny_policy()
    limt.model.proprio_mean.fill_(0.3)
    cfg = mtsac_token_config(
        limt.config,
        hidden_layers=1,
        hidden_dim=16,
        instruction_encoder="task_id",
        target_tasks=TASKS,
        task_weights=(1.0, 1.0),
    )
    policy = MTSACPolicy(cfg)
    policy.copy_tokenizer_from(limt)
    return policy, limt


CASES = {
    "mtsac_raw": lambda: (make("mtsac", **TINY_SAC), 2),
    "mtsac_token": lambda: (mtsac_token()[0], 2),
    "lcbc": lambda: (make("lcbc", **TINY_SAC), 0),
    "mbrl_st": lambda: (make("mbrl_st", **tiny_limt_fields(online=True)), 3),
}


# ------------------------------------------------------------------------------------------------ contract
@pytest.mark.parametrize("case", list(CASES))
def test_each_baseline_updates_acts_and_reloads(case, tmp_path):
    from limt_lerobot.factory import load_policy, make_policy_processors
    from limt_lerobot.online.learner import make_learner

    policy, t = CASES[case]()
    learner = make_learner(policy, policy.config)
    before = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    row = learner.update(window_batch(4, t))
    assert all(isinstance(v, float) for v in row.values()) and torch.isfinite(torch.tensor(row["loss"]))
    changed = [
        k
        for k, v in policy.state_dict().items()
        if v.dtype.is_floating_point and not torch.equal(v, before[k])
    ]
    assert changed, "one update changed no weight"

    obs = acting_obs()
    policy.reset()
    assert (
        learner.act(obs).shape == (2, 7) and policy.training
    )  # the learner acts in eval mode, then restores
    policy.eval()
    policy.reset()
    a = policy.select_action(obs)
    policy.reset()
    assert a.shape == (2, 7) and torch.equal(a, policy.select_action(obs))  # the mode: deterministic
    assert set(a[:, 6].tolist()) <= {-1.0, 1.0}  # the gripper is binarised at the env boundary
    policy.reset()
    assert policy.select_action(obs, sample=True).shape == (2, 7)

    # LeRobot's checkpoint layout: config.json + model.safetensors (+ processors), loaded through the registry
    policy.save_pretrained(tmp_path)
    for proc in make_policy_processors(policy):
        proc.save_pretrained(tmp_path)
    assert {"config.json", "model.safetensors", "policy_preprocessor.json"} <= {
        p.name for p in tmp_path.iterdir()
    }
    again = load_policy(tmp_path)
    assert type(again) is type(policy) and again.config.type == policy.config.type
    again.reset()
    assert torch.allclose(again.select_action(obs), a)


def test_learner_interface_and_sampling_rules():
    from limt_lerobot.online.learner import FixedRatioSampler, Learner, make_learner

    sac, bc = make("mtsac", **TINY_SAC), make("lcbc", **TINY_SAC)
    assert isinstance(make_learner(sac, sac.config), Learner)
    assert (
        make_learner(sac, sac.config).online_ratio == 0.5 and make_learner(sac, sac.config).uses_online_data
    )
    assert not make_learner(bc, bc.config).uses_online_data  # LC-BC learns from the offline data only
    assert make_learner(bc, bc.config).online_ratio is None

    class _Buf:  # the two attributes p_online reads
        num_episodes, n_max = 0, 5000

    s = FixedRatioSampler.__new__(FixedRatioSampler)
    s.online_ratio, s.buffer = 0.5, _Buf()
    assert s.p_online == 0.0  # empty buffer: offline only
    _Buf.num_episodes = 3
    assert s.p_online == 0.5  # then the fixed share, not p_max * 3 / 5000


# ------------------------------------------------------------------------------------------------ MT-SAC learns
def _bandit(steps: int, seed: int = 0):
    """A fixed buffer of one-step transitions from one state: r = +a_0 for open_drawer, -a_0 for turn_on_led
    (the best actions are opposite). Returns the policy, the critic losses and the modes per task."""
    from limt_lerobot.online.learner import make_learner

    size = SMALL_SAC["size"]
    policy = make(
        "mtsac",
        **SMALL_SAC,
        hidden_layers=2,
        hidden_dim=64,
        relabel_probability=0.0,
        critic_lr=1e-3,
        actor_lr=1e-3,
    )
    learner = make_learner(policy, policy.config)
    g = torch.Generator().manual_seed(seed)
    n = 512
    which = torch.randint(0, 2, (n,), generator=g)
    acts = torch.rand(n, 7, generator=g) * 2 - 1
    acts[:, 6] = torch.where(acts[:, 6] >= 0, 1.0, -1.0)
    rew = acts[:, 0] * torch.tensor([1.0, -1.0])[which]
    img, st = torch.rand(1, 2, 3, size, size, generator=g), torch.randn(1, 2, 7, generator=g)
    losses = []
    for _ in range(steps):
        i = torch.randint(0, n, (32,), generator=g)
        batch = {
            IMG: img.expand(32, -1, -1, -1, -1),
            STATE: st.expand(32, -1, -1),
            "action": acts[i, None],
            "next.reward": rew[i, None],
            TID: torch.tensor([task_index(TASKS[int(w)]) for w in which[i]])[:, None],
            "task": [get_task(TASKS[int(w)]).train_instructions[0] for w in which[i]],
        }
        losses.append(learner.update(batch)["critic_loss"])
    policy.eval()
    obs = {
        IMG: img[:, 0].expand(2, -1, -1, -1),
        STATE: st[:, 0].expand(2, -1),
        "task": [get_task(t).val_instruction for t in TASKS],
    }
    return policy, losses, policy.predict_action_chunk(obs)[:, 0, 0]


def test_mtsac_learns_task_conditioned_actions():
    """Fails if the critic does not fit the reward, the actor does not follow it, or the instruction is ignored."""
    _, losses, mode = _bandit(200)
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.35 * first, f"critic loss did not fall: {first:.3f} -> {last:.3f}"
    assert mode[0] > 0.5 and mode[1] < -0.5, (
        f"actor modes {mode.tolist()}: expected > 0.5 for open_drawer, < -0.5 for LED"
    )


def test_mtsac_critic_bootstraps_to_the_discounted_return():
    """Constant reward 1, no entropy term: Q must rise to 1 / (1 - gamma) through the target critics."""
    from limt_lerobot.online.learner import make_learner

    size = SMALL_SAC["size"]
    policy = make(
        "mtsac",
        **SMALL_SAC,
        hidden_layers=1,
        hidden_dim=32,
        relabel_probability=0.0,
        critic_lr=3e-3,
        init_temperature=1e-8,
        temperature_lr=0.0,
        target_tau=0.2,
        gamma=0.65,
    )
    learner = make_learner(policy, policy.config)
    batch = window_batch(16, 2, size=size)
    batch["next.reward"] = torch.ones(16, 1)
    q = [learner.update(batch)["q_mean"] for _ in range(150)]
    want = 1 / (1 - 0.65)
    assert q[0] < 0.5 * want and abs(q[-1] - want) < 0.15 * want, (
        f"Q {q[0]:.2f} -> {q[-1]:.2f}, expected {want:.2f}"
    )


def test_mtsac_bc_term_clones_the_recorded_actions_it_may_imitate():
    """``bc_weight``: with no reward to follow, the actor's mode goes to each task's recorded action; frames
    flagged not worth imitating and relabeled samples are left out of the term."""
    from limt_lerobot.data.keys import IMITATE_KEY
    from limt_lerobot.online.learner import make_learner

    size = SMALL_SAC["size"]
    kw = dict(SMALL_SAC, hidden_layers=2, hidden_dim=64, actor_lr=1e-3)
    policy = make("mtsac", **kw, relabel_probability=0.0, bc_weight=1.0)
    learner = make_learner(policy, policy.config)
    goal = torch.tensor([0.6, -0.6])
    nll = []
    for step in range(150):
        b = window_batch(16, 2, size=size, seed=step)
        b["action"][:, :, 0] = goal[torch.tensor([i % 2 for i in range(16)])][:, None]
        b["next.reward"] = torch.zeros(16, 2)
        m = learner.update(b)
        nll.append(m["bc_nll"])
    assert m["bc_frac"] == 1.0 and sum(nll[-20:]) < sum(nll[:20]) - 20 * 1.0, (nll[:3], nll[-3:])
    policy.eval()
    mode = policy.predict_action_chunk(acting_obs(2, size=size))[:, 0, 0]
    assert torch.allclose(mode, goal, atol=0.2), f"cloned {mode.tolist()}, recorded {goal.tolist()}"

    b = window_batch(4, 2, size=size)
    b[IMITATE_KEY] = torch.tensor([[True, True], [False, False], [True, True], [False, False]])
    assert policy.forward(b)[1]["bc_frac"] == 0.5
    swapped = make("mtsac", **kw, relabel_probability=1.0, task_weights=(1.0, 0.0), bc_weight=1.0)
    m = swapped.forward(window_batch(4, 2, size=size, tasks=["turn_on_led"] * 4))[1]
    assert m["relabeled_frac"] == 1.0 and m["bc_frac"] == 0.0 and "bc_nll" not in m
    assert "bc_frac" in make("mtsac", **kw).forward(b)[1]  # off (the paper): no term, the metric reads 0


def test_mtsac_relabels_goals_with_rewards_from_the_state():
    """A swapped goal gets the registry's reward of the new task, computed from the stored states."""
    from limt_lerobot.tasks.rewards import reward_torch

    policy = make(
        "mtsac", **TINY_SAC, task_weights=(1.0, 0.0), relabel_probability=1.0
    )  # always -> open_drawer
    batch = window_batch(4, 2, tasks=["turn_on_led"] * 4)
    batch["next.reward"] = torch.full((4, 2), 123.0)
    _, m = policy.forward(batch)
    want = reward_torch(
        torch.full((4,), task_index("open_drawer")),
        batch[STATE][:, 1],
        batch[SCENE][:, 1],
        batch[SCENE][:, 0],
    )
    assert m["relabeled_frac"] == 1.0 and m["reward_mean"] == pytest.approx(float(want.mean()), abs=1e-4)


def test_mtsac_token_keeps_the_limt_tokenizer_frozen():
    from lerobot_policy_limt.configuration_mtsac import mtsac_token_config
    from lerobot_policy_limt.modeling_mtsac import MTSACPolicy
    from limt_lerobot.online.learner import make_learner

    policy, limt = mtsac_token()
    assert torch.equal(policy.proprio.mean, limt.model.proprio_mean)
    tok = {k: v.clone() for k, v in policy.tokenizer.state_dict().items()}
    assert all(torch.equal(v, limt.tokenizer.state_dict()[k]) for k, v in tok.items())
    make_learner(policy, policy.config).update(window_batch(4, 2))
    assert all(torch.equal(v, policy.tokenizer.state_dict()[k]) for k, v in tok.items())  # frozen
    assert not policy.tokenizer.training
    # the whole TokenizerConfig travels in the checkpoint's config, so a changed field is caught
    assert policy.config.tokenizer_config() == limt.config.tokenizer_config
    spec = json.loads(policy.config.tokenizer_spec)
    other_cfg = mtsac_token_config(
        limt.config,
        target_tasks=TASKS,
        task_weights=(1.0, 1.0),
        hidden_layers=1,
        hidden_dim=16,
        tokenizer_spec=json.dumps({**spec, "embed_dim": 16}),
    )
    with pytest.raises(ValueError, match="tokenizer config differs"):
        MTSACPolicy(other_cfg).copy_tokenizer_from(limt)
    with pytest.raises(ValueError, match="needs tokenizer_spec"):
        mtsac_token_config(limt.config, tokenizer_spec=None)


# ------------------------------------------------------------------------------------------------ LC-BC, MBRL-ST
def test_lcbc_clones_task_conditioned_actions():
    from limt_lerobot.online.learner import make_learner

    size = 32
    policy = make(
        "lcbc",
        size=size,
        image_size=size,
        conv_channels=(4, 4, 8),
        hidden_layers=2,
        hidden_dim=64,
        instruction_encoder="task_id",
        standardize_instructions=True,
        random_shift=0,
        lr=1e-3,
    )
    learner = make_learner(policy, policy.config)
    goal = torch.tensor([0.6, -0.6])
    for step in range(150):
        b = window_batch(16, 0, size=size, seed=step)
        b["action"][:, 0] = goal[torch.tensor([i % 2 for i in range(16)])]
        learner.update(b)
    policy.eval()
    mode = policy.predict_action_chunk(acting_obs(2, size=size))[:, 0, 0]
    assert torch.allclose(mode, goal, atol=0.2), f"cloned {mode.tolist()}, recorded {goal.tolist()}"


def test_mbrl_st_trains_only_the_model_of_each_samples_task():
    from limt_lerobot.online.learner import make_learner

    policy = make("mbrl_st", **tiny_limt_fields(online=True))
    assert [m.config.target_tasks for m in policy.members] == [(t,) for t in TASKS]
    members = [{k: v.clone() for k, v in m.state_dict().items()} for m in policy.members]
    make_learner(policy, policy.config).update(window_batch(4, 3, tasks=["turn_on_led"] * 4))
    moved = [
        any(not torch.equal(v, before[k]) for k, v in m.state_dict().items() if v.dtype.is_floating_point)
        for m, before in zip(policy.members, members)
    ]
    assert moved == [False, True], "a sample of turn_on_led must train the turn_on_led model only"

    # acting routes each observation to its task's model
    policy.eval()
    obs = acting_obs(2)
    got = policy.predict_action_chunk(obs)
    for i, m in enumerate(policy.members):
        one = {IMG: obs[IMG][i : i + 1], STATE: obs[STATE][i : i + 1], "task": obs["task"][i : i + 1]}
        assert torch.equal(got[i], m.predict_action_chunk(one)[0])
    with pytest.raises(ValueError, match="one model per target task"):
        policy.predict_action_chunk({**obs, "task": [get_task("close_drawer").val_instruction] * 2})


def test_mbrl_st_splits_limts_per_update_sample_counts():
    """Each count LIMT caps per update (tokenizer frames, world-model windows, imagination starts) is split over
    the members, so MBRL-ST's update sees as many samples and imagined rollouts as LIMT's, not N times more."""
    import math

    from limt_lerobot.online.learner import make_learner

    fields = {**tiny_limt_fields(online=True, ac_batch_size=7), "world_model.batch_size": 5}
    policy = make("mbrl_st", **fields)
    parent, n = policy.config, len(policy.members)
    for m in policy.members:
        assert m.config.tokenizer.batch_size == math.ceil(parent.tokenizer.batch_size / n)
        assert m.config.world_model.batch_size == math.ceil(5 / n)
        assert m.config.actor_critic.batch_size == math.ceil(7 / n)
    starts = []
    for m in policy.members:
        real = m.model.imagine

        def counted(tokens, *args, _real=real, **kwargs):
            starts.append(tokens.shape[0])
            return _real(tokens, *args, **kwargs)

        m.model.imagine = counted
    make_learner(policy, policy.config).update(window_batch(8, 3, tasks=list(TASKS) * 4))
    assert starts == [math.ceil(7 / n)] * n, f"imagination starts per member {starts}, LIMT's total is 7"


def _plain_and_cached(play_dataset, policy_type: str, **fields):
    """Two policies of ``policy_type`` on the play dataset's features, the same weights, ``cache_dataset`` off and
    on, and the dataset's metadata."""
    from factories import policy_on_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    plain, cached = (policy_on_dataset(policy_type, meta, cache, **fields) for cache in (False, True))
    cached.load_state_dict(plain.state_dict())
    return plain, cached, meta


def _episode_ends(root) -> list[int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ep = torch.as_tensor(LeRobotDataset("local/play", root=root).hf_dataset["episode_index"])
    return ep.diff().nonzero().flatten().tolist()


def test_mbrl_st_cached_dataset_gives_lerobots_loss(play_dataset):
    """MBRL-ST's ``cache_dataset``: its preprocessor windows the batch from one in-memory dataset before the policy
    routes it to the members, and each member caches its own tokens; the loss is the one of LeRobot's windowed
    batches in every stage."""
    import random

    from factories import TINY_LIMT, lerobot_batch

    plain, cached, meta = _plain_and_cached(
        play_dataset,
        "mbrl_st",
        **{**TINY_LIMT, "tokenizer_steps": 1, "world_model_steps": 1, "filtered_steps": 1},
    )
    assert cached.config.observation_delta_indices is None and plain.config.observation_delta_indices
    assert not any(m.config.cache_dataset for m in cached.members)
    ends = _episode_ends(play_dataset)
    indices = [0, 5, ends[0], ends[1] - 1, 40, 77, 120, 200]  # windows past an episode's end among them
    batches = [lerobot_batch(p, meta, indices) for p in (plain, cached)]
    assert bool(batches[0]["observation.state_is_pad"].any())
    for step, stage in enumerate(("tokenizer", "world_model", "filtered", "actor_critic", "online")):
        losses = []
        for p, batch in ((plain, batches[0]), (cached, batches[1]), (cached, batches[1])):
            p.train_step.fill_(min(step, 3))
            for m in p.members:
                m.train_step.fill_(min(step, 3))
            p.config.online = stage == "online"
            p.train()
            torch.manual_seed(step)
            random.seed(step)
            loss, _ = p.forward(batch)
            losses.append(loss.item())
        assert losses[0] == pytest.approx(losses[1], rel=1e-5, abs=1e-6), (stage, losses)
        assert losses[1] == pytest.approx(losses[2], rel=1e-5, abs=1e-6), (stage, losses)  # read back tokens
    assert any(m.token_cache.tokens is not None for m in cached.members)


@pytest.mark.parametrize("action_norm", ["IDENTITY", "MIN_MAX"])
def test_mtsac_cached_dataset_gives_lerobots_loss(play_dataset, action_norm):
    """MT-SAC's ``cache_dataset`` (the (s_t, s_t+1) pair read from memory by the preprocessor) gives the loss of
    LeRobot's own 2-frame batches, on the same samples and random draws, BC term and relabeling included; the
    preprocessor's normalisation applies to the windows from memory as to LeRobot's (MIN_MAX actions)."""
    import random

    from factories import lerobot_batch

    norm = {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ENV": "IDENTITY", "ACTION": action_norm}
    plain, cached, meta = _plain_and_cached(
        play_dataset, "mtsac", bc_weight=1.0, normalization_mapping=norm, **TINY_SAC
    )
    assert cached.config.observation_delta_indices is None and plain.config.observation_delta_indices == [
        0,
        1,
    ]
    ends = _episode_ends(play_dataset)
    indices = [0, 5, ends[0], ends[1], 40, 77]  # the last frame of an episode: s_t+1 is padding
    batches = [lerobot_batch(p, meta, indices) for p in (plain, cached)]
    assert bool(batches[0]["observation.state_is_pad"].any())
    assert torch.allclose(batches[0]["action"], batches[1]["action"], atol=1e-6)
    raw = lerobot_batch(_plain_and_cached(play_dataset, "mtsac", **TINY_SAC)[0], meta, indices)["action"]
    assert torch.equal(batches[1]["action"], raw) == (action_norm == "IDENTITY")  # normalised from memory too
    losses = []
    for p, batch in zip((plain, cached), batches):
        p.train()
        torch.manual_seed(3)
        random.seed(3)
        loss, metrics = p.forward(batch)
        losses.append((loss.item(), metrics["bc_frac"], metrics["relabeled_frac"]))
    assert losses[0] == pytest.approx(losses[1], rel=1e-5, abs=1e-6), losses
