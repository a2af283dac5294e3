"""Runs an experiment's methods x seeds, each as resumable phases: start checkpoint, online phase, record.

For every seed, then every method (so that a partial experiment already compares all methods on seed 0). The
online phase is ``limt train-online`` in-process with the experiment's budget; the record is
``results_dir/<method>/seed<k>.json``, written atomically, which a rerun takes as done.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from limt_lerobot.io import atomic_write_json
from limt_lerobot.runs.experiment import report
from limt_lerobot.runs.experiment.data import data_fingerprint, record_data
from limt_lerobot.runs.experiment.resolve import Experiment, Method
from limt_lerobot.runs.experiment.starts import PRETRAIN_DONE, check_dataset, read_json, start_checkpoint
from limt_lerobot.runs.phases import Phase, PhaseRunner, code_version, environment, fingerprint

log = logging.getLogger("limt.experiment")

RUN_STATE = "run_state.json"


def lr_schedule(name: str | None):
    """The online phase's learning-rate schedule, the same for every method: None (constant) or "cosine"
    (from each optimiser's rate to zero over the run's updates)."""
    if name in (None, "constant"):
        return None
    if name == "cosine":
        from lerobot.optim.schedulers import LRSchedulerConfig

        return LRSchedulerConfig.get_choice_class("cosine_annealing_with_warmup")(num_warmup_steps=0)
    raise ValueError(f"budget.lr_schedule must be 'constant' or 'cosine', got {name!r}")


def env_config(exp: Experiment):
    """The experiment's env as a LeRobot ``EnvConfig`` (its registries loaded)."""
    from lerobot.envs.configs import EnvConfig

    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()  # the env and policy registries (limt_playtable, limt, the baselines)
    fields = dict(exp.env)
    return EnvConfig.get_choice_class(fields.pop("type", "limt_playtable"))(**fields)


def policy_flags(fields: dict, prefix: str = "") -> list[str]:
    """Nested policy fields as ``--a.b=value`` flags (what ``--policy.*`` on train-online's command line gives)."""
    flags = []
    for k, v in fields.items():
        if isinstance(v, dict):
            flags += policy_flags(v, f"{prefix}{k}.")
        else:
            flags.append(f"--{prefix}{k}={v if isinstance(v, str) else json.dumps(v)}")
    return flags


def final_checkpoint(exp: Experiment, method: Method, seed: int) -> Path:
    return exp.run_dir(method, seed) / "online" / "checkpoints" / "last" / "pretrained_model"


