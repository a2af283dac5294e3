"""Offline training from in-memory caches: decoded frames, then a frozen tokenizer's tokens (a CPU-budget tool).

Inside ``lerobot-train`` every update decodes H + 1 PNG frames per window for every windowed key and
runs the tokenizer's encoder over them, which on 2 CPU cores costs more than the update itself. The
same three offline losses can be trained from caches instead, stage after stage:

* ``FrameCache`` decodes a dataset's frames once (uint8) and ``train_tokenizer`` runs the tokenizer's
  loss (foreground-weighted L1, LPIPS every ``perceptual_every`` updates, dead-code re-init) on them;
* ``TokenCache`` encodes each frame once with the then-frozen tokenizer and serves the policy's windows
  (H + 1 steps, pads at episode ends); ``train_world_model`` runs the world-model loss on them and
  ``train_actor_critic`` the actor-critic loss (imagination + behaviour cloning, directive relabeling)
  of ``LIMTPolicy._actor_critic_loss``, so the objective is the policy's own.

Used by bench/offline_learning.py (``--tok-extra-steps``, ``--wm-extra-steps``, ``--ac-extra-steps``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from .configuration_limt import IMAGE_KEY, SCENE_KEY, STATE_KEY, TASK_ID_KEY
from .modeling_limt import REWARD_KEY, LIMTPolicy


def _log_line(tag: str, step: int, steps: int, m: dict, keys: tuple[str, ...]) -> None:
    vals = " ".join(f"{k} {m[k]:.4f}" for k in keys if k in m)
    print(f"[{tag}] step {step}/{steps} {vals} ({m['elapsed_s']} s)", flush=True)


@dataclass
class FrameCache:
    images: torch.Tensor  # (N, 3, S, S) uint8
    state: torch.Tensor  # (N, 7) raw

    @classmethod
    @torch.no_grad()
    def build(cls, root, repo_id: str | None = None, chunk: int = 512) -> "FrameCache":
        """Every frame of the dataset at ``root`` (e.g. a record-play ``-play`` dataset), decoded once."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from tqdm.auto import tqdm

        ds = LeRobotDataset(repo_id or f"local/{root.name}", root=root, video_backend="pyav")
        cols = ds.hf_dataset.select_columns([IMAGE_KEY, STATE_KEY])
        images, states = [], []
        for a in tqdm(range(0, len(cols), chunk), desc="decoding frames", leave=False):
            part = cols[a : a + chunk]
            img = torch.stack(part[IMAGE_KEY])
            if img.dtype != torch.uint8:
                img = (img.clamp(0, 1) * 255).round().to(torch.uint8)
            images.append(img)
            states.append(torch.stack(part[STATE_KEY]).float())
        return cls(torch.cat(images), torch.cat(states))


def train_tokenizer(policy: LIMTPolicy, frames: FrameCache, steps: int, batch_size: int | None = None,
                    lr: float | None = None, seed: int = 0, log_every: int = 100, final_lr_fraction: float = 1.0
                    ) -> list[dict]:
    """``steps`` tokenizer updates on random cached frames, with the policy's own tokenizer loss. With
    ``final_lr_fraction`` < 1 the learning rate follows a cosine from ``lr`` down to that fraction of it
    (reconstruction plateaus at a constant rate; the decay settles it)."""
    c = policy.config
    gen = torch.Generator().manual_seed(seed)
    tok = policy.tokenizer
    if c.foreground_weight != 1.0 and not bool(tok.has_background):
        tok.set_background(frames.images[torch.randperm(len(frames.images), generator=gen)[:512]].float() / 255)
    lr0 = lr or c.tokenizer_lr
    opt = torch.optim.Adam(tok.parameters(), lr=lr0, betas=tuple(c.adam_betas))
    bs = batch_size or c.tokenizer_batch_size
    n = frames.images.shape[0]
    sample = frames.images[torch.randperm(n, generator=gen)[:1024]].float() / 255
    mean_l1 = float((sample - sample.mean(0, keepdim=True)).abs().mean())  # the predict-the-mean-image baseline
    tok.train()
    log, t0 = [], time.time()
    for step in range(1, steps + 1):
        frac = final_lr_fraction + (1 - final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * (step - 1) / max(1, steps - 1)))
        for g in opt.param_groups:
            g["lr"] = lr0 * frac
        idx = torch.randint(n, (bs,), generator=gen)
        img = frames.images[idx].float() / 255
        pro = policy.normalize_proprio(frames.state[idx])
        use_lpips = c.perceptual_weight > 0 and step % max(1, c.perceptual_every) == 0
        loss, m = tok.compute_loss(img, pro, policy.lpips if use_lpips else None)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"tokenizer loss became {loss.item()} at cached-frame step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(tok.parameters(), c.max_grad_norm)
        opt.step()
        if step % log_every == 0 or step == steps:
            m = {"step": step, "elapsed_s": round(time.time() - t0, 1), **{k: round(float(v), 5) for k, v in m.items()},
                 "l1_ratio_to_mean_image": round(float(m["image_l1"]) / max(mean_l1, 1e-9), 4)}
            log.append(m)
            _log_line("frame_cache", step, steps, m, ("image_l1", "l1_ratio_to_mean_image", "foreground_l1",
                                                      "perceptual", "image_codes_alive"))
    tok.eval()
    return log


