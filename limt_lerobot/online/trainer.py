"""The online phase (the paper's Algorithm 1, last stage): ``limt train-online``, an ``OnlineTrainer`` handed its
learner, envs, buffer and sampler, with one method per step of an epoch (collect, train, evaluate, checkpoint).

Each epoch e = 1 .. ``epochs``:

1. **collect**: ``n_rollout`` rollouts of T = ``episode_steps`` steps, spread evenly over the target tasks
   (the remainder rotates with the epoch), vectorised (``envs_per_task`` sub-envs per task, all tasks
   stepped in lockstep with one policy call), with the *training* instructions, the policy sampling its
   actions; appended to the online buffer (``OUTPUT/online_buffer``, capped at ``n_max`` episodes);
2. **train**: ``steps_per_epoch`` updates on batches from the mixture of the offline (filtered) dataset and
   the buffer (``p_online = p_max |D_online| / n_max``, quarter-prioritised online episodes), with
   ``policy.config.online = True`` (LIMT: tokenizer, world model and actor-critic jointly), Adam with the
   policy's per-module learning rates, gradients clipped at the policy's ``max_grad_norm``, ``policy.update()``
   after every step (LIMT refreshes its target critic every ``critic_update_interval`` updates);
3. **evaluate** with the *validation* instructions: ``eval_episodes`` rollouts per task from fixed start
   states (the same every epoch), per-task and multi-task success;
4. **checkpoint**: ``OUTPUT/checkpoints/<step>/{pretrained_model, training_state}`` in LeRobot's layout
   (``policy.save_pretrained``, the processors, ``save_training_state``: optimizer, rng, step) plus
   ``training_state/loop_state.json`` (epoch, metrics history), renamed into place atomically, then the
   ``last`` link; then ``OUTPUT/metrics.json`` (the history) and ``OUTPUT/success_curves.png``.

Before epoch 1 the pretrained policy and a random policy are evaluated the same way (epoch 0 and the
baseline) and checkpoint 0 is written, so a resumed run always starts from a checkpoint.

**Resume** (``--resume true`` with the same ``--output_dir``): the policy, optimizer, rng and history come
from the last complete checkpoint; the buffer is reopened as it is on disk. A kill therefore loses at most
the epoch in progress: if its rollouts had reached the buffer (its newest chunk is tagged with the epoch),
they are kept and not collected again; the training steps of that epoch are redone from the checkpoint.
``OUTPUT/progress.json`` says what the run is doing (epoch, phase, step).

**Learners** (``limt_lerobot.online.learner``). The trainer trains any LeRobot policy through a small ``Learner`` (``update(batch)``, ``act(batch)``
and ``actor(env_cfg)`` for rollouts, ``save(ckpt_dir, step)`` / ``load(ckpt_dir)``):
the default one runs the policy's ``forward`` loss with one Adam over ``get_optim_params()`` (the policy
preset's learning rates), clips gradients at the preset's norm and calls ``policy.update()`` after every step,
which is LIMT's training and also that of the baselines in the ``lerobot_policy_limt`` plugin (MT-SAC, MBRL-ST,
LC-BC). A policy may bring its own learner (``policy.make_learner(policy_cfg)``). Its config may set
``uses_online_data = False`` (LC-BC: nothing is collected, the updates use the offline dataset only) and
``online_ratio`` (MT-SAC: a fixed online share of each batch once the buffer holds episodes, instead of
``p_online``).

Everything is read through LeRobot's registries: the policy (``PreTrainedConfig`` / ``get_policy_class``,
after ``register_third_party_plugins``), its processors, the env (``EnvConfig.create_envs``), the
dataset (``LeRobotDataset`` with ``resolve_delta_timestamps``); ``limt_lerobot`` never imports the plugin.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path

import numpy as np

from limt_lerobot.data.keys import IMAGE_KEY
from limt_lerobot.factory import without_dataset_steps
from limt_lerobot.io import atomic_write_json
from limt_lerobot.online.buffer import OnlineBuffer
from limt_lerobot.online.buffer_chunk import OnlineEpisode
from limt_lerobot.online.checkpoints import (
    prune_checkpoints,
    read_loop_state,
    save_checkpoint,
)
from limt_lerobot.online.config import (
    Resolved,
    TrainOnlineConfig,
    log,
    require_one_process,
)
from limt_lerobot.online.learner import Learner, make_learner, make_sampler
from limt_lerobot.online.run_start import BUFFER_DIR, find_run_start
from limt_lerobot.online.sampling import open_offline_dataset, with_sampler_keys
from limt_lerobot.online.tracking import RunTracker, epoch_values, eval_values

METRICS_FILE = "metrics.json"
CURVES_FILE = "success_curves.png"
PROGRESS_FILE = "progress.json"
EVAL_SEED_OFFSET = 1_000_000_000
ROLLOUT_SEED_STRIDE = 1_000_000


class OnlineTrainer:
    """One online run in ``out``: ``run()`` does epoch 0 (when fresh) and every epoch not yet checkpointed.

    Built by :meth:`from_config` (policy, learner, buffer and sampler, resumed from the last complete
    checkpoint); the envs open in ``run`` and close when it ends.
    """

    def __init__(
        self,
        cfg: TrainOnlineConfig,
        res: Resolved,
        out: Path,
        learner: Learner,
        preprocessor,
        postprocessor,
        buffer: OnlineBuffer,
        sampler,
        state: dict | None,
        step: int,
        doc_config: dict,
    ):
        self.cfg, self.res, self.out = cfg, res, out
        self.learner, self.policy = learner, learner.policy
        self.preprocessor, self.postprocessor = preprocessor, postprocessor  # saved with each checkpoint
        self.sampler_preprocessor = without_dataset_steps(preprocessor)  # the sampler brings its own windows
        self.buffer, self.sampler = buffer, sampler
        self.state, self.step, self.doc_config = state, step, doc_config
        self.history: list[dict] = list(state["history"]) if state else []
        self.baseline = state.get("random_baseline") if state else None
        self.train_envs = self.eval_envs = None
        self.collector = self.evaluator = None
        self.eval_seed = cfg.seed + EVAL_SEED_OFFSET
        self.tracker = RunTracker()  # opened in run(): W&B with --wandb.enable=true, else nothing
        self.env_steps = sum(int((h.get("times") or {}).get("rollout_env_steps", 0)) for h in self.history)

    # ------------------------------------------------------------ set-up
    @classmethod
    def from_config(cls, cfg: TrainOnlineConfig) -> "OnlineTrainer":
        """Check the config, find where to start (a fresh run or the last complete checkpoint), load the policy,
        its processors and learner, reopen the buffer and build the sampler."""
        from lerobot.utils.random_utils import set_seed

        from limt_lerobot.factory import load_policy, make_policy_processors

        start = find_run_start(cfg)
        out, ckpt, policy_cfg, res = start.out, start.checkpoint, start.policy_cfg, start.res

        state = read_loop_state(ckpt) if ckpt is not None else None
        set_seed(cfg.seed)
        policy = load_policy(start.policy_path, config=policy_cfg)
        preprocessor, postprocessor = make_policy_processors(policy)
        learner = make_learner(policy, policy_cfg)
        if cfg.scheduler is not None:
            learner.set_scheduler(cfg.scheduler, cfg.epochs * res.steps_per_epoch)
        step = 0
        if ckpt is not None:
            step = learner.load(ckpt)  # optimizer and rng state
            log.info("resuming from %s: epoch %d, step %d", ckpt, state["epoch"], step)

        offline = open_offline_dataset(
            cfg.dataset.root, policy_cfg, cfg.dataset.repo_id, cfg.dataset.video_backend
        )
        image_size = (
            int(offline.meta.features[IMAGE_KEY]["shape"][0]) if IMAGE_KEY in offline.meta.features else 64
        )
        buffer = OnlineBuffer(
            out / BUFFER_DIR,
            res.n_max,
            image_size=image_size,
            geometry=getattr(cfg.env, "reward_geometry", None),
        )
        sampler = make_sampler(
            offline,
            buffer,
            policy_cfg,
            res.p_max,
            cfg.seed + 7 + step,
            learner.online_ratio,
            in_memory=start.in_memory,
        )
        doc_config = {
            "resolved": dataclasses.asdict(res),
            "policy_path": str(cfg.policy.pretrained_path)
            if cfg.policy is not None and cfg.policy.pretrained_path
            else str(start.policy_path),
            "policy_type": policy_cfg.type,
            "dataset": str(cfg.dataset.root),
            "seed": cfg.seed,
            "uses_online_data": learner.uses_online_data,
            "online_ratio": learner.online_ratio,
        }
        return cls(
            cfg, res, out, learner, preprocessor, postprocessor, buffer, sampler, state, step, doc_config
        )

    def open_envs(self) -> None:
        """The collection envs (training instructions) and, with ``eval_episodes``, the evaluation envs
        (held-out instructions), with the actors that drive them."""
        from limt_lerobot.evaluation.rollouts import TaskEnvs, split_counts

        cfg, res = self.cfg, self.res
        per_task_max = max(split_counts(res.n_rollout, len(res.tasks)))
        self.train_envs = TaskEnvs(
            cfg.env,
            res.tasks,
            max(1, min(cfg.envs_per_task, per_task_max)),
            split="train",
            max_steps=res.episode_steps,
            use_async_envs=cfg.use_async_envs,
        )
        if cfg.eval_episodes > 0:
            self.eval_envs = TaskEnvs(
                cfg.env,
                res.tasks,
                min(cfg.eval_envs_per_task or cfg.envs_per_task, cfg.eval_episodes),
                split=cfg.eval_instructions,
                max_steps=res.eval_steps,
                use_async_envs=cfg.use_async_envs,
            )
        self.collector = self.learner.actor(
            self.train_envs.env_cfg, self.preprocessor, self.postprocessor, sample=cfg.rollout_sampling
        )
        self.evaluator = self.learner.actor(
            (self.eval_envs or self.train_envs).env_cfg, self.preprocessor, self.postprocessor
        )

    def close(self) -> None:
        for envs in (self.train_envs, self.eval_envs):
            if envs is not None:
                envs.close()
        self.train_envs = self.eval_envs = None

    # ------------------------------------------------------------ the run
    def run(self) -> dict:
        """Run (or resume) the online phase; returns the metrics document written to ``OUTPUT/metrics.json``."""
        import torch

        threads_before = torch.get_num_threads()
        if self.cfg.torch_threads > 0:
            torch.set_num_threads(self.cfg.torch_threads)
        try:
            self.tracker = RunTracker.open(
                self.cfg.wandb,
                self.out,
                self.cfg.job_name or f"{self.doc_config['policy_type']}-online-seed{self.cfg.seed}",
                config=self.doc_config,
                group=self.cfg.wandb_group,
                tags=[
                    f"policy:{self.doc_config['policy_type']}",
                    f"seed:{self.cfg.seed}",
                    "limt:train-online",
                ],
            )
            self.open_envs()
            if self.state is None:
                self.start()
            else:
                self.write_metrics()  # the history as of the checkpoint (drops what an interrupted epoch wrote)
            start_epoch = (self.state["epoch"] + 1) if self.state else 1
            for epoch in range(start_epoch, self.cfg.epochs + 1):
                self.run_epoch(epoch)
            self.progress(epoch=self.cfg.epochs, phase="done", step=self.step)
            return self.metrics_doc()
        finally:
            self.close()
            self.tracker.finish()
            torch.set_num_threads(threads_before)

    def start(self) -> None:
        """Epoch 0 of a fresh run: the pretrained policy (and the random baseline) evaluated, checkpoint 0."""
        from limt_lerobot.evaluation.rollouts import RandomActor

        cfg = self.cfg
        self.progress(epoch=0, phase="eval", step=self.step)
        entry = {"epoch": 0, "step": 0, "buffer_episodes": 0, "p_online": 0.0}
        if cfg.eval_at_start and self.eval_envs is not None:
            entry["eval"] = self.evaluate(self.evaluator, "eval epoch 0 (pretrained)")
            log.info(
                "epoch 0 (pretrained): multi-task success %.3f %s",
                entry["eval"]["multi_task"],
                _fmt(entry["eval"]["per_task"]),
            )
        if cfg.random_baseline and self.eval_envs is not None:
            self.baseline = self.evaluate(RandomActor(cfg.seed), "eval random policy")
            log.info(
                "random policy: multi-task success %.3f %s",
                self.baseline["multi_task"],
                _fmt(self.baseline["per_task"]),
            )
        self.history.append(entry)
        self.tracker.log({**eval_values(entry.get("eval")), "env_steps": 0, "p_online": 0.0}, step=0)
        self.checkpoint(0)

    def run_epoch(self, epoch: int) -> dict:
        """collect -> train -> evaluate -> checkpoint; returns the epoch's history entry."""
        times: dict = {}
        rollout_success = self.collect(epoch, times)
        rows, n_online = self.train(epoch, times)
        self.progress(epoch=epoch, phase="eval", step=self.step)
        t0 = time.perf_counter()
        ev = self.evaluate(self.evaluator, f"eval epoch {epoch}")
        times["eval_s"] = time.perf_counter() - t0
        entry = {
            "epoch": epoch,
            "step": self.step,
            "buffer_episodes": self.buffer.num_episodes,
            "p_online": self.sampler.p_online,
            "online_sample_share": n_online / max(1, len(rows) * self.res.batch_size),
            "rollout_success": rollout_success,
            "train": _mean_metrics(rows),
            "eval": ev,
            "times": times,
        }
        self.history.append(entry)
        self.env_steps += int(times.get("rollout_env_steps", 0))
        self.tracker.log(epoch_values(entry, self.env_steps), step=self.step)
        log.info(
            "epoch %d: multi-task success %s %s | buffer %d, p_online %.3f, loss %.4f, %.2fs/update",
            epoch,
            "n/a" if ev is None else f"{ev['multi_task']:.3f}",
            "" if ev is None else _fmt(ev["per_task"]),
            self.buffer.num_episodes,
            self.sampler.p_online,
            entry["train"].get("loss", float("nan")),
            times["update_s"],
        )
        self.checkpoint(epoch)
        return entry

    # ------------------------------------------------------------ the steps of an epoch
    def collect(self, epoch: int, times: dict) -> dict | None:
        """``n_rollout`` rollouts with the training instructions into the buffer; per-task rollout success. An
        epoch whose rollouts reached the buffer before an interruption keeps them."""
        from limt_lerobot.evaluation.rollouts import run_rollouts, split_counts

        res = self.res
        t0 = time.perf_counter()
        tag = self.buffer.latest_tag() or {}
        rollout_success = None
        if not self.learner.uses_online_data:
            pass  # the method learns from the offline dataset only (LC-BC): nothing to collect
        elif tag.get("epoch") == epoch:
            log.info(
                "epoch %d: its %d rollouts reached the buffer before the interruption; keeping them",
                epoch,
                self.buffer.chunks()[-1].num_episodes,
            )
            chunk = self.buffer.chunks()[-1]
            times["rollout_env_steps"] = int(sum(chunk.lengths))  # kept rollouts count to the budget
            rollout_success = _success_by_task(chunk.tasks, chunk.successes)
        else:
            self.progress(epoch=epoch, phase="collect", step=self.step)
            counts = split_counts(res.n_rollout, len(res.tasks), offset=epoch - 1)
            rollouts = run_rollouts(
                self.train_envs,
                self.collector,
                counts,
                res.episode_steps,
                self.cfg.seed + ROLLOUT_SEED_STRIDE * epoch,
                record=True,
                progress=self.cfg.progress,
                desc=f"collect epoch {epoch}",
            )
            times["rollout_env_steps"] = int(sum(r.steps for r in rollouts))
            times["collect_s"] = time.perf_counter() - t0
            t1 = time.perf_counter()
            self.buffer.append(
                [OnlineEpisode.from_rollout(r, epoch=epoch, success_step=r.success_step) for r in rollouts],
                tag={"epoch": epoch, "step": self.step},
            )
            times["write_s"] = time.perf_counter() - t1
            rollout_success = _success_by_task([r.task for r in rollouts], [r.success for r in rollouts])
        self.sampler.refresh()
        return rollout_success

    def train(self, epoch: int, times: dict) -> tuple[list[dict], int]:
        """``steps_per_epoch`` updates on mixture batches; the per-update metrics and the online samples drawn."""
        cfg, res = self.cfg, self.res
        self.progress(epoch=epoch, phase="train", step=self.step, epoch_step=0)
        t0 = time.perf_counter()
        rows, n_online = [], 0
        bar = None
        if cfg.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=res.steps_per_epoch, desc=f"train epoch {epoch}", unit="update", leave=False)
        for i in range(res.steps_per_epoch):
            raw = self.sampler.sample(res.batch_size)
            batch = with_sampler_keys(self.sampler_preprocessor(raw), raw)
            n_online += self.sampler.last_online
            row = self.learner.update(batch)
            self.step += 1
            rows.append(row)
            self.tracker.log({f"train/{k}": v for k, v in row.items()}, step=self.step)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{row['loss']:.3f}")
            if cfg.log_freq and (i + 1) % cfg.log_freq == 0:
                self.progress(epoch=epoch, phase="train", step=self.step, epoch_step=i + 1)
                log.info("epoch %d update %d/%d: loss %.4f", epoch, i + 1, res.steps_per_epoch, row["loss"])
        if bar is not None:
            bar.close()
        times["train_s"] = time.perf_counter() - t0
        times["update_s"] = times["train_s"] / max(1, res.steps_per_epoch)
        return rows, n_online

    def evaluate(self, actor, desc: str) -> dict | None:
        """``eval_episodes`` rollouts per task with the held-out instructions from the run's fixed start states
        (None without evaluation envs)."""
        from limt_lerobot.evaluation.rollouts import evaluate

        if self.eval_envs is None:
            return None
        r = evaluate(
            actor,
            self.eval_envs,
            self.cfg.eval_episodes,
            self.res.eval_steps,
            self.eval_seed,
            progress=self.cfg.progress,
            desc=desc,
        )
        return r.as_dict()

    def checkpoint(self, epoch: int) -> Path:
        """``checkpoints/<step>`` with the loop state, then the metrics files."""
        self.progress(epoch=epoch, phase="checkpoint", step=self.step)
        path = save_checkpoint(
            self.out,
            self.step,
            self.policy,
            self.learner.optimizer,
            self.preprocessor,
            self.postprocessor,
            {"epoch": epoch, "step": self.step, "history": self.history, "random_baseline": self.baseline},
            self.cfg,
            learner=self.learner,
        )
        if epoch > 0:
            prune_checkpoints(self.out, self.cfg.keep_checkpoints)
        self.write_metrics()
        return path

    # ------------------------------------------------------------ files
    def metrics_doc(self) -> dict:
        return {"config": self.doc_config, "random_baseline": self.baseline, "history": self.history}

    def write_metrics(self) -> dict:
        from limt_lerobot.evaluation.viz import plot_success_curves

        doc = self.metrics_doc()
        atomic_write_json(self.out / METRICS_FILE, doc)
        try:
            plot_success_curves(self.history, self.out / CURVES_FILE, baseline=self.baseline)
        except Exception as exc:  # noqa: BLE001 - a plot must never stop training
            log.warning("could not plot the success curves (%s: %s)", type(exc).__name__, exc)
        return doc

    def progress(self, **state) -> None:
        """``OUTPUT/progress.json``: what the run is doing (epoch, phase, step)."""
        atomic_write_json(self.out / PROGRESS_FILE, {"time": time.time(), "pid": os.getpid(), **state})


def train_online(cfg: TrainOnlineConfig) -> dict:
    """Run (or resume) the online phase of ``cfg`` in this one process (``require_one_process``); returns the
    metrics document (``OUTPUT/metrics.json``)."""
    require_one_process()
    return OnlineTrainer.from_config(cfg).run()


def _mean_metrics(rows: list[dict]) -> dict:
    keys = sorted({k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and math.isfinite(v)})
    return {k: float(np.mean([r[k] for r in rows if k in r and math.isfinite(r[k])])) for k in keys}


def _success_by_task(tasks, successes) -> dict:
    out: dict[str, list[bool]] = {}
    for t, s in zip(tasks, successes):
        out.setdefault(t, []).append(bool(s))
    return {t: float(np.mean(v)) for t, v in out.items()}


def _fmt(per_task: dict) -> str:
    return "(" + ", ".join(f"{t} {v:.2f}" for t, v in per_task.items()) + ")"
