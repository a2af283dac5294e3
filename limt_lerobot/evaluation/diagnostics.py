"""Learning checks for a LIMT checkpoint on held-out episodes of a LeRobot dataset.

Each stage gets its own measurement ("it trains" is far from "it learns"), each against the obvious
baseline:

* tokenizer: image L1 of reconstructions vs predicting the mean image, overall and on the pixels
  that differ from the static scene (drawer, door, button, switch, lights, blocks, arm); codebook use;
* world model: next-token accuracy vs copying the previous frame's token (on all tokens and on the
  tokens that change), reward MSE vs the reward variance, the effector after H open-loop imagined
  steps with the recorded actions vs the start state, and whether imagined returns rank the
  recorded (expert) actions above random actions from the same start states;
* policy: whether ``select_action`` gives different actions for different instructions in one state.

``policy`` is a LIMT policy (``lerobot_policy_limt.LIMTPolicy``, loaded through LeRobot's registry): these
checks read its ``model`` (``LIMTModel``), ``model_batch`` and ``config``.

Used by tests/test_policy.py (tiny) and studies/offline_learning.py (the cpu config).
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from limt_lerobot.data.keys import IMAGE_KEY, REWARD_KEY, STATE_KEY
from limt_lerobot.models.imagination import imagine, open_loop_policy
from limt_lerobot.tasks.registry import TARGET_TASKS, get_task


def window_dataset(root, horizon: int, repo_id: str | None = None, episodes=None):
    """A LeRobotDataset giving the policy's windows (H + 1 frames, H + 1 actions and rewards)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    ds0 = LeRobotDataset(repo_id or f"local/{root.name}", root=root, episodes=episodes, video_backend="pyav")
    dt = [i / ds0.fps for i in range(horizon + 1)]
    keys = [k for k in ds0.meta.features if k.startswith("observation.")]
    delta = {k: dt for k in keys} | {"action": dt, REWARD_KEY: dt}
    return LeRobotDataset(
        repo_id or f"local/{root.name}",
        root=root,
        episodes=episodes,
        delta_timestamps=delta,
        video_backend="pyav",
    )


