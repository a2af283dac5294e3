"""Where a run's online phase starts: a method's policy config, and its start checkpoint -- pretrained by
``lerobot-train`` (resumed after a kill), initialised fresh from the dataset's features, given another method's
frozen tokenizer (``tokenizer_from``), or started from another method's pretrained parts (``share_from``)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path

from limt_lerobot.io import atomic_write_json
from limt_lerobot.runs.experiment.config import deep_merge
from limt_lerobot.runs.experiment.resolve import Experiment, Method, config_class
from limt_lerobot.runs.phases import PhaseError, lerobot_train, offline_env

log = logging.getLogger("limt.experiment")

PRETRAIN_DONE = "PRETRAIN_DONE.json"


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def check_dataset(root: Path, what: str) -> None:
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"the experiment's {what} dataset {root} is not a LeRobot dataset (no meta/info.json). Make it first: "
            "`limt-dataset record-play --out DIR --episodes 600` (the play data), then "
            "`limt-dataset filter --src DIR --out DIR_filtered` (D_filtered), and name them under data.offline / "
            "data.filtered"
        )


def policy_config(method: Method, exp: Experiment, seed: int, **extra):
    """The method's PreTrainedConfig (draccus-decoded, so lists become the declared tuples), target tasks set;
    ``extra`` fields override the method's."""
    import dataclasses

    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    from limt_lerobot.tasks.registry import TARGET_TASKS, TASK_WEIGHTS

    cls = config_class(method.type)
    migrate = getattr(cls, "migrate_fields", dict)  # older field names, when the class reads them
    fields = deep_merge(migrate(method.policy), migrate(extra))
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(fields) - names)
    if unknown:
        raise KeyError(f"method {method.name!r}: {method.type} has no fields {unknown}")
    if "target_tasks" in names:
        fields["target_tasks"] = list(exp.tasks)
    if "task_weights" in names:
        w = dict(zip(TARGET_TASKS, TASK_WEIGHTS))
        fields["task_weights"] = [float(w.get(t, 1.0)) for t in exp.tasks]
    fields.setdefault("device", "cpu")
    return draccus.decode(PreTrainedConfig, {"type": method.type, "push_to_hub": False, **fields})