class Runner:
    """Runs an experiment's methods x seeds (resumable) and writes its results."""

    def __init__(self, exp: Experiment, wandb=None):
        self.exp = exp
        self.wandb = wandb  # LeRobot's WandBConfig: each run's online phase and final evaluation logged there

    def online(self, method: Method, seed: int, start: Path, random_baseline: bool) -> dict:
        from limt_lerobot.factory import load_policy_config
        from limt_lerobot.online.config import OfflineDatasetConfig, TrainOnlineConfig
        from limt_lerobot.online.trainer import train_online

        exp = self.exp
        # the budget's fields are train-online's own; one left unset takes its default there
        loop = {k: v for k, v in exp.budget.items() if k != "lr_schedule"}
        cfg = TrainOnlineConfig(
            env=env_config(exp),
            dataset=OfflineDatasetConfig(root=str(exp.filtered)),
            policy=load_policy_config(start, cli_overrides=policy_flags(method.online_overrides)),
            output_dir=exp.run_dir(method, seed) / "online",
            resume=True,
            seed=int(seed),
            tasks=list(exp.tasks),
            scheduler=lr_schedule(exp.budget.get("lr_schedule")),
            random_baseline=random_baseline,
            **loop,
            **dataclasses.asdict(exp.run),
        )
        if self.wandb is not None:
            cfg.wandb = self.wandb
            cfg.job_name, cfg.wandb_group = f"{exp.name}/{method.name}/seed{seed}", exp.name
        return train_online(cfg)

    def fingerprints(self, method: Method, seed: int, random_baseline: bool) -> tuple[str, str, str]:
        """Fingerprints of the run's pretrain, online and record phases (what each one's result depends on)."""

        def spec(m: Method) -> dict:
            # a field left at its default stays out, so that runs recorded before it existed keep their
            # fingerprints; the note is a description, not a setting
            return {
                k: str(v) if isinstance(v, Path) else v
                for k, v in vars(m).items()
                if k != "note" and not (k in ("share_from", "share", "online_overrides") and not v)
            }

        fp_pre = fingerprint(
            "pretrain",
            spec(method),
            seed,
            str(self.exp.offline),
            str(self.exp.filtered),
            spec(self.exp.method(method.tokenizer_from)) if method.tokenizer_from else None,
            *([spec(self.exp.method(method.share_from))] if method.share_from else []),
            *([data] if (data := data_fingerprint(self.exp)) else []),
        )
        fp_online = fingerprint(
            "online", fp_pre, self.exp.budget, list(self.exp.tasks), self.exp.env, random_baseline
        )
        return fp_pre, fp_online, fingerprint("done", fp_online, list(self.exp.eval_sets))

    def phases(self, method: Method, seed: int, random_baseline: bool) -> tuple[PhaseRunner, list[Phase]]:
        """One run as resumable phases (``RUN/run_state.json``): pretrain (or initialise), online, record."""
        from limt_lerobot.online.checkpoints import find_last_checkpoint, read_loop_state

        exp = self.exp
        run_dir = exp.run_dir(method, seed)
        runner = PhaseRunner(
            run_dir / RUN_STATE,
            say=lambda text: log.info("%s seed %d: %s", method.name, seed, text),
            adopt_unrecorded=True,
        )
        fp_pre, fp_online, fp_done = self.fingerprints(method, seed, random_baseline)

        def online_done() -> bool:
            ckpt = find_last_checkpoint(run_dir / "online")
            return (
                ckpt is not None
                and int(read_loop_state(ckpt)["epoch"]) == int(exp.budget["epochs"])
                and (run_dir / "online" / "metrics.json").is_file()
            )

        def online() -> None:
            self.online(method, seed, start_checkpoint(exp, method, seed), random_baseline)

        phases = [
            Phase(
                "pretrain",
                lambda: start_checkpoint(exp, method, seed),
                lambda: start_checkpoint(exp, method, seed, create=False) is not None,
                fp_pre,
                [] if method.pretrained is not None else [run_dir / "pretrain"],
            ),
            Phase("online", online, online_done, fp_online, [run_dir / "online"]),
            Phase(
                "record",
                lambda: self.record(method, seed, runner, fp_done),
                lambda: exp.result_path(method, seed).is_file(),
                fp_done,
                [],
            ),
        ]
        return runner, phases

    def run_one(self, method: Method, seed: int, random_baseline: bool) -> dict:
        runner, phases = self.phases(method, seed, random_baseline)
        runner.run(phases)
        return read_json(self.exp.result_path(method, seed))

    def final_by_set(self, checkpoint: Path, seed: int, online_final: dict | None) -> dict:
        """The final checkpoint's evaluation on each of ``eval_sets`` (the online phase's own final evaluation
        stands for its split), from the run's fixed start states."""
        from limt_lerobot.evaluation.rollouts import PolicyActor, evaluate_policy
        from limt_lerobot.factory import load_policy
        from limt_lerobot.online.trainer import EVAL_SEED_OFFSET

        out = {online_final["split"]: online_final} if online_final else {}
        todo = [s for s in self.exp.eval_sets if s not in out]
        if not todo:
            return out
        env_cfg = env_config(self.exp)
        policy = load_policy(checkpoint)
        b = self.exp.budget
        for split in todo:
            out[split] = evaluate_policy(
                PolicyActor(policy, env_cfg),
                env_cfg,
                tasks=self.exp.tasks,
                episodes_per_task=int(b["eval_episodes"]),
                steps=int(b.get("eval_steps") or b["episode_steps"]),
                seed=int(seed) + EVAL_SEED_OFFSET,
                n_envs=min(
                    int(b.get("eval_envs_per_task") or b.get("envs_per_task", 2)), int(b["eval_episodes"])
                ),
                progress=bool(self.exp.run.progress),
                desc=f"final eval ({split})",
                split=split,
            ).as_dict()
        return out

    def record(self, method: Method, seed: int, runner: PhaseRunner, fp: str | None = None) -> dict:
        """The run's result, ``results_dir/<method>/seed<k>.json`` (small: commit it): the run's final
        evaluation (by instruction set), curve over env steps, budget and compute, from the online metrics."""
        exp = self.exp
        run_dir = exp.run_dir(method, seed)
        start = start_checkpoint(exp, method, seed)
        hist = json.loads((run_dir / "online" / "metrics.json").read_text())
        doc, hist = hist, hist["history"]
        pre = read_json(run_dir / "pretrain" / PRETRAIN_DONE) or {}
        train_rows = [h for h in hist if h.get("times")]
        seconds = {
            n: float(runner.entry(n).get("seconds") or runner.entry(n).get("seconds_so_far") or 0.0)
            for n in ("pretrain", "online")
        }
        per_epoch = exp.env_steps_per_run / max(int(exp.budget["epochs"]), 1)
        done = {
            "method": method.name,
            "type": method.type,
            "seed": seed,
            "budget": exp.budget,
            "final": hist[-1].get("eval"),
            "epochs": hist[-1]["epoch"],
            "updates": hist[-1]["step"],
            "env_steps": int(sum(h["times"].get("rollout_env_steps", 0) for h in train_rows)),
            "history": [{"epoch": h["epoch"], "step": h["step"], "eval": h.get("eval")} for h in hist],
            "random_baseline": doc.get("random_baseline"),
            "pretrain": {
                "kind": pre.get("kind", "pretrained checkpoint"),
                "updates": pre.get("updates", 0),
                "checkpoint": str(start),
                "seconds": pre.get("seconds"),
            },
            "update_s": float(np.mean([h["times"]["update_s"] for h in train_rows])) if train_rows else None,
            "online_seconds": seconds["online"],
            "seconds": seconds["pretrain"] + seconds["online"],
            "checkpoint": str(final_checkpoint(exp, method, seed)),
            "tier": exp.tier,
            "fingerprint": fp,
            "code": code_version(),
            "environment": environment(),
        }
        if data_fingerprint(exp):
            done["data_fingerprint"] = data_fingerprint(exp)
        done["final_by_set"] = self.final_by_set(Path(done["checkpoint"]), seed, done["final"])
        done["curve"] = [
            {
                "epoch": h["epoch"],
                "env_steps": int(h["epoch"] * per_epoch),
                "multi_task": (h.get("eval") or {}).get("multi_task"),
                "split": (h.get("eval") or {}).get("split"),
            }
            for h in hist
        ]
        atomic_write_json(exp.result_path(method, seed), done)
        self.log_final(method, seed, run_dir / "online", done)
        return done

    def log_final(self, method: Method, seed: int, online_dir: Path, done: dict) -> None:
        """The final checkpoint's success on every instruction set, into the run's W&B run (``--wandb.*``)."""
        from limt_lerobot.online.tracking import RunTracker, eval_values

        if self.wandb is None or not self.wandb.enable:
            return
        name = f"{self.exp.name}/{method.name}/seed{seed}"
        tracker = RunTracker.open(self.wandb, online_dir, name, group=self.exp.name)
        values = {"env_steps": done["env_steps"]}
        for ev in (done.get("final_by_set") or {}).values():
            values.update(eval_values(ev, prefix="final"))
        tracker.log(values, step=int(done["updates"]))
        tracker.finish()

    def run(self, methods: list[str] | None = None, seeds: list[int] | None = None) -> dict:
        """Run every unfinished (method, seed); ``methods`` / ``seeds`` restrict it to those (the checkpoints they
        start from, e.g. ``tokenizer_from``'s, are still made as needed)."""
        exp = self.exp
        chosen = self.selection(methods, seeds)
        if exp.record is not None:
            record_data(exp, echo=bool(exp.run.progress))
        for root, what in ((exp.offline, "offline"), (exp.filtered, "filtered")):
            check_dataset(root, what)
        exp.output_dir.mkdir(parents=True, exist_ok=True)
        first = exp.methods[0]
        for seed in exp.seeds:
            for method in exp.methods:
                if (method.name, seed) not in chosen:
                    continue
                if report.finished(exp, method, seed) is not None:
                    log.info("%s seed %d: done, skipped", method.name, seed)
                    continue
                log.info("%s seed %d: running", method.name, seed)
                self.run_one(method, seed, random_baseline=method is first)
                report.write_results(exp, figures=False)
        return report.write_results(exp, figures=True)

    def selection(self, methods: list[str] | None, seeds: list[int] | None) -> set[tuple[str, int]]:
        """The (method, seed) pairs a run covers; unknown names or seeds are an error that lists the known ones."""
        names = [m.name for m in self.exp.methods]
        bad = [m for m in methods or [] if m not in names]
        if bad:
            raise KeyError(
                f"--only_methods: {bad} are not methods of {self.exp.name!r}; its methods: {names}"
            )
        bad = [s for s in seeds or [] if s not in self.exp.seeds]
        if bad:
            raise KeyError(
                f"--only_seeds: {bad} are not seeds of {self.exp.name!r}; its seeds: {list(self.exp.seeds)}"
            )
        return {(m, s) for m in (methods or names) for s in (seeds or self.exp.seeds)}


def copy_config(exp: Experiment) -> None:
    """The experiment's resolved config beside its outputs (what was run)."""
    if exp.source is not None:
        exp.output_dir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(exp.source, exp.output_dir / "experiment.json")
