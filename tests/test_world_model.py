"""World model: paper defaults, cached/teacher-forced consistency, learning on a synthetic token world."""

import math

import pytest
import torch

from limt_lerobot.models.world_model import WorldModel, WorldModelConfig, make_optimizer

torch.set_num_threads(1)

# Synthetic token world: a row of W static background tokens (random per sequence), a row of W "cursor" tokens
# (1 at the cursor, 2 elsewhere) and one proprio token = cursor position. Action dim 0 moves the cursor
# (> 1/3: right, < -1/3: left, clamped); the other dims are noise. The instruction names a goal cell; the
# reward is dense distance plus a bonus at the goal; the episode "ends" at the goal.
W, N, T = 4, 16, 5


def instruction_table(dim: int = 384, cos: float = 0.9, seed: int = 0) -> torch.Tensor:
    """W unit vectors with pairwise cosine ~cos (like MiniLM's open/close drawer: 0.905)."""
    g = torch.Generator().manual_seed(seed)
    common = torch.nn.functional.normalize(torch.randn(dim, generator=g), dim=0)
    spec = torch.nn.functional.normalize(torch.randn(W, dim, generator=g), dim=1)
    return torch.nn.functional.normalize(math.sqrt(cos) * common + math.sqrt(1 - cos) * spec, dim=1)


def synthetic_batch(b: int, g: torch.Generator, table: torch.Tensor):
    bg = torch.randint(3, N, (b, W), generator=g)
    c = torch.randint(0, W, (b,), generator=g)
    goal = torch.randint(0, W, (b,), generator=g)
    acts = torch.rand(b, T, 7, generator=g) * 2 - 1
    toks, rew, ends, pnext = [], [], [], []
    for t in range(T):
        row = torch.full((b, W), 2)
        row[torch.arange(b), c] = 1
        toks.append(torch.cat([bg, row, c[:, None]], 1))
        a0 = acts[:, t, 0]
        c = (c + (a0 > 1 / 3).long() - (a0 < -1 / 3).long()).clamp(0, W - 1)
        rew.append(1 - (c - goal).abs().float() / (W - 1) + (c == goal).float())
        ends.append(c == goal)
        p = torch.zeros(b, 7)
        p[:, 0] = c.float() / (W - 1) * 2 - 1
        pnext.append(p)
    return (
        torch.stack(toks, 1),
        acts,
        table[goal],
        torch.stack(rew, 1),
        torch.stack(ends, 1),
        torch.stack(pnext, 1),
    )


def wm_loss(wm, batch):
    tok, acts, lang, rew, ends, pnext = batch
    return wm.compute_loss(tok, acts, lang, rew, ends, proprio_next=pnext)


def tiny_config(**kw) -> WorldModelConfig:
    base = dict(
        vocab_size=N,
        proprio_vocab_size=W,
        image_tokens=2 * W,
        horizon=T - 1,
        embed_dim=64,
        num_layers=2,
        num_heads=4,
        embed_dropout=0.0,
        resid_dropout=0.0,
        attn_dropout=0.0,
        head_layers=2,
        reward_loss_weight=1.0,
        proprio_head_weight=1.0,
        slot_embedding=True,
        copy_hint=True,
    )
    base.update(kw)
    return WorldModelConfig(**base)


def test_paper_defaults():
    c = WorldModelConfig()
    assert (c.vocab_size, c.image_tokens, c.proprio_tokens, c.action_dim, c.lang_dim) == (512, 16, 1, 7, 384)
    assert (c.horizon, c.embed_dim, c.num_layers, c.num_heads, c.head_layers) == (8, 512, 10, 4, 3)
    assert (c.embed_dropout, c.resid_dropout, c.attn_dropout) == (0.1, 0.1, 0.1)
    assert (c.reward_loss_weight, c.weight_decay, c.learning_rate) == (10.0, 1e-4, 2e-5)
    assert c.block_size == 19 and c.context_steps == 9 and c.max_positions == 171
    assert not c.has_proprio_head and not c.has_scene_head and not c.slot_embedding and not c.copy_hint


