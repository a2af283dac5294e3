"""The discrete autoencoder: shapes, straight-through gradients, losses, and a short learning check."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from limt_lerobot.models.tokenizer import (
    Tokenizer,
    TokenizerConfig,
    TokenizerEncoderOutput,
    codebook_perplexity,
    codebook_usage,
)

torch.set_num_threads(1)

TINY = dict(channels=8, vocab_size=64, embed_dim=32, num_res_blocks=1, attn_resolutions=(8,))


def _tiny(**kw) -> Tokenizer:
    torch.manual_seed(0)
    return Tokenizer(TokenizerConfig(**{**TINY, **kw}))


def test_paper_config_shapes():
    cfg = TokenizerConfig()
    assert (
        cfg.vocab_size,
        cfg.embed_dim,
        cfg.channels,
        cfg.ch_mult,
        cfg.num_res_blocks,
        cfg.attn_resolutions,
        cfg.image_size,
        cfg.proprio_dim,
    ) == (512, 512, 64, (1, 1, 1, 1, 1), 2, (8, 16), 64, 7)
    assert (cfg.num_image_tokens, cfg.num_tokens) == (16, 17)
    torch.manual_seed(0)
    tok = Tokenizer(cfg).eval()
    attn_sizes = sorted(
        {m.qkv.in_channels for m in tok.encoder.modules() if type(m).__name__ == "SelfAttention2d"}
    )
    assert attn_sizes == [64]
    with torch.no_grad():
        enc = tok.encode(torch.rand(2, 3, 64, 64), torch.randn(2, 7))
        images, proprio = tok.decode_tokens(enc.tokens)
    assert enc.tokens.shape == (2, 17) and enc.tokens.dtype == torch.long
    assert enc.z.shape == enc.z_q.shape == (2, 17, 512)
    assert images.shape == (2, 3, 64, 64) and proprio.shape == (2, 7)
    assert int(enc.tokens.min()) >= 0 and int(enc.tokens.max()) < 512


def test_encode_decode_embed_consistency():
    tok = _tiny().eval()
    x, p = torch.rand(3, 3, 64, 64), torch.randn(3, 7)
    with torch.no_grad():
        enc = tok.encode(x, p)
        assert isinstance(enc, TokenizerEncoderOutput)
        assert enc.image_tokens.shape == (3, 16) and enc.proprio_tokens.shape == (3, 1)
        assert torch.allclose(tok.embed(enc.tokens), enc.z_q, atol=1e-6)  # z_q values are codebook vectors
        # the token is the nearest code of each latent
        d = torch.cdist(enc.z[:, :-1].reshape(-1, 32), tok.image_vq.codebook.weight)
        assert torch.equal(d.argmin(1), enc.image_tokens.reshape(-1))
        images, proprio = tok.decode_tokens(enc.tokens)
        cont = tok.decode(enc.z_q)
    # z_q = z + (q - z).detach() equals q up to float rounding
    assert torch.allclose(images, cont.images.clamp(0, 1), atol=1e-3) and torch.allclose(
        proprio, cont.proprio, atol=1e-4
    )
    assert float(images.min()) >= 0.0 and float(images.max()) <= 1.0
    with pytest.raises(ValueError, match=r"images must be \(B, 3, 64, 64\)"):
        tok.encode(torch.rand(3, 3, 32, 32), p)
    with pytest.raises(ValueError, match="proprio must be"):
        tok.encode(x, torch.randn(3, 6))
    with pytest.raises(ValueError, match="tokens must be"):
        tok.embed(enc.tokens[:, :5])


def test_straight_through_gradients_reach_encoder_and_codebooks():
    tok = _tiny().train()
    loss, metrics = tok.compute_loss(torch.rand(4, 3, 64, 64), torch.randn(4, 7))
    loss.backward()
    for name, param in [
        ("encoder.conv_in", tok.encoder.conv_in.weight),
        ("proprio_in", tok.proprio_in.weight),
        ("decoder", tok.decoder.conv_in.weight),
        ("proprio_out", tok.proprio_out.weight),
        ("image codebook", tok.image_vq.codebook.weight),
        ("proprio codebook", tok.proprio_vq.codebook.weight),
    ]:
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    for key in (
        "image_l1",
        "proprio_mse",
        "commitment",
        "perceptual",
        "image_code_usage",
        "proprio_code_usage",
        "perplexity",
        "loss",
    ):
        assert isinstance(metrics[key], float), key
    assert metrics["perceptual"] == 0.0
    # reconstruction alone (no commitment) still trains the encoder: the gradient passes the quantiser
    tok.zero_grad()
    enc = tok.encode(torch.rand(2, 3, 64, 64), torch.randn(2, 7))
    tok.decode(enc.z_q).images.mean().backward()
    assert tok.encoder.conv_in.weight.grad.abs().sum() > 0


def test_helpers_usage_and_perplexity():
    t = torch.tensor([[0, 1, 1, 3]])
    assert codebook_usage(t, 8) == 3 / 8
    assert codebook_perplexity(torch.tensor([0, 1, 2, 3]), 8) == pytest.approx(4.0)
    assert codebook_perplexity(torch.tensor([5, 5, 5]), 8) == pytest.approx(1.0)


def test_foreground_weight_needs_background_and_weights_foreground():
    tok = _tiny(foreground_weight=11.0)
    x, p = torch.full((2, 3, 64, 64), 0.5), torch.zeros(2, 7)
    with pytest.raises(RuntimeError, match="set_background"):
        tok.compute_loss(x, p)
    frames = torch.full((5, 3, 64, 64), 0.5)
    frames[0, :, :8] = 1.0  # an outlier frame: the median ignores it
    assert torch.equal(tok.set_background(frames), torch.full((3, 64, 64), 0.5))
    x[:, :, 10:14, 10:30] = 0.9  # a small moving part
    mask = tok.foreground_mask(x)
    assert mask.shape == (2, 1, 64, 64) and mask.sum() == 2 * 4 * 20
    tok.eval()
    with torch.no_grad():
        loss_w, m = tok.compute_loss(x, p)
    plain = _tiny()
    plain.load_state_dict(tok.state_dict())  # same weights, plain L1
    plain.eval()
    with torch.no_grad():
        loss_p, m_p = plain.compute_loss(x, p)
    assert m["image_l1"] == pytest.approx(m_p["image_l1"], rel=1e-5)
    assert m["foreground_fraction"] == pytest.approx(80 / 4096)
    assert float(loss_w) > float(loss_p)
    assert bool(plain.has_background) and "background" in tok.state_dict()


def test_eval_mode_does_not_track_or_reinit():
    tok = _tiny(dead_code_reinit=True, reinit_every=1).eval()
    before = tok.image_vq.codebook.weight.clone()
    with torch.no_grad():
        for _ in range(3):
            tok.compute_loss(torch.rand(2, 3, 64, 64), torch.randn(2, 7))
    assert int(tok.num_updates) == 0 and torch.equal(before, tok.image_vq.codebook.weight)


def test_perceptual_term_with_real_lpips():
    from limt_lerobot.models.perceptual import LPIPS

    tok = _tiny(perceptual_subbatch=2).train()
    loss, m = tok.compute_loss(torch.rand(3, 3, 64, 64), torch.randn(3, 7), lpips=LPIPS())
    assert m["perceptual"] > 0.1  # an untrained decoder is far from the input
    loss.backward()
    assert tok.decoder.conv_in.weight.grad.abs().sum() > 0


# -- learning checks ------------------------------------------------------------------------------------------
_COLOURS = np.array(
    [
        (0.9, 0.15, 0.1),
        (0.1, 0.3, 0.9),
        (0.95, 0.85, 0.1),
        (0.15, 0.75, 0.3),
        (0.9, 0.9, 0.9),
        (0.1, 0.1, 0.1),
    ]
)


def _scenes(n: int, seed: int) -> torch.Tensor:
    """(n, 3, 64, 64): a fixed gradient background with coloured squares in 2 of the 4 quadrants."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:64, 0:64] / 63.0
    background = np.stack([0.55 + 0.2 * yy, 0.5 + 0.15 * xx, 0.4 + 0.1 * yy * xx])
    imgs = np.repeat(background[None], n, 0)
    for i in range(n):
        for q in rng.choice(4, size=2, replace=False):
            r, c = (q // 2) * 32, (q % 2) * 32
            imgs[i, :, r : r + 32, c : c + 32] = _COLOURS[rng.integers(len(_COLOURS))][:, None, None]
    return torch.tensor(imgs, dtype=torch.float32)


def _train(steps: int, *, reinit: bool, num_res_blocks: int, attn: tuple[int, ...], seed: int = 0) -> dict:
    """Train a tiny tokenizer (Adam 2e-3, batch 16) and measure it on held-out scenes."""
    torch.manual_seed(seed)
    cfg = TokenizerConfig(
        channels=8,
        vocab_size=64,
        embed_dim=32,
        num_res_blocks=num_res_blocks,
        attn_resolutions=attn,
        dead_code_reinit=reinit,
        reinit_every=25,
    )
    tok = Tokenizer(cfg)
    opt = torch.optim.Adam(tok.parameters(), lr=2e-3)
    x_train, x_test = _scenes(256, 1), _scenes(64, 3)
    g = torch.Generator().manual_seed(seed)
    p_train, p_test = torch.randn(256, 7, generator=g), torch.randn(64, 7, generator=g)
    first = None
    for _ in range(steps):
        idx = torch.randint(0, 256, (16,), generator=g)
        loss, m = tok.compute_loss(x_train[idx], p_train[idx])
        first = m if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    tok.eval()
    with torch.no_grad():
        enc = tok.encode(x_test, p_test)
        images, proprio = tok.decode_tokens(enc.tokens)
    mean_image_l1 = float((x_train.mean(0, keepdim=True) - x_test).abs().mean())
    img_use, pro_use = tok.codebook_usage(enc.tokens)
    out = dict(
        ratio=float((images - x_test).abs().mean()) / mean_image_l1,
        image_usage=img_use,
        proprio_usage=pro_use,
        proprio_mse=float(((proprio - p_test) ** 2).mean()),
        first_loss=first["loss"],
        last_loss=m["loss"],
    )
    print(
        f"\n[tokenizer {steps} steps, res_blocks={num_res_blocks}, reinit={reinit}] "
        + ", ".join(f"{k}={v:.3f}" for k, v in out.items())
    )
    return out


def test_short_training_learns_and_dead_code_reinit_keeps_codes_in_use():
    # Cheapest tiny variant (no residual blocks per level; the mid block keeps its attention). Measured
    # (seed 0, 200 steps): held-out L1 / mean-image L1 0.54 with reinit; image code usage 0.69 vs 0.47 without
    # reinit, proprio usage 0.56 vs 0.14, proprio MSE 0.55 vs 0.79.
    with_reinit = _train(200, reinit=True, num_res_blocks=0, attn=())
    without = _train(200, reinit=False, num_res_blocks=0, attn=())
    assert with_reinit["last_loss"] < 0.7 * with_reinit["first_loss"]
    assert with_reinit["ratio"] < 0.75
    assert with_reinit["image_usage"] >= 0.5 and with_reinit["proprio_usage"] >= 0.35
    assert with_reinit["proprio_usage"] > 2 * without["proprio_usage"]
    assert with_reinit["image_usage"] > without["image_usage"]
    assert with_reinit["proprio_mse"] < 0.75


@pytest.mark.slow
def test_longer_training_approaches_a_third_of_the_mean_image_error():
    # One residual block per level and attention at 8x8 (~6 min on 2 busy cores). Measured held-out
    # L1 / mean-image L1 after 1000 steps in three runs that differ only in data/batch seeds: 0.28, 0.24 and
    # 0.37 (this exact run); 1/3 is crossed between 600 and 1000 steps in two of them. After 300 steps it
    # is 0.51-0.53: the 1/3 target is not reachable in ~300 steps at this width on CPU.
    out = _train(1000, reinit=True, num_res_blocks=1, attn=(8,))
    assert out["ratio"] <= 0.45
    assert out["image_usage"] >= 0.6 and out["proprio_mse"] < 0.6


def test_background_residual_paints_over_the_static_scene():
    """With background_residual the encoder reads image - background and the decoder composites over it:
    a frame with one changed patch is learned quickly, and the unchanged pixels stay near-exact."""
    torch.manual_seed(0)
    bg = torch.rand(3, 64, 64)
    frames = bg.expand(8, 3, 64, 64).clone()
    for i in range(8):  # a coloured block at 8 positions
        frames[i, :, 8 * i : 8 * i + 8, 20:28] = torch.tensor([1.0, 0.1, 0.1])[:, None, None]
    proprio = torch.zeros(8, 7)
    errors = {}
    for residual in (False, True):
        torch.manual_seed(0)
        tok = _tiny(background_residual=residual, foreground_weight=3.0)
        tok.set_background(bg)
        opt = torch.optim.Adam(tok.parameters(), 2e-3)
        for _ in range(60):
            loss, _ = tok.compute_loss(frames, proprio)
            opt.zero_grad()
            loss.backward()
            opt.step()
        tok.eval()
        rec = tok.decode_tokens(tok.encode(frames, proprio).tokens).images
        static = (frames - bg).abs().amax(1, keepdim=True).expand_as(frames) == 0
        errors[residual] = ((rec - frames).abs()[static].mean().item(), (rec - frames).abs().mean().item())
    # a random-texture background is hard to paint from 16 codes, trivial to keep
    assert errors[True][0] < 0.3 * errors[False][0], errors
    assert errors[True][1] < 0.5 * errors[False][1], errors


def test_reinit_from_a_pool_of_one_vector_stays_finite():
    """A training batch of one frame (MBRL-ST routes few samples to a task's model) must not put NaN codes in."""
    from limt_lerobot.models.tokenizer import VectorQuantizer

    vq = VectorQuantizer(8, 4, pool_size=16)
    z = torch.randn(1, 4)
    vq.track(z, vq.lookup(z), decay=0.99)
    assert vq.reinit_dead(threshold=0.5, restart=1.0, generator=torch.Generator().manual_seed(0)) >= 7
    assert torch.isfinite(vq.codebook.weight).all()