def collate(dataset, indices) -> dict:
    items = [dataset[int(i)] for i in indices]
    batch = {}
    for k in items[0]:
        v = [it[k] for it in items]
        batch[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else v
    img = batch[IMAGE_KEY]
    if img.dtype == torch.uint8:
        batch[IMAGE_KEY] = img.float() / 255.0
    return batch


@torch.no_grad()
def tokenizer_report(policy, batch: dict) -> dict:
    """Reconstruction of every valid frame of ``batch`` vs the mean-image baseline."""
    valid = ~batch[f"{STATE_KEY}_is_pad"]
    images = batch[IMAGE_KEY][valid]
    proprio = policy.model.normalize_proprio(batch[STATE_KEY][valid])
    enc = policy.tokenizer.encode(images, proprio)
    rec = policy.tokenizer.decode_tokens(enc.tokens)
    mean_img = images.mean(0, keepdim=True)
    bg = policy.tokenizer.background if bool(policy.tokenizer.has_background) else images.median(0).values
    fg = ((images - bg[None]).abs().amax(1, keepdim=True) > 0.05).expand_as(images)
    err, base = (rec.images - images).abs(), (mean_img - images).abs()
    usage_img, usage_pro = policy.tokenizer.codebook_usage(enc.tokens)
    return {
        "frames": int(images.shape[0]),
        "image_l1": err.mean().item(),
        "mean_image_l1": base.mean().item(),
        "l1_ratio_to_mean_image": err.mean().item() / max(base.mean().item(), 1e-9),
        "foreground_fraction": fg.float().mean().item(),
        "foreground_image_l1": err[fg].mean().item() if fg.any() else float("nan"),
        "foreground_mean_image_l1": base[fg].mean().item() if fg.any() else float("nan"),
        "proprio_mse_normalized": (rec.proprio - proprio).pow(2).mean().item(),
        "image_code_usage": usage_img,
        "proprio_code_usage": usage_pro,
        "image_codes_used": int(enc.tokens[:, :-1].unique().numel()),
        "proprio_codes_used": int(enc.tokens[:, -1].unique().numel()),
        "vocab_size": policy.config.tokenizer.vocab_size,
    }


@torch.no_grad()
def world_model_report(policy, batch: dict, seed: int = 0, png_path: str | Path | None = None) -> dict:
    """Teacher-forced metrics, open-loop effector tracking and expert-vs-random ranking on held-out windows.

    The windows are scored as the world-model stage trains on them (``LIMTModel.world_model_targets``):
    target-task windows with their own instruction and reward, the others relabeled to a target task with the
    registry's reward. The headline figures are over all windows; ``by_group`` splits them, and
    ``as_recorded`` scores every window with its own (possibly non-target) instruction, a world the
    relabeling stage never shows the model."""
    policy.eval()
    model = policy.model
    mb = policy.model_batch(batch)
    torch.manual_seed(seed)
    random.seed(seed)
    rewards, ends, step_valid, task_ids, texts = model.world_model_targets(mb, "world_model")
    step_valid = torch.cumprod(step_valid.long(), 1).bool()
    proprio_n = model.normalize_proprio(batch[STATE_KEY])
    tokens = model.tokenize(batch[IMAGE_KEY], proprio_n)
    is_target = torch.isin(mb.task_ids, model.target_ids)
    out = _world_model_scores(
        policy,
        batch,
        tokens,
        proprio_n,
        model.embed_instructions(texts, task_ids),
        rewards,
        ends,
        step_valid,
        seed,
        png_path,
        task_ids,
    )
    out["windows_target_task"] = int(is_target.sum())
    out["by_group"] = {}
    for name, mask in (("target_task", is_target), ("relabeled", ~is_target)):
        if int(mask.sum()) >= 2:
            sub = {k: v[mask] if isinstance(v, torch.Tensor) else v for k, v in batch.items() if k != "task"}
            out["by_group"][name] = _world_model_scores(
                policy,
                sub,
                tokens[mask],
                proprio_n[mask],
                model.embed_instructions([t for t, m in zip(texts, mask.tolist()) if m], task_ids[mask]),
                rewards[mask],
                ends[mask],
                step_valid[mask],
                seed,
                None,
                task_ids[mask],
            )
    rec_rewards, rec_ends, rec_valid = model.step_rewards(mb)
    rec_valid = torch.cumprod(rec_valid.long(), 1).bool()
    rec = _world_model_scores(
        policy,
        batch,
        tokens,
        proprio_n,
        model.embed_instructions(list(batch["task"])),
        rec_rewards,
        rec_ends,
        rec_valid,
        seed,
        None,
        mb.task_ids,
    )
    out["as_recorded"] = {
        k: rec[k]
        for k in (
            "reward_mse_over_variance",
            "imagined_return_expert",
            "true_return_expert",
            "expert_ranked_above_random",
            "ranked_windows",
            "ranking_by_task",
        )
        if k in rec
    }
    return out


def _world_model_scores(
    policy, batch, tokens, proprio_n, lang, rewards, ends, step_valid, seed, png_path, task_ids=None
) -> dict:
    cfg = policy.config
    h = cfg.horizon
    valid = ~batch[f"{STATE_KEY}_is_pad"]
    actions = batch["action"][:, : valid.shape[1]]
    proprio_next = torch.cat([proprio_n[:, 1:], torch.full_like(proprio_n[:, :1], float("nan"))], 1)
    _, m = policy.world_model.compute_loss(
        tokens, actions, lang, rewards, ends, step_valid, proprio_next=proprio_next
    )
    rv = rewards[step_valid]
    out = {
        "windows": int(tokens.shape[0]),
        "token_acc": m["token_acc"],
        "copy_acc": m["copy_acc"],
        "changed_token_acc": m["changed_acc"],
        "changed_token_copy_acc": 0.0,
        "changed_frac": m["changed_frac"],
        "static_token_acc": m["static_acc"],
        "reward_mse": m["reward_mse"],
        "reward_variance": rv.var().item() if rv.numel() > 1 else float("nan"),
    }
    out["reward_mse_over_variance"] = out["reward_mse"] / max(out["reward_variance"], 1e-9)

    # open loop: H imagined steps with the recorded actions, from the window's first frame
    ranked = expert_vs_random(policy, batch, tokens, proprio_n, lang, step_valid, seed)
    if ranked is not None:
        sel, im = ranked["windows"], ranked["imagined_expert"]
        true_pos = batch[STATE_KEY][sel, h, :3]
        start_pos = batch[STATE_KEY][sel, 0, :3]
        if im.proprio is not None:
            pred_pos = policy.model.unnormalize_proprio(im.proprio[:, h])[:, :3]
            out["open_loop_steps"] = h
            out["open_loop_effector_error_m"] = (pred_pos - true_pos).norm(dim=-1).mean().item()
            out["start_state_effector_error_m"] = (start_pos - true_pos).norm(dim=-1).mean().item()
            out["open_loop_error_ratio"] = out["open_loop_effector_error_m"] / max(
                out["start_state_effector_error_m"], 1e-9
            )
        ret_exp, ret_rnd = ranked["return_expert"], ranked["return_random"]
        true_exp = discounted_return(rewards[sel, :h], cfg.actor_critic.gamma)
        out.update(
            imagined_return_expert=ret_exp.mean().item(),
            imagined_return_random=ret_rnd.mean().item(),
            true_return_expert=true_exp.mean().item(),
            expert_ranked_above_random=(ret_exp > ret_rnd).float().mean().item(),
            ranked_windows=int(sel.numel()),
        )
        if task_ids is not None:
            out["ranking_by_task"] = _ranking_by_task(task_ids[sel], ret_exp, ret_rnd, true_exp)
        if png_path is not None:
            save_imagined_png(policy, batch[IMAGE_KEY][sel[:3], : h + 1], im.tokens[:3], png_path)
    return out


@torch.no_grad()
def expert_vs_random(policy, batch, tokens, proprio_n, lang, step_valid, seed: int = 0) -> dict | None:
    """Imagined returns of the recorded actions and of uniform random actions, from the same window starts.

    Windows with H valid steps are kept (``windows``: their indices in ``batch``). The random actions are drawn
    from ``seed`` and passed through the env boundary (``LIMTModel.act_out``), so stepping them in the simulator
    gives their true outcome (``studies/ranking_truth.py``). None when fewer than two windows qualify."""
    h = policy.config.horizon
    valid = ~batch[f"{STATE_KEY}_is_pad"]
    full = step_valid[:, :h].all(1) & valid[:, h]
    if full.sum() < 2:
        return None
    sel = full.nonzero().flatten()
    start, acts = tokens[sel, 0], batch["action"][sel, :h]
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    proprio_decoder = None if policy.world_model.config.has_proprio_head else policy.model.decode_proprio

    def run(actions):
        return imagine(
            policy.world_model,
            open_loop_policy(actions),
            start,
            lang[sel],
            h,
            start_proprio=proprio_n[sel, 0],
            proprio_decoder=proprio_decoder,
            greedy=True,
        )

    im = run(acts)
    rnd = policy.model.act_out(torch.rand(acts.shape, generator=gen) * 2 - 1)
    im_rand = run(rnd)
    gamma = policy.config.actor_critic.gamma
    return {
        "windows": sel,
        "random_actions": rnd,
        "imagined_expert": im,
        "return_expert": discounted_return(im.rewards, gamma),
        "return_random": discounted_return(im_rand.rewards, gamma),
    }


def _ranking_by_task(task_ids, ret_exp, ret_rnd, true_exp) -> dict:
    """Per task of the windows (the instruction they are scored with): the expert-vs-random ranking and returns."""
    from limt_lerobot.tasks.registry import ALL_TASKS

    out = {}
    for tid in sorted(set(task_ids.tolist())):
        m = task_ids == tid
        name = ALL_TASKS[tid] if 0 <= tid < len(ALL_TASKS) else f"task {tid}"
        out[name] = {
            "windows": int(m.sum()),
            "expert_ranked_above_random": (ret_exp[m] > ret_rnd[m]).float().mean().item(),
            "imagined_return_expert": ret_exp[m].mean().item(),
            "imagined_return_random": ret_rnd[m].mean().item(),
            "true_return_expert": true_exp[m].mean().item(),
        }
    return out


def discounted_return(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """sum_t gamma^t r_t over the time axis of (B, T) rewards."""
    w = gamma ** torch.arange(rewards.shape[1], dtype=rewards.dtype)
    return (rewards * w).sum(1)


@torch.no_grad()
def save_imagined_png(policy, real: torch.Tensor, imagined_tokens: torch.Tensor, path) -> Path:
    """Rows: recorded frames, then the world model's imagined frames decoded by the tokenizer (per sample)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, t = imagined_tokens.shape[:2]
    dec = policy.tokenizer.decode_tokens(imagined_tokens.flatten(0, 1)).images.view(n, t, 3, *real.shape[-2:])
    fig, axes = plt.subplots(2 * n, t, figsize=(1.2 * t, 2.5 * n), squeeze=False)
    for i in range(n):
        for j in range(t):
            for r, (img, label) in enumerate(((real[i, j], "recorded"), (dec[i, j], "imagined"))):
                ax = axes[2 * i + r, j]
                ax.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
                ax.set_xticks([]), ax.set_yticks([])
                if j == 0:
                    ax.set_ylabel(label, fontsize=7)
                if i == 0 and r == 0:
                    ax.set_title(f"t={j}", fontsize=7)
    fig.suptitle("open-loop imagination with the recorded actions", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


@torch.no_grad()
def action_by_instruction(policy, batch: dict) -> dict:
    """Actions for the same observation under each target task's validation instruction."""
    policy.eval()
    obs = {
        IMAGE_KEY: batch[IMAGE_KEY][:1, 0].expand(len(TARGET_TASKS), -1, -1, -1),
        STATE_KEY: batch[STATE_KEY][:1, 0].expand(len(TARGET_TASKS), -1),
        "task": [get_task(t).val_instruction for t in TARGET_TASKS],
    }
    policy.reset()
    acts = policy.predict_action_chunk(obs)[:, 0]
    diff = (acts[:, None, :6] - acts[None, :, :6]).abs().amax(-1)
    off = diff[~torch.eye(len(TARGET_TASKS), dtype=torch.bool)]
    return {
        "actions": {t: [round(float(x), 4) for x in a] for t, a in zip(TARGET_TASKS, acts)},
        "min_pairwise_max_abs_diff": off.min().item(),
        "mean_pairwise_max_abs_diff": off.mean().item(),
    }


def held_out_batch(root, horizon: int, n: int = 64, seed: int = 0, repo_id: str | None = None) -> dict:
    """``n`` windows drawn from a (held-out) dataset, starting at random frames."""
    ds = window_dataset(root, horizon, repo_id=repo_id)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(ds), size=min(n, len(ds)), replace=False)
    return collate(ds, idx)


def full_report(policy, heldout_root, n: int = 64, png_path=None, seed: int = 0) -> dict:
    batch = held_out_batch(heldout_root, policy.config.horizon, n=n, seed=seed)
    return {
        "tokenizer": tokenizer_report(policy, batch),
        "world_model": world_model_report(policy, batch, seed=seed, png_path=png_path),
        "select_action": action_by_instruction(policy, batch),
    }


__all__ = [
    "window_dataset",
    "collate",
    "tokenizer_report",
    "world_model_report",
    "expert_vs_random",
    "discounted_return",
    "action_by_instruction",
    "held_out_batch",
    "full_report",
    "save_imagined_png",
]