@pytest.mark.parametrize("proprio_first,options", [(True, True), (False, True), (True, False)])
def test_cached_steps_match_teacher_forced_forward(proprio_first, options):
    torch.manual_seed(0)
    cfg = tiny_config(
        proprio_first=proprio_first,
        scene_head_dim=24,
        scene_head_weight=1.0,
        slot_embedding=options,
        copy_hint=options,
    )
    wm = WorldModel(cfg).double().eval()
    tok, acts, lang, *_ = synthetic_batch(3, torch.Generator().manual_seed(0), instruction_table())
    tb = wm.to_block_order(tok)
    assert torch.equal(wm.to_api_order(tb), tok)
    lang_t = lang[:, None].expand(3, T, 384).double()
    with torch.no_grad():
        full = wm(tb, acts.double(), lang_t)
        x = wm.embed_blocks(tb, acts.double(), lang_t)
        cache = wm.new_cache(3)
        hs, i = [], 0
        for n in [5, 1, 1, 13, 2, 1, 30, x.shape[1]]:  # mixed chunk sizes, including single positions
            n = min(n, x.shape[1] - i)
            if n <= 0:
                break
            hs.append(wm.forward_step(cache, x[:, i : i + n]))
            i += n
        stepped = torch.cat(hs, 1).view_as(full.hidden)
    assert cache.length == T * cfg.block_size
    # Position-by-position embeddings (the imagination path) equal the batched block embedding.
    with torch.no_grad():
        parts = []
        for t in range(T):
            for j in range(cfg.tokens_per_frame):
                parts.append(wm.embed_obs(tb[:, t, j : j + 1], j, tb[:, t - 1] if t else None))
            parts += [wm.embed_lang(lang_t[:, t]), wm.embed_action(acts[:, t].double(), tb[:, t])]
    torch.testing.assert_close(torch.cat(parts, 1), x, rtol=0, atol=1e-12)
    torch.testing.assert_close(stepped, full.hidden, rtol=0, atol=1e-10)
    k = cfg.tokens_per_frame
    # Heads read from cached states equal the teacher-forced ones (slot 0 of frame 1 from the action of step 0).
    with torch.no_grad():
        slot0 = wm.token_logits(stepped[:, 0, k + 1], 0)
        ref = full.token_logits_proprio[:, 0, 0] if proprio_first else full.token_logits_image[:, 0, 0]
        torch.testing.assert_close(slot0, ref, rtol=0, atol=1e-10)
        torch.testing.assert_close(
            wm.step_heads(stepped[:, :, k + 1]).reward, full.rewards, rtol=0, atol=1e-10
        )
    with pytest.raises(ValueError, match="overflow"):
        wm.forward_step(cache, x[:, :1])


def test_learns_synthetic_token_world():
    torch.manual_seed(0)
    wm = WorldModel(tiny_config())
    opt = make_optimizer(wm, lr=3e-3, weight_decay=0.0)
    table = instruction_table()
    g = torch.Generator().manual_seed(1)
    held = synthetic_batch(256, torch.Generator().manual_seed(123), table)
    wm.eval()
    with torch.no_grad():
        _, before = wm_loss(wm, held)
    wm.train()
    for _ in range(300):
        loss, _ = wm_loss(wm, synthetic_batch(32, g, table))
        opt.zero_grad()
        loss.backward()
        opt.step()
    wm.eval()
    with torch.no_grad():
        _, m = wm_loss(wm, held)
    reward_var = held[3].var().item()
    print({k: round(v, 3) for k, v in m.items()}, "reward var", round(reward_var, 3))
    # Copying the previous frame gets every static token right and every changed token wrong.
    assert m["token_acc"] > m["copy_acc"] + 0.08, m
    assert m["changed_acc"] > 0.75, m
    assert m["static_acc"] > 0.9, m
    assert m["reward_mse"] < 0.5 * reward_var, (m["reward_mse"], reward_var)
    assert m["end_ce"] < 0.5 * before["end_ce"], (m["end_ce"], before["end_ce"])
    assert m["proprio_mse"] < 0.25 * before["proprio_mse"], (m["proprio_mse"], before["proprio_mse"])