@dataclass
class TokenCache:
    tokens: torch.Tensor  # (N, K) long
    state: torch.Tensor  # (N, 7) raw
    actions: torch.Tensor  # (N, 7)
    rewards: torch.Tensor  # (N,)
    lang: torch.Tensor  # (N, lang_dim) world-model instruction embedding of the frame's episode
    episode_end: np.ndarray  # (N,) exclusive end index of each frame's episode
    task_ids: torch.Tensor | None = None  # (N,) canonical task id of the frame's episode
    texts: list[str] | None = None  # (N,) the frame's instruction
    scene: torch.Tensor | None = None  # (N, S) recorded scene state, when the dataset has it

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
        tokens, states, actions, rewards, texts, task_ids, scenes = [], [], [], [], [], [], []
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
            if SCENE_KEY in items[0]:
                scenes.append(torch.stack([it[SCENE_KEY] for it in items]).float())
            if TASK_ID_KEY in items[0]:
                task_ids += [int(it[TASK_ID_KEY].reshape(-1)[0]) for it in items]
        uniq = sorted(set(texts))
        emb = policy.embed_instructions(uniq)
        lang = emb[torch.tensor([uniq.index(t) for t in texts])]
        return cls(torch.cat(tokens), torch.cat(states), torch.cat(actions), torch.cat(rewards), lang, ends,
                   torch.tensor(task_ids) if task_ids else None, texts, torch.cat(scenes) if scenes else None)

    def scene_windows(self, starts: np.ndarray, horizon: int) -> torch.Tensor | None:
        if self.scene is None:
            return None
        raw = starts[:, None] + np.arange(horizon + 1)[None]
        return self.scene[torch.as_tensor(np.minimum(raw, self.episode_end[starts][:, None] - 1))]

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
            _log_line("token_cache", step, steps, m, ("token_acc", "copy_acc", "changed_acc", "reward_mse", "proprio_mse"))
    wm.eval()
    return log


def train_actor_critic(policy: LIMTPolicy, cache: TokenCache, steps: int, batch_size: int | None = None,
                       lr: float | None = None, seed: int = 0, log_every: int = 50) -> list[dict]:
    """``steps`` actor-critic updates from cached windows (tokenizer and world model frozen), with the
    policy's own loss: imagination from uniform start states, directive relabeling, behaviour cloning."""
    c = policy.config
    if cache.texts is None:
        raise ValueError("the token cache has no instructions; rebuild it with TokenCache.build")
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    ac = policy.actor_critic
    params = policy.actor_critic_parameters()
    opt = torch.optim.Adam(params, lr=lr or c.ac_lr, betas=tuple(c.adam_betas))
    policy.world_model.eval()
    policy.tokenizer.eval()
    bs = batch_size or c.ac_batch_size
    log, t0, n = [], time.time(), cache.tokens.shape[0]
    for step in range(1, steps + 1):
        starts = rng.integers(0, n, size=bs)
        tok, st, act, rew, valid, _ = cache.windows(starts, c.horizon)
        batch = {"task": [cache.texts[i] for i in starts], "action": act}
        if cache.task_ids is not None:
            batch[TASK_ID_KEY] = cache.task_ids[torch.as_tensor(starts)][:, None]
        scene = cache.scene_windows(starts, c.horizon)
        if scene is not None:
            batch[SCENE_KEY] = scene
        metrics: dict = {}
        loss = policy._actor_critic_loss(batch, None, st, policy.normalize_proprio(st), valid, metrics, tokens=tok)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"actor-critic loss became {loss.item()} at cached-token step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, c.max_grad_norm)
        opt.step()
        ac.after_update()
        if step % log_every == 0 or step == steps:
            m = {"step": step, "elapsed_s": round(time.time() - t0, 1), **{k: round(float(v), 4) for k, v in metrics.items()}}
            log.append(m)
            _log_line("token_cache", step, steps, m, tuple(k for k in m if k.startswith("ac_"))[:6])
    return log


# ------------------------------------------------------------------------------------------------ command
STAGE_ORDER = ("tokenizer", "world_model", "actor_critic")


def _save_stage(policy: LIMTPolicy, src: "Path", dst: "Path") -> None:
    """``dst``: the checkpoint ``src`` with this policy's weights and config (processors kept), written
    next to it and renamed into place, so ``dst`` exists only complete."""
    import os
    import shutil
    from pathlib import Path

    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("model.safetensors", "config.json"))
    policy.save_pretrained(tmp)
    if dst.exists():
        shutil.rmtree(dst)
    os.replace(tmp, dst)


