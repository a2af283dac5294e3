"""Actor-critic: paper defaults, tanh-Gaussian, and learning on toy problems fed as imagined tensors."""

import math

import pytest
import torch

from limt_lerobot.models.actor_critic import (
    ActorCritic,
    ActorCriticConfig,
    BCBatch,
    ImaginedBatch,
    TanhNormal,
    alive_mask,
)

torch.set_num_threads(1)

# Two instructions as close as MiniLM's "open the drawer" / "close the drawer" (cosine ~0.9).
_g = torch.Generator().manual_seed(0)
_common = torch.nn.functional.normalize(torch.randn(384, generator=_g), dim=0)
_spec = torch.nn.functional.normalize(torch.randn(2, 384, generator=_g), dim=1)
INSTR = torch.nn.functional.normalize(math.sqrt(0.9) * _common + math.sqrt(0.1) * _spec, dim=1)
TARGETS = torch.tensor([[0.6, -0.5, 0.3, 0.2, -0.2, 0.0, 0.8], [-0.6, 0.5, -0.3, -0.2, 0.2, 0.0, -0.8]])


def small(**kw) -> ActorCriticConfig:
    base = dict(obs_tokens=2, token_dim=4, lang_proj_dim=16, hidden_layers=3, hidden_dim=64)
    base.update(kw)
    return ActorCriticConfig(**base)


def test_paper_defaults_and_shapes():
    c = ActorCriticConfig()
    assert (c.hidden_layers, c.hidden_dim, c.lam, c.gamma, c.learning_rate) == (9, 2048, 0.9, 0.65, 4e-5)
    assert (c.target_update_interval, c.proprio_repeats, c.entropy_weight) == (200, 10, 1e-4)
    assert c.return_normalization == "none" and c.bc_weight == 0.0 and c.actor_grad == "reinforce"
    assert c.input_dim == 17 * 512 + 256 + 70
    with pytest.raises(ValueError, match="reinforce"):
        ActorCriticConfig(actor_grad="dynamics")
    ac = ActorCritic(small(hidden_layers=4))
    obs, lang, pro = torch.randn(5, 2, 4), INSTR[[0, 1, 0, 1, 0]], torch.randn(5, 7)
    d = ac.dist(obs, lang, pro)
    assert d.sample().shape == (5, 7) and ac.value(obs, lang, pro).shape == (5,)
    assert torch.all(d.std >= 0.1 - 1e-6) and torch.allclose(d.std, torch.full_like(d.std, 0.5))
    with pytest.raises(ValueError, match="obs_emb"):
        ac.dist(torch.randn(5, 3, 4), lang, pro)


def test_tanh_normal_log_prob_matches_change_of_variables():
    mean, std = torch.tensor([[0.3, -1.0]]), torch.tensor([[0.5, 0.2]])
    d = TanhNormal(mean, std)
    a = torch.tensor([[0.2, -0.7]])
    u = torch.atanh(a)
    ref = torch.distributions.Normal(mean, std).log_prob(u).sum() - torch.log(1 - a**2).sum()
    torch.testing.assert_close(d.log_prob(a)[0], ref)
    torch.manual_seed(0)
    big = TanhNormal(mean.expand(20000, 2), std.expand(20000, 2))
    # Monte-Carlo entropy estimate agrees with -E[log p] of independent samples.
    est = big.entropy().mean()
    ref_ent = -big.log_prob(big.sample()).mean()
    assert abs(est.item() - ref_ent.item()) < 0.05
    assert torch.all(big.sample().abs() < 1)


def test_alive_mask_and_target_refresh():
    ends = torch.tensor([[False, True, False, True], [False, False, False, False]])
    assert alive_mask(ends).tolist() == [[1, 1, 0, 0], [1, 1, 1, 1]]
    ac = ActorCritic(small(target_update_interval=3))
    with torch.no_grad():
        ac.critic.mlp.out.bias.fill_(1.0)
    obs, lang, pro = torch.randn(2, 2, 4), INSTR, torch.zeros(2, 7)
    assert torch.allclose(ac.value(obs, lang, pro, target=True), torch.zeros(2))
    assert [ac.after_update() for _ in range(3)] == [False, False, True]
    assert torch.allclose(ac.value(obs, lang, pro, target=True), ac.value(obs, lang, pro))