def test_mask_and_nan_targets():
    torch.manual_seed(0)
    wm = WorldModel(tiny_config()).eval()
    tok, acts, lang, rew, ends, pnext = synthetic_batch(
        4, torch.Generator().manual_seed(0), instruction_table()
    )
    mask = torch.ones(4, T, dtype=torch.bool)
    mask[0, 3:] = False
    # Garbage in padded steps must not change the loss.
    tok2, rew2, pnext2 = tok.clone(), rew.clone(), pnext.clone()
    tok2[0, 3:] = 0
    rew2[0, 3:] = 1e6
    pnext2[1, -1] = float("nan")  # unknown next proprio of a last step
    with torch.no_grad():
        l1, m1 = wm.compute_loss(tok, acts, lang, rew, ends, mask, pnext)
        l2, m2 = wm.compute_loss(tok2, acts, lang, rew2, ends, mask, pnext2)
    assert math.isfinite(l2.item())
    assert abs(m1["token_ce"] - m2["token_ce"]) < 1e-6 and abs(m1["reward_mse"] - m2["reward_mse"]) < 1e-6


def test_input_errors_name_the_problem():
    wm = WorldModel(tiny_config())
    tok, acts, lang, rew, ends, _ = synthetic_batch(2, torch.Generator().manual_seed(0), instruction_table())
    bad = tok.clone()
    bad[0, 0, 0] = N
    with pytest.raises(ValueError, match="image token ids"):
        wm.compute_loss(bad, acts, lang, rew, ends)
    mask = torch.ones(2, T, dtype=torch.bool)
    mask[0, 1] = False
    with pytest.raises(ValueError, match="prefix"):
        wm.compute_loss(tok, acts, lang, rew, ends, mask)
    with pytest.raises(ValueError, match="actions"):
        wm.compute_loss(tok, acts[..., :6], lang, rew, ends)
    with pytest.raises(ValueError, match="context_steps"):
        long = torch.cat([tok, tok], 1)
        wm.compute_loss(long, torch.cat([acts, acts], 1), lang, torch.cat([rew, rew], 1))


def test_optimizer_decays_only_linear_weights():
    wm = WorldModel(tiny_config())
    opt = make_optimizer(wm)
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 1e-4 and no_decay["weight_decay"] == 0.0 and opt.defaults["lr"] == 2e-5
    ids = {id(p) for p in no_decay["params"]}
    assert id(wm.pos_embedding) in ids and id(wm.image_embedding.weight) in ids
    assert id(wm.blocks[0].ln1.weight) in ids and id(wm.blocks[0].attn.qkv.weight) not in ids
    assert len(decay["params"]) + len(no_decay["params"]) == len(list(wm.parameters()))


def test_symlog_reward_target_learns_in_reward_units():
    """``reward_target="symlog"``: the head fits symlog(r), every reader gets r back (teacher-forced and cached
    heads alike), and ``reward_mse`` stays in reward units. Rewards here have a far-negative tail, the shape
    relabeling gives them."""
    from limt_lerobot.models.world_model import symexp, symlog

    torch.manual_seed(0)
    wm = WorldModel(tiny_config(reward_target="symlog"))
    opt = make_optimizer(wm, lr=3e-3, weight_decay=0.0)
    table = instruction_table()

    def stretched(b, g):
        tok, acts, lang, rew, ends, pnext = synthetic_batch(b, g, table)
        return tok, acts, lang, torch.where(rew < 0.5, 8 * rew - 7, rew), ends, pnext

    held = stretched(256, torch.Generator().manual_seed(123))
    g = torch.Generator().manual_seed(1)
    for _ in range(300):
        loss, _ = wm_loss(wm, stretched(32, g))
        opt.zero_grad()
        loss.backward()
        opt.step()
    wm.eval()
    tok, acts, lang, rew, ends, pnext = held
    with torch.no_grad():
        _, m = wm_loss(wm, held)
        out = wm(wm.to_block_order(tok), acts, lang[:, None].expand(-1, T, -1))
    torch.testing.assert_close(out.rewards, symexp(out.rewards_raw))
    torch.testing.assert_close(
        m["reward_mse"], ((out.rewards - rew) ** 2).mean().item(), rtol=1e-4, atol=1e-6
    )
    torch.testing.assert_close(
        m["reward_symlog_mse"], ((out.rewards_raw - symlog(rew)) ** 2).mean().item(), rtol=1e-4, atol=1e-6
    )
    assert m["reward_mse"] < 0.5 * rew.var().item(), (m["reward_mse"], rew.var().item())