def encode_policy(cfg) -> dict:
    """A policy config as the JSON block of a lerobot-train config (with its ``type``)."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    return json.loads(json.dumps(draccus.encode(cfg, PreTrainedConfig)))


def _dataset_meta(root: Path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(f"local/{root.name}", root=root)


def _save_start(policy, dest: Path, dataset_stats) -> None:
    """Weights, config and processors of a start checkpoint, written to ``dest`` atomically."""
    from limt_lerobot.factory import make_policy_processors

    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp)
    for proc in make_policy_processors(policy, dataset_stats=dataset_stats):
        proc.save_pretrained(tmp)
    if dest.exists():
        shutil.rmtree(dest)
    os.rename(tmp, dest)


def shared_start(method: Method, exp: Experiment, seed: int, source: Path, dest: Path) -> tuple[Path, int]:
    """A fresh policy of ``method`` holding the ``method.share`` parts of the pretrained ``source`` (another method
    of the same seed), its update counter where its own stages begin (``LIMTPolicy.adopt_parts``). Returns the
    checkpoint and that count."""
    import torch
    from lerobot.policies.factory import make_policy

    from limt_lerobot.factory import load_policy

    cfg = policy_config(method, exp, seed)
    meta = _dataset_meta(exp.offline)
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    start = policy.adopt_parts(load_policy(source, device="cpu"), method.share)
    _save_start(policy, dest, meta.stats)
    return dest, start


def token_fields(limt, tokenizer_ckpt: Path | None) -> dict:
    """The policy fields that make an MT-SAC read the frozen tokens of the LIMT ``limt`` (loaded from
    ``tokenizer_ckpt``); none without one."""
    if limt is None:
        return {}
    return dict(
        encoder="token",
        tokenizer_spec=limt.config.tokenizer_config.to_spec(),
        tokenizer_source=str(tokenizer_ckpt),
        image_size=int(limt.config.image_size),
    )


def fresh_checkpoint(
    method: Method, exp: Experiment, seed: int, dest: Path, tokenizer_ckpt: Path | None = None
) -> Path:
    """A freshly initialised policy of ``method`` (features and statistics from the offline dataset), with the
    frozen tokenizer of ``tokenizer_ckpt`` for MT-SAC:token."""
    import torch
    from lerobot.policies.factory import make_policy

    from limt_lerobot.factory import load_policy

    limt = None if tokenizer_ckpt is None else load_policy(tokenizer_ckpt, device="cpu")
    cfg = policy_config(method, exp, seed, **token_fields(limt, tokenizer_ckpt))
    meta = _dataset_meta(exp.offline)
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    if limt is not None:
        policy.copy_tokenizer_from(limt)
    _save_start(policy, dest, meta.stats)
    return dest


def _lerobot_train(
    method: Method,
    exp: Experiment,
    seed: int,
    root: Path,
    init: Path | None = None,
    done_updates: int = 0,
    fields: dict | None = None,
) -> Path:
    """Pretrain with ``lerobot-train`` into ``root/train`` (resumed after a kill); returns the last checkpoint.
    ``init``: the start weights (``shared_start``, ``fresh_checkpoint``), whose first ``done_updates`` of the
    budget are done; ``fields``: policy fields over the method's (the frozen tokenizer's, with ``init``)."""
    pre = method.pretrain
    data = exp.offline if pre.get("dataset", "offline") == "offline" else exp.filtered
    out = root / "train"
    last = out / "checkpoints" / "last" / "pretrained_model"
    steps = int(pre["steps"]) - int(done_updates)
    args = []
    if not (last / "train_config.json").is_file():
        cfg = policy_config(method, exp, seed, **(fields or {}))
        policy_block = {
            k: v for k, v in encode_policy(cfg).items() if k not in ("input_features", "output_features")
        }
        if init is not None:
            policy_block["pretrained_path"] = str(init)
        train_cfg = {
            "dataset": {"repo_id": f"local/{data.name}", "root": str(data)},
            "policy": policy_block,
            "output_dir": str(out),
            "job_name": f"{method.slug}_seed{seed}",
            "seed": int(seed),
            "steps": steps,
            "batch_size": int(pre.get("batch_size", 8)),
            "num_workers": int(pre.get("num_workers", 0)),
            "save_freq": int(pre.get("save_freq") or max(1, steps // 5)),
            "log_freq": int(pre.get("log_freq", 25)),
            "env_eval_freq": 0,
            "wandb": {"enable": False},
        }
        atomic_write_json(root / "train_config.json", train_cfg)
        args = [f"--config_path={root / 'train_config.json'}"]
    log.info("%s seed %d: pretraining (%d updates) -> %s", method.name, seed, steps, out)
    try:
        return lerobot_train(
            out,
            args,
            root / "train.log",
            env=offline_env(int(exp.run.torch_threads or 0), TQDM_DISABLE="1"),
            cwd=root,
            what=f"{method.name} seed {seed}: lerobot-train",
        )
    except PhaseError as exc:
        raise RuntimeError(str(exc)) from exc


def start_checkpoint(exp: Experiment, method: Method, seed: int, create: bool = True) -> Path | None:
    """The checkpoint the online phase starts from, pretraining / initialising it if needed (``create``; else
    None when it is not there yet)."""
    if method.pretrained is not None:
        if not (method.pretrained / "config.json").is_file():
            raise FileNotFoundError(
                f"method {method.name!r}: pretrained {method.pretrained} has no config.json"
            )
        return method.pretrained
    root = exp.run_dir(method, seed) / "pretrain"
    marker = read_json(root / PRETRAIN_DONE)
    if marker is not None and (root / marker["checkpoint"] / "model.safetensors").is_file():
        return root / marker["checkpoint"]
    if not create:
        return None
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    shared = 0
    if method.share_from is not None:
        source = start_checkpoint(exp, exp.method(method.share_from), seed)
        init, shared = shared_start(method, exp, seed, source, root / "init")
        ckpt = _lerobot_train(method, exp, seed, root, init=init, done_updates=shared)
        kind = f"lerobot-train from the {' and '.join(method.share)} of {method.share_from}"
    elif method.pretrain is not None and method.tokenizer_from is not None:
        # MT-SAC:token pretrained: lerobot-train from a fresh policy holding the tokenizer, which stays frozen
        tok = start_checkpoint(exp, exp.method(method.tokenizer_from), seed)
        init = fresh_checkpoint(method, exp, seed, root / "init", tokenizer_ckpt=tok)
        from limt_lerobot.factory import load_policy

        fields = token_fields(load_policy(tok, device="cpu"), tok)
        ckpt = _lerobot_train(method, exp, seed, root, init=init, fields=fields)
        kind = f"lerobot-train from the frozen tokenizer of {method.tokenizer_from}"
    elif method.pretrain is not None:
        ckpt = _lerobot_train(method, exp, seed, root)
        kind = "lerobot-train"
    else:
        tok = None
        if method.tokenizer_from is not None:
            tok = start_checkpoint(exp, exp.method(method.tokenizer_from), seed)
        ckpt = fresh_checkpoint(method, exp, seed, root / "init", tokenizer_ckpt=tok)
        kind = "fresh" if tok is None else f"fresh + tokenizer of {method.tokenizer_from}"
    atomic_write_json(
        root / PRETRAIN_DONE,
        {
            "checkpoint": str(ckpt.relative_to(root)),
            "kind": kind,
            "seconds": time.time() - t0,
            "updates": int(method.pretrain["steps"]) if method.pretrain else 0,
            "shared_updates": shared,
        },
    )
    return ckpt