def train_from_caches(policy_path, dataset, out, tokenizer_steps: int = 0, world_model_steps: int = 0,
                      actor_critic_steps: int = 0, frames=None, tokenizer_batch_size: int = 16,
                      tokenizer_final_lr_fraction: float = 0.1, world_model_batch_size: int = 32,
                      actor_critic_batch_size: int | None = None, reset_actor_critic: bool = True,
                      seed: int = 0) -> "Path":
    """Continue a lerobot-train checkpoint with the cached stages, in order: tokenizer (on the decoded frames
    of ``frames``, default ``dataset`` + ``-play`` when it exists), world model and actor-critic (on the
    tokens of ``dataset``; a fresh actor-critic and scene probe unless ``reset_actor_critic`` is False).
    Each finished stage is saved under ``out/stages/<stage>`` and skipped when the command is rerun;
    the result is ``out/pretrained_model`` (a LeRobot checkpoint: ``--policy.path`` of train-online / eval).
    ``out/cached_train.json`` records each stage's steps, seconds and logged metrics."""
    import json
    from pathlib import Path

    out, dataset = Path(out), Path(dataset)
    steps = {"tokenizer": tokenizer_steps, "world_model": world_model_steps, "actor_critic": actor_critic_steps}
    if min(steps.values()) < 0:
        raise ValueError(f"stage steps must be >= 0, got {steps}")
    if not (dataset / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"--dataset {dataset} is not a LeRobot dataset (no meta/info.json)")
    frames = Path(frames) if frames else dataset.with_name(dataset.name + "-play")
    if not (frames / "meta" / "info.json").is_file():
        frames = dataset
    (out / "stages").mkdir(parents=True, exist_ok=True)
    record_path = out / "cached_train.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {"source": str(policy_path), "stages": {}}
    src = Path(policy_path)
    todo = [s for s in STAGE_ORDER if steps[s] > 0]
    done = []  # the finished prefix of the stages (same steps, same source): resumed after it
    for s in todo:
        prev = record["stages"].get(s)
        if (record.get("source") == str(policy_path) and prev and prev.get("steps") == steps[s]
                and (out / "stages" / s / "model.safetensors").is_file()):
            done.append(s)
            src = out / "stages" / s
        else:
            break
    record = {"source": str(policy_path), "stages": {s: record["stages"][s] for s in done}}
    policy = LIMTPolicy.from_pretrained(src)
    policy.eval()
    cache = None
    for stage in todo:
        if stage in done:
            print(f"[cached] {stage}: done earlier, skipped", flush=True)
            continue
        torch.manual_seed(seed)
        t0 = time.time()
        if stage == "tokenizer":
            log = train_tokenizer(policy, FrameCache.build(frames), steps[stage], batch_size=tokenizer_batch_size,
                                  seed=seed, final_lr_fraction=tokenizer_final_lr_fraction)
        else:
            if cache is None:
                cache = TokenCache.build(policy, dataset)
            if stage == "world_model":
                log = train_world_model(policy, cache, steps[stage], batch_size=world_model_batch_size, seed=seed)
            else:
                if reset_actor_critic:
                    stats = None if cache.scene is None else {"mean": cache.scene.mean(0), "std": cache.scene.std(0)}
                    policy.reset_actor_critic(scene_stats=stats)
                log = train_actor_critic(policy, cache, steps[stage], batch_size=actor_critic_batch_size, seed=seed)
        _save_stage(policy, src, out / "stages" / stage)
        src = out / "stages" / stage
        record["stages"][stage] = {"steps": steps[stage], "seconds": round(time.time() - t0, 1), "log": log}
        record_path.write_text(json.dumps(record, indent=2))
    _save_stage(policy, src, out / "pretrained_model")
    return out / "pretrained_model"


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="limt-cached-train",
        description="Continue a LIMT lerobot-train checkpoint with the cached tokenizer / world-model / "
                    "actor-critic stages (CPU budgets); writes OUT/pretrained_model. Reruns skip finished stages.")
    ap.add_argument("--policy-path", required=True, help="a LIMT checkpoint (.../checkpoints/last/pretrained_model)")
    ap.add_argument("--dataset", required=True, help="the annotated play dataset the checkpoint was trained on")
    ap.add_argument("--frames", default=None, help="dataset whose frames train the tokenizer (default: DATASET-play)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--tokenizer-steps", type=int, default=0)
    ap.add_argument("--tokenizer-batch-size", type=int, default=16)
    ap.add_argument("--tokenizer-final-lr-fraction", type=float, default=0.1)
    ap.add_argument("--world-model-steps", type=int, default=0)
    ap.add_argument("--world-model-batch-size", type=int, default=32)
    ap.add_argument("--actor-critic-steps", type=int, default=0)
    ap.add_argument("--actor-critic-batch-size", type=int, default=None)
    ap.add_argument("--keep-actor-critic", action="store_true", help="continue the checkpoint's actor-critic")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    path = train_from_caches(a.policy_path, a.dataset, a.out, a.tokenizer_steps, a.world_model_steps,
                             a.actor_critic_steps, frames=a.frames, tokenizer_batch_size=a.tokenizer_batch_size,
                             tokenizer_final_lr_fraction=a.tokenizer_final_lr_fraction,
                             world_model_batch_size=a.world_model_batch_size,
                             actor_critic_batch_size=a.actor_critic_batch_size,
                             reset_actor_critic=not a.keep_actor_critic, seed=a.seed)
    print(f"[cached] wrote {path}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
