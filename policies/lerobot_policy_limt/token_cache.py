"""World-model training on a frozen tokenizer's cached tokens (a CPU-budget tool).

Inside ``lerobot-train`` every world-model update decodes H + 1 PNG frames per window and runs the
tokenizer's encoder over them, which on 2 CPU cores costs more than the world-model update itself.
With the tokenizer frozen, each frame only needs tokenizing once: ``TokenCache`` encodes a dataset's
frames a single time and serves the policy's windows (H + 1 frames, pads at episode ends) as tensors,
and ``train_world_model`` runs the world-model loss of the filtered stage (target and non-target
episodes with their own rewards) on them. Used by bench/offline_learning.py (``--wm-extra-steps``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .configuration_limt import IMAGE_KEY, STATE_KEY
from .modeling_limt import REWARD_KEY, LIMTPolicy


@dataclass
class TokenCache:
    tokens: torch.Tensor  # (N, K) long
    state: torch.Tensor  # (N, 7) raw
    actions: torch.Tensor  # (N, 7)
    rewards: torch.Tensor  # (N,)
    lang: torch.Tensor  # (N, lang_dim) world-model instruction embedding of the frame's episode
    episode_end: np.ndarray  # (N,) exclusive end index of each frame's episode

    @classmethod
    @torch.no_grad()
    def build(cls, policy: LIMTPolicy, root, repo_id: str | None = None, batch: int = 256) -> "TokenCache":
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset(repo_id or f"local/{root.name}", root=root, video_backend="pyav")
        n = len(ds)
        ep = np.asarray(ds.hf_dataset["episode_index"])
        ends = np.zeros(n, np.int64)
        for e in np.unique(ep):
            idx = np.nonzero(ep == e)[0]
            ends[idx] = idx[-1] + 1
        tokens, states, actions, rewards, texts = [], [], [], [], []
        policy.eval()
        for a in range(0, n, batch):
            items = [ds[i] for i in range(a, min(n, a + batch))]
            img = torch.stack([it[IMAGE_KEY] for it in items]).float()
            if img.max() > 1.5:
                img = img / 255.0
            st = torch.stack([it[STATE_KEY] for it in items]).float()
            tokens.append(policy.tokenizer.encode(img, policy.normalize_proprio(st)).tokens)
            states.append(st)
            actions.append(torch.stack([it["action"] for it in items]).float())
            rewards.append(torch.stack([it[REWARD_KEY].reshape(()) for it in items]).float())
            texts += [it["task"] for it in items]
        uniq = sorted(set(texts))
        emb = policy.embed_instructions(uniq)
        lang = emb[torch.tensor([uniq.index(t) for t in texts])]
        return cls(torch.cat(tokens), torch.cat(states), torch.cat(actions), torch.cat(rewards), lang, ends)

    def windows(self, starts: np.ndarray, horizon: int):
        """Windows of H + 1 steps from frame indices ``starts``: tokens, state, actions, rewards, valid, lang."""
        offs = np.arange(horizon + 1)
        raw = starts[:, None] + offs[None]
        valid = raw < self.episode_end[starts][:, None]
        idx = torch.as_tensor(np.minimum(raw, self.episode_end[starts][:, None] - 1))
        return (self.tokens[idx], self.state[idx], self.actions[idx], self.rewards[idx],
                torch.as_tensor(valid), self.lang[torch.as_tensor(starts)])


def train_world_model(policy: LIMTPolicy, cache: TokenCache, steps: int, batch_size: int = 32, lr: float | None = None,
                      seed: int = 0, log_every: int = 100) -> list[dict]:
    """``steps`` world-model updates on cached windows (tokenizer frozen). Returns the logged metrics."""
    c = policy.config
    rng = np.random.default_rng(seed)
    wm = policy.world_model
    decay, no_decay = [], []
    for mod in wm.modules():
        for name, p in mod.named_parameters(recurse=False):
            (decay if isinstance(mod, torch.nn.Linear) and name == "weight" else no_decay).append(p)
    opt = torch.optim.Adam([{"params": decay, "weight_decay": c.wm_weight_decay}, {"params": no_decay}],
                           lr=lr or c.wm_lr, betas=tuple(c.adam_betas))
    wm.train()
    log, t0 = [], time.time()
    n = cache.tokens.shape[0]
    for step in range(1, steps + 1):
        starts = rng.integers(0, n, size=batch_size)
        tok, st, act, rew, valid, lang = cache.windows(starts, c.horizon)
        nxt = torch.cat([valid[:, 1:], torch.zeros_like(valid[:, :1])], 1)
        ends = valid & ~nxt
        ends[:, -1] = False
        pro = policy.normalize_proprio(st)
        pro_next = torch.cat([pro[:, 1:], torch.full_like(pro[:, :1], float("nan"))], 1)
        loss, m = wm.compute_loss(tok, act, lang, rew, ends, valid, proprio_next=pro_next)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"world-model loss became {loss.item()} at cached-token step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), c.max_grad_norm)
        opt.step()
        if step % log_every == 0 or step == steps:
            m = {"step": step, "elapsed_s": round(time.time() - t0, 1), **{k: round(v, 4) for k, v in m.items()}}
            log.append(m)
            print(f"[token_cache] step {step}/{steps} token_acc {m['token_acc']:.3f} copy {m['copy_acc']:.3f} "
                  f"changed {m['changed_acc']:.3f} reward_mse {m['reward_mse']:.3f} ({m['elapsed_s']} s)", flush=True)
    wm.eval()
    return log