@pytest.mark.parametrize("norm", ["none", "percentile", "advantage_std"])
def test_bandit_learns_instruction_dependent_actions(norm):
    """One-step bandit, reward -||a - target(instruction)||, uninformative observation tokens."""
    torch.manual_seed(0)
    ac = ActorCritic(small(return_normalization=norm))
    opt = torch.optim.Adam(ac.trainable_parameters(), lr=1e-3)

    def draw(b):
        task = torch.randint(0, 2, (b,))
        return torch.randn(b, 2, 2, 4), task, 0.1 * torch.randn(b, 2, 7)

    def evaluate():
        obs, task, pro = draw(512)
        mode = ac.act(obs[:, 0], INSTR[task], pro[:, 0])
        return (mode - TARGETS[task]).norm(dim=-1).mean().item(), mode, task

    err0, _, _ = evaluate()
    rets = []
    for _ in range(150):
        obs, task, pro = draw(256)
        lang = INSTR[task]
        with torch.no_grad():
            a = ac.dist(obs[:, 0], lang, pro[:, 0]).sample()
        r = -(a - TARGETS[task]).norm(dim=-1)
        batch = ImaginedBatch(
            obs_emb=obs,
            lang=lang,
            proprio=pro,
            actions=a[:, None],
            rewards=r[:, None],
            ends=torch.ones(256, 1, dtype=torch.bool),
        )
        loss, m = ac.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        rets.append(m["imagined_return"])
    err, mode, task = evaluate()
    sep = (mode[task == 0].mean(0) - mode[task == 1].mean(0)).norm().item()
    print(
        f"{norm}: mode error {err0:.3f} -> {err:.3f}, separation {sep:.2f} (targets 2.41 apart), "
        f"return {sum(rets[:10]) / 10:.3f} -> {sum(rets[-10:]) / 10:.3f}, std {m['actor_std']:.3f}"
    )
    assert err < 0.25 and err < 0.3 * err0
    assert sep > 1.8
    assert sum(rets[-10:]) / 10 > sum(rets[:10]) / 10 + 0.5
    for key in [
        "actor_entropy",
        "actor_std",
        "value_loss",
        "advantage_mean",
        "advantage_std",
        "imagined_return",
    ]:
        assert math.isfinite(m[key])


def test_multistep_reaching_raises_imagined_return():
    """H=4 imagined steps: x_{t+1} = x_t + 0.25 a[:3]; reward 1 - ||x_{t+1} - goal(instruction)||; the critic
    and lambda-returns (gamma 0.65, lambda 0.9) carry the signal; proprio is the only informative input."""
    torch.manual_seed(0)
    h = 4
    ac = ActorCritic(small(target_update_interval=20))
    opt = torch.optim.Adam(ac.trainable_parameters(), lr=1e-3)
    goals = torch.tensor([[0.5, 0.5, 0.0], [-0.5, -0.5, 0.0]])

    def rollout(b):
        task = torch.randint(0, 2, (b,))
        lang = INSTR[task]
        x = 0.2 * torch.randn(b, 3)
        obs = torch.randn(b, h + 1, 2, 4)
        pro = torch.zeros(b, h + 1, 7)
        pro[:, 0, :3] = x
        acts, rews = [], []
        with torch.no_grad():
            for t in range(h):
                a = ac.dist(obs[:, t], lang, pro[:, t]).sample()
                x = x + 0.25 * a[:, :3]
                pro[:, t + 1, :3] = x
                acts.append(a)
                rews.append(1 - (x - goals[task]).norm(dim=-1))
        return ImaginedBatch(
            obs_emb=obs,
            lang=lang,
            proprio=pro,
            actions=torch.stack(acts, 1),
            rewards=torch.stack(rews, 1),
            ends=torch.zeros(b, h, dtype=torch.bool),
        )

    first, last, vloss = [], [], []
    for step in range(200):
        batch = rollout(128)
        loss, m = ac.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        ac.after_update()
        (first if step < 10 else last).append(m["imagined_reward"])
        vloss.append(m["value_loss"])
    start, end = sum(first) / len(first), sum(last[-10:]) / 10
    print(
        f"reaching: mean imagined reward {start:.3f} -> {end:.3f}; value loss {vloss[0]:.3f} -> "
        f"{sum(vloss[-10:]) / 10:.3f}"
    )
    assert end > start + 0.25
    assert sum(vloss[-10:]) / 10 < 0.5 * max(vloss[:10])


def test_behaviour_cloning_imitates_expert():
    torch.manual_seed(0)
    ac = ActorCritic(small(bc_weight=1.0))
    opt = torch.optim.Adam(ac.trainable_parameters(), lr=1e-3)
    expert = TARGETS.clone()
    expert[:, -1] = torch.tensor([1.0, -1.0])  # the gripper is exactly +-1 in the data
    for _ in range(200):
        task = torch.randint(0, 2, (256,))
        bc = BCBatch(
            obs_emb=torch.randn(256, 2, 4),
            lang=INSTR[task],
            proprio=0.1 * torch.randn(256, 7),
            actions=expert[task],
        )
        loss, m = ac.compute_loss(None, bc)
        opt.zero_grad()
        loss.backward()
        opt.step()
    task = torch.randint(0, 2, (512,))
    mode = ac.act(torch.randn(512, 2, 4), INSTR[task], 0.1 * torch.randn(512, 7))
    err = (mode[:, :-1] - expert[task, :-1]).abs().max().item()
    print(f"bc: max |mode - expert| {err:.3f} (non-gripper), nll {m['bc_nll']:.2f}")
    assert err < 0.1
    assert torch.equal(torch.sign(mode[:, -1]), expert[task, -1])
    with pytest.raises(ValueError, match="bc_weight"):
        ActorCritic(small()).compute_loss(None, bc)


def test_instruction_stats_standardise():
    ac = ActorCritic(small())
    ac.set_instruction_stats(INSTR.repeat(3, 1) + 1e-3 * torch.randn(6, 384))
    z = ac._lang(INSTR)
    # After standardisation the two near-identical instructions are far apart (cosine well below 0.9).
    assert torch.nn.functional.cosine_similarity(z[0], z[1], dim=0) < 0.0
