"""``limt experiment --config=CONFIG``: methods x seeds under one budget, the paper's results table and figures.

For every seed, then every method (so that a partial experiment already compares all methods on seed 0):

1. **start checkpoint**: ``pretrain`` runs ``lerobot-train`` on the offline dataset (LIMT and its ablations,
   MBRL-ST, LC-BC), resumed with ``--resume`` after a kill; without it the policy is initialised fresh from
   the dataset's features (MT-SAC); ``tokenizer_from`` copies the frozen tokenizer of another method's
   pretrained LIMT of the same seed (MT-SAC:token); ``pretrained`` names an existing checkpoint instead;
2. **online phase**: ``limt train-online`` in-process (``limt_lerobot.online.trainer.train_online``) with the
   experiment's budget, the same for every method: epochs x (``n_rollout`` rollouts of ``episode_steps``
   steps, ``steps_per_epoch`` updates of ``batch_size``), evaluating every epoch with the held-out validation
   instructions (``eval_episodes`` per task) from start states fixed per seed (the same for every method);
   it resumes from its last epoch checkpoint after a kill;
3. **record**: ``results_dir/<method>/seed<k>.json`` (default ``output_dir/results``; a committed folder such
   as ``results/<name>`` lets an experiment be finished over several sittings and clones) is written
   atomically: method, tier, seed, budget, fingerprint, the code's git commit, the final evaluation on each
   instruction set of ``eval_sets``, the curve over env steps, compute; a run that has it is skipped on the
   next call, and ``results.md`` is regenerated from those files alone.

After each run ``results.md`` / ``results.json`` are rewritten (methods x tasks + multi-task success of the
final checkpoint on ``table_set``, mean +- std over the finished seeds, with the budget; the paper's table
beside it, its orderings tested and the LIMT / MT-SAC:raw ratio from ``limt_lerobot.evaluation.comparison``; success by
instruction set), with ``success_by_task.png`` (success over env steps per task, bands over seeds),
``success_per_task.png`` (final per-task bars), ``tsne_instructions.png`` (MiniLM embeddings of the training,
development and test instructions) and ``imagined_trajectories.png`` (a LIMT checkpoint's imagination under its
actor, decoded to images; ``imagined_open_loop.png`` beside it: open loop with recorded actions, from
``limt_lerobot.evaluation.diagnostics``). A ``results_dir`` outside ``output_dir`` gets a copy of ``results.md``.

The config (JSON; relative paths are relative to the config file) -- see ``configs/experiments/cpu.json``::

    {"name": ..., "output_dir": ..., "seeds": [0, 1, 2], "tasks": [...],
     "data": {"offline": DIR, "filtered": DIR},      # the play data and D_filtered (limt-dataset record-play / filter)
     "env": {"type": "limt_playtable", ...},
     "budget": {"epochs", "n_rollout", "episode_steps", "steps_per_epoch", "batch_size", "n_max", "p_max",
                "eval_episodes", "eval_steps", "envs_per_task"},
     "run": {"torch_threads", "progress", "keep_checkpoints"},
     "figures": {"tsne": true, "imagined": METHOD or null},
     "methods": [{"name", "type", "base", "policy": FILE or {fields}, "overrides": {fields},
                  "pretrain": {"steps", "batch_size", "dataset": "offline"|"filtered", "save_freq"} or null,
                  "pretrained": CKPT, "tokenizer_from": METHOD,   # tokenizer_from: type mtsac, encoder
                                                                 # "token" with that LIMT's tokenizer
                  "share_from": METHOD, "share": ["tokenizer"] or ["tokenizer", "world_model"]}, ...]}
                                                  # share_from: two LIMTs of a seed share pretrained parts

``share_from`` starts a LIMT-type method from the named parts of another one's pretrained checkpoint of the same
seed (``LIMTPolicy.adopt_parts``), its update counter where its own stages begin, and lerobot-train runs the rest
of its ``pretrain.steps``: the paper's methods share the tokenizer of a seed, and LIMT:nlac LIMT's world model.

``base`` inherits another method's type, policy, overrides and pretraining; ``policy`` as a file takes its
``policy`` block (a lerobot-train config such as ``configs/cpu.json``).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from lerobot.configs.default import WandBConfig

from limt_lerobot.evaluation.comparison import compare, comparison_markdown
from limt_lerobot.io import atomic_write_json, atomic_write_text
from limt_lerobot.runs.phases import (
    Phase,
    PhaseError,
    PhaseRunner,
    code_version,
    environment,
    fingerprint,
    lerobot_train,
    offline_env,
)

log = logging.getLogger("limt.experiment")

RUN_STATE = "run_state.json"
PRETRAIN_DONE = "PRETRAIN_DONE.json"
RESULTS_MD = "results.md"
RESULTS_JSON = "results.json"
CURVES_PNG = "success_by_task.png"
TSNE_PNG = "tsne_instructions.png"
BARS_PNG = "success_per_task.png"
IMAGINED_PNG = "imagined_trajectories.png"
OPEN_LOOP_PNG = "imagined_open_loop.png"
BUDGET_KEYS = (
    "epochs",
    "n_rollout",
    "episode_steps",
    "steps_per_epoch",
    "batch_size",
    "n_max",
    "p_max",
    "eval_episodes",
    "eval_steps",
    "envs_per_task",
    "eval_envs_per_task",
    "rollout_sampling",
    "eval_instructions",
    "lr_schedule",
)
RUN_KEYS = ("torch_threads", "progress", "keep_checkpoints", "log_freq", "use_async_envs")
TOP_KEYS = {
    "name",
    "note",
    "output_dir",
    "seeds",
    "tasks",
    "data",
    "env",
    "budget",
    "run",
    "figures",
    "methods",
    "tier",
    "results_dir",
    "eval_sets",
    "table_set",
}
METHOD_KEYS = {
    "name",
    "type",
    "base",
    "policy",
    "overrides",
    "pretrain",
    "pretrained",
    "tokenizer_from",
    "share_from",
    "share",
    "note",
}
# policy fields that come from the dataset or the run, never from a method's config
_DROP_FIELDS = ("type", "input_features", "output_features", "pretrained_path", "repo_id", "push_to_hub")


# ------------------------------------------------------------------------------------------------ config
@dataclass
class Method:
    name: str
    type: str
    policy: dict
    pretrain: dict | None = None
    pretrained: Path | None = None
    tokenizer_from: str | None = None
    share_from: str | None = None  # a LIMT-type method whose pretrained parts this one starts from
    share: tuple[str, ...] = ()  # those parts: ("tokenizer",) or ("tokenizer", "world_model")
    note: str | None = None

    @property
    def slug(self) -> str:
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", self.name).strip("_") or "method"


@dataclass
class Experiment:
    name: str
    output_dir: Path
    seeds: list[int]
    tasks: tuple[str, ...]
    offline: Path
    filtered: Path
    env: dict
    budget: dict
    run: dict
    methods: list[Method]
    figures: dict = field(default_factory=dict)
    source: Path | None = None
    tier: str | None = None
    results_dir: Path | None = None  # one small JSON per finished run (committed); default output_dir/results
    eval_sets: tuple[str, ...] = ()  # instruction splits the final checkpoint is also evaluated on
    table_set: str | None = None  # the split of the main table (one of eval_sets); None: the last epoch's

    def __post_init__(self) -> None:
        if self.results_dir is None:
            self.results_dir = self.output_dir / "results"

    def method(self, name: str) -> Method:
        for m in self.methods:
            if m.name == name:
                return m
        raise KeyError(f"no method {name!r} in the experiment; methods: {[m.name for m in self.methods]}")

    @property
    def env_steps_per_run(self) -> int:
        return int(self.budget["epochs"]) * int(self.budget["n_rollout"]) * int(self.budget["episode_steps"])

    @property
    def updates_per_run(self) -> int:
        return int(self.budget["epochs"]) * int(self.budget["steps_per_epoch"])


def _resolve_path(value: str | None, base: Path) -> Path | None:
    if value is None:
        return None
    p = Path(os.path.expanduser(str(value)))
    return p if p.is_absolute() else (base / p).resolve()


def load_experiment(path: str | Path, output_dir: str | Path | None = None) -> Experiment:
    """Read and check an experiment config; errors name the field and what to write instead."""
    from limt_lerobot.tasks.registry import TARGET_TASKS, get_task

    path = Path(path).absolute()
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(
            f"experiment config {path} does not exist (see configs/experiments/cpu.json)"
        ) from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"experiment config {path} is not valid JSON: {exc}") from None
    base = path.parent
    where = f"experiment config {path}"
    bad = set(raw) - TOP_KEYS
    if bad:
        raise KeyError(f"{where}: unknown fields {sorted(bad)}; known: {sorted(TOP_KEYS)}")

    def need(d, key, ctx=where):
        if key not in d:
            raise KeyError(f"{ctx}: the field {key!r} is missing")
        return d[key]

    tasks = tuple(raw.get("tasks") or TARGET_TASKS)
    for t in tasks:
        get_task(t)
    data = need(raw, "data")
    budget = dict(need(raw, "budget"))
    for k in budget:
        if k not in BUDGET_KEYS:
            raise KeyError(f"{where}: unknown budget field {k!r}; known: {', '.join(BUDGET_KEYS)}")
    for k in ("epochs", "n_rollout", "episode_steps", "steps_per_epoch", "batch_size", "eval_episodes"):
        need(budget, k, f"{where}, budget")
    run = dict(raw.get("run") or {})
    for k in run:
        if k not in RUN_KEYS:
            raise KeyError(f"{where}: unknown run field {k!r}; known: {', '.join(RUN_KEYS)}")
    seeds = [int(s) for s in need(raw, "seeds")]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"{where}: seeds must be a non-empty list of distinct integers, got {seeds}")

    specs = need(raw, "methods")
    by_name: dict[str, dict] = {}
    for i, spec in enumerate(specs):
        name = need(spec, "name", f"{where}, methods[{i}]")
        bad = set(spec) - METHOD_KEYS
        if bad:
            raise KeyError(
                f"{where}, method {name!r}: unknown fields {sorted(bad)}; known: {sorted(METHOD_KEYS)}"
            )
        if name in by_name:
            raise ValueError(f"{where}: two methods are called {name!r}")
        by_name[name] = spec

    def resolve(name: str, seen: tuple[str, ...] = ()) -> dict:
        if name in seen:
            raise ValueError(f"{where}: methods inherit in a circle: {' -> '.join((*seen, name))}")
        if name not in by_name:
            raise KeyError(
                f"{where}: method {seen[-1] if seen else name!r} has base {name!r}, which is not a method"
            )
        spec = by_name[name]
        out = resolve(spec["base"], (*seen, name)) if spec.get("base") else {"policy": {}, "overrides": {}}
        out = copy.deepcopy(out)
        if "policy" in spec:
            pol = spec["policy"]
            if isinstance(pol, str):
                file = _resolve_path(pol, base)
                block = json.loads(file.read_text())
                pol = block.get("policy", block)
            out["policy"] = dict(pol)
            out["overrides"] = {}
        out["overrides"] = {**out.get("overrides", {}), **(spec.get("overrides") or {})}
        for k in ("type", "pretrain", "pretrained", "tokenizer_from", "share_from", "share", "note"):
            if k in spec:
                out[k] = spec[k]
        return out

    methods = []
    for name in by_name:
        r = resolve(name)
        mtype = r.get("type") or r["policy"].get("type") or r["overrides"].get("type") or "limt"
        migrate = getattr(
            _config_class(mtype), "migrate_fields", dict
        )  # older field names, when the class reads them
        fields = _deep_merge(migrate(r["policy"]), migrate(r["overrides"]))
        fields = {k: v for k, v in fields.items() if k not in _DROP_FIELDS}
        pre = r.get("pretrain")
        if pre is not None:
            pre = dict(pre)
            need(pre, "steps", f"{where}, method {name!r}, pretrain")
            if pre.setdefault("dataset", "offline") not in ("offline", "filtered"):
                raise ValueError(
                    f"{where}, method {name!r}: pretrain.dataset must be 'offline' or 'filtered'"
                )
        methods.append(
            Method(
                name=name,
                type=mtype,
                policy=fields,
                pretrain=pre,
                pretrained=_resolve_path(r.get("pretrained"), base),
                tokenizer_from=r.get("tokenizer_from"),
                share_from=r.get("share_from"),
                share=tuple(r.get("share") or (("tokenizer",) if r.get("share_from") else ())),
                note=r.get("note"),
            )
        )
    names = [m.name for m in methods]
    for m in methods:
        if m.tokenizer_from is not None and m.tokenizer_from not in names:
            raise KeyError(f"{where}, method {m.name!r}: tokenizer_from {m.tokenizer_from!r} is not a method")
        if m.tokenizer_from is not None and m.type != "mtsac":
            raise ValueError(f"{where}, method {m.name!r}: tokenizer_from applies to type 'mtsac' only")
        if m.share_from is not None:
            src = next((s for s in methods if s.name == m.share_from), None)
            if src is None:
                raise KeyError(f"{where}, method {m.name!r}: share_from {m.share_from!r} is not a method")
            if m.type != "limt" or src.type != "limt" or m.pretrain is None or src.pretrain is None:
                raise ValueError(
                    f"{where}, method {m.name!r}: share_from joins two pretrained methods of type 'limt'"
                )
            if src.share_from is not None:
                raise ValueError(
                    f"{where}, method {m.name!r}: {src.name!r} shares parts itself; name its source"
                )
            if set(m.share) - {"tokenizer", "world_model"} or "tokenizer" not in m.share:
                raise ValueError(
                    f"{where}, method {m.name!r}: share must be ['tokenizer'] or ['tokenizer', 'world_model'], "
                    f"got {list(m.share)}"
                )
    out = (
        _resolve_path(output_dir, Path.cwd())
        if output_dir
        else _resolve_path(
            raw.get("output_dir") or f"outputs/experiments/{raw.get('name') or path.stem}", base
        )
    )
    from limt_lerobot.tasks.registry import INSTRUCTION_SPLITS

    eval_sets = tuple(raw.get("eval_sets") or ())
    bad = [x for x in eval_sets if x not in INSTRUCTION_SPLITS]
    if bad:
        raise ValueError(
            f"{where}: eval_sets {bad} are not instruction splits ({', '.join(INSTRUCTION_SPLITS)})"
        )
    table_set = raw.get("table_set")
    if table_set is not None and table_set not in eval_sets:
        raise ValueError(f"{where}: table_set {table_set!r} must be one of eval_sets {list(eval_sets)}")
    return Experiment(
        name=str(raw.get("name") or path.stem),
        output_dir=out,
        seeds=seeds,
        tasks=tasks,
        offline=_resolve_path(need(data, "offline", f"{where}, data"), base),
        filtered=_resolve_path(data.get("filtered") or data["offline"], base),
        env=dict(raw.get("env") or {"type": "limt_playtable"}),
        budget=budget,
        run=run,
        methods=methods,
        figures=dict(raw.get("figures") or {}),
        source=path,
        tier=raw.get("tier"),
        results_dir=_resolve_path(raw.get("results_dir"), base),
        eval_sets=eval_sets,
        table_set=table_set,
    )


# ------------------------------------------------------------------------------------------------ files
def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _check_dataset(root: Path, what: str) -> None:
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"the experiment's {what} dataset {root} is not a LeRobot dataset (no meta/info.json). Make it first: "
            "`limt-dataset record-play --out DIR --episodes 600` (the play data), then "
            "`limt-dataset filter --src DIR --out DIR_filtered` (D_filtered), and name them under data.offline / "
            "data.filtered"
        )


# ------------------------------------------------------------------------------------------------ policies
def _config_class(policy_type: str):
    from lerobot.configs.policies import PreTrainedConfig

    from limt_lerobot.evaluation.rollouts import ensure_plugins

    ensure_plugins()
    return PreTrainedConfig.get_choice_class(policy_type)


def _deep_merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``; nested dicts (a LIMT part's options) merge key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _policy_config(method: Method, exp: Experiment, seed: int, **extra):
    """The method's PreTrainedConfig (draccus-decoded, so lists become the declared tuples), target tasks set;
    ``extra`` fields override the method's."""
    import dataclasses

    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    from limt_lerobot.evaluation.rollouts import ensure_plugins
    from limt_lerobot.tasks.registry import TARGET_TASKS, TASK_WEIGHTS

    ensure_plugins()
    cls = PreTrainedConfig.get_choice_class(method.type)
    migrate = getattr(cls, "migrate_fields", dict)  # older field names, when the class reads them
    fields = _deep_merge(migrate(method.policy), migrate(extra))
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


def _dataset_meta(root: Path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(f"local/{root.name}", root=root)


def _save_start(policy, dest: Path, dataset_stats) -> None:
    """Weights, config and processors of a start checkpoint, written to ``dest`` atomically."""
    from limt_lerobot.evaluation.rollouts import make_policy_processors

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

    from limt_lerobot.evaluation.rollouts import load_policy

    cfg = _policy_config(method, exp, seed)
    meta = _dataset_meta(exp.offline)
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    start = policy.adopt_parts(load_policy(source, device="cpu"), method.share)
    _save_start(policy, dest, meta.stats)
    return dest, start


def fresh_checkpoint(
    method: Method, exp: Experiment, seed: int, dest: Path, tokenizer_ckpt: Path | None = None
) -> Path:
    """A freshly initialised policy of ``method`` (features and statistics from the offline dataset), with the
    frozen tokenizer of ``tokenizer_ckpt`` for MT-SAC:token."""
    import torch
    from lerobot.policies.factory import make_policy

    from limt_lerobot.evaluation.rollouts import load_policy

    limt = None
    extra = {}
    if tokenizer_ckpt is not None:
        limt = load_policy(tokenizer_ckpt, device="cpu")
        extra = dict(
            encoder="token",
            tokenizer_spec=limt.config.tokenizer.to_spec(),
            tokenizer_source=str(tokenizer_ckpt),
            image_size=int(limt.config.image_size),
        )
    cfg = _policy_config(method, exp, seed, **extra)
    meta = _dataset_meta(exp.offline)
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    if limt is not None:
        policy.copy_tokenizer_from(limt)
    _save_start(policy, dest, meta.stats)
    return dest


def _lr_schedule(name: str | None):
    """The online phase's learning-rate schedule, the same for every method: None (constant) or "cosine"
    (from each optimiser's rate to zero over the run's updates)."""
    if name in (None, "constant"):
        return None
    if name == "cosine":
        from lerobot.optim.schedulers import LRSchedulerConfig

        return LRSchedulerConfig.get_choice_class("cosine_annealing_with_warmup")(num_warmup_steps=0)
    raise ValueError(f"budget.lr_schedule must be 'constant' or 'cosine', got {name!r}")


def _lerobot_train(
    method: Method, exp: Experiment, seed: int, root: Path, init: Path | None = None, done_updates: int = 0
) -> Path:
    """Pretrain with ``lerobot-train`` into ``root/train`` (resumed after a kill); returns the last checkpoint.
    ``init``: the start weights (``shared_start``), whose first ``done_updates`` of the budget are done."""
    pre = method.pretrain
    data = exp.offline if pre.get("dataset", "offline") == "offline" else exp.filtered
    out = root / "train"
    last = out / "checkpoints" / "last" / "pretrained_model"
    steps = int(pre["steps"]) - int(done_updates)
    threads = int(exp.run.get("torch_threads", 0) or 0)
    args = []
    if not (last / "train_config.json").is_file():
        cfg = _policy_config(method, exp, seed)
        policy_block = {
            k: v for k, v in _encode_policy(cfg).items() if k not in ("input_features", "output_features")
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
            env=offline_env(threads, TQDM_DISABLE="1"),
            cwd=root,
            what=f"{method.name} seed {seed}: lerobot-train",
        )
    except PhaseError as exc:
        raise RuntimeError(str(exc)) from exc


def _encode_policy(cfg) -> dict:
    """A policy config as the JSON block of a lerobot-train config (with its ``type``)."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    return json.loads(json.dumps(draccus.encode(cfg, PreTrainedConfig)))


# ------------------------------------------------------------------------------------------------ runs
class Runner:
    """Runs an experiment's methods x seeds (resumable) and writes its results."""

    def __init__(self, exp: Experiment, wandb=None):
        self.exp = exp
        self.out = exp.output_dir
        self.wandb = wandb  # LeRobot's WandBConfig: each run's online phase and final evaluation logged there

    def run_dir(self, method: Method, seed: int) -> Path:
        return self.out / "runs" / method.slug / f"seed{seed}"

    def result_path(self, method: Method, seed: int) -> Path:
        return self.exp.results_dir / method.slug / f"seed{seed}.json"

    def done(self, method: Method, seed: int) -> dict | None:
        """The finished run's result (``results_dir``, which may be all a fresh clone has of it), or None. A run
        finished under another budget is an error (results would mix budgets): rerun it into another
        output_dir / results_dir or delete its files."""
        d = _read_json(self.result_path(method, seed))
        if d is not None and d.get("budget") not in (None, self.exp.budget):
            raise ValueError(
                f"{self.run_dir(method, seed)} finished under the budget {d['budget']}, but the config now "
                f"says {self.exp.budget}; use another output_dir, or delete that run folder to redo it"
            )
        return d

    # -------------------------------------------------------------------------------------- stages
    def start_checkpoint(self, method: Method, seed: int, create: bool = True) -> Path | None:
        """The checkpoint the online phase starts from, pretraining / initialising it if needed (``create``;
        else None when it is not there yet)."""
        if method.pretrained is not None:
            if not (method.pretrained / "config.json").is_file():
                raise FileNotFoundError(
                    f"method {method.name!r}: pretrained {method.pretrained} has no config.json"
                )
            return method.pretrained
        root = self.run_dir(method, seed) / "pretrain"
        marker = _read_json(root / PRETRAIN_DONE)
        if marker is not None and (root / marker["checkpoint"] / "model.safetensors").is_file():
            return root / marker["checkpoint"]
        if not create:
            return None
        root.mkdir(parents=True, exist_ok=True)
        t0 = time.time()
        shared = 0
        if method.share_from is not None:
            source = self.start_checkpoint(self.exp.method(method.share_from), seed)
            init, shared = shared_start(method, self.exp, seed, source, root / "init")
            ckpt = _lerobot_train(method, self.exp, seed, root, init=init, done_updates=shared)
            kind = f"lerobot-train from the {' and '.join(method.share)} of {method.share_from}"
        elif method.pretrain is not None:
            ckpt = _lerobot_train(method, self.exp, seed, root)
            kind = "lerobot-train"
        else:
            tok = None
            if method.tokenizer_from is not None:
                tok = self.start_checkpoint(self.exp.method(method.tokenizer_from), seed)
            ckpt = fresh_checkpoint(method, self.exp, seed, root / "init", tokenizer_ckpt=tok)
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

    def env_config(self):
        """The experiment's env as a LeRobot ``EnvConfig`` (its registries loaded)."""
        from lerobot.envs.configs import EnvConfig

        from limt_lerobot.evaluation.rollouts import ensure_plugins

        ensure_plugins()  # the env and policy registries (limt_playtable, limt, the baselines)
        fields = dict(self.exp.env)
        return EnvConfig.get_choice_class(fields.pop("type", "limt_playtable"))(**fields)

    def online(self, method: Method, seed: int, start: Path, random_baseline: bool) -> dict:
        from limt_lerobot.evaluation.rollouts import load_policy_config
        from limt_lerobot.online.config import OfflineDatasetConfig, TrainOnlineConfig
        from limt_lerobot.online.trainer import train_online

        exp = self.exp
        env_cfg = self.env_config()
        policy_cfg = load_policy_config(start)
        b, r = exp.budget, exp.run
        cfg = TrainOnlineConfig(
            env=env_cfg,
            dataset=OfflineDatasetConfig(root=str(exp.filtered)),
            policy=policy_cfg,
            output_dir=self.run_dir(method, seed) / "online",
            resume=True,
            seed=int(seed),
            epochs=int(b["epochs"]),
            n_rollout=int(b["n_rollout"]),
            episode_steps=int(b["episode_steps"]),
            steps_per_epoch=int(b["steps_per_epoch"]),
            batch_size=int(b["batch_size"]),
            n_max=int(b.get("n_max", 5000)),
            p_max=float(b.get("p_max", 0.5)),
            tasks=list(exp.tasks),
            eval_episodes=int(b["eval_episodes"]),
            eval_steps=b.get("eval_steps"),
            envs_per_task=int(b.get("envs_per_task", 2)),
            eval_envs_per_task=b.get("eval_envs_per_task"),
            rollout_sampling=bool(b.get("rollout_sampling", True)),
            eval_instructions=str(b.get("eval_instructions", "val")),
            scheduler=_lr_schedule(b.get("lr_schedule")),
            random_baseline=random_baseline,
            torch_threads=int(r.get("torch_threads", 0)),
            progress=bool(r.get("progress", False)),
            keep_checkpoints=int(r.get("keep_checkpoints", 1)),
            log_freq=int(r.get("log_freq", 0)),
            use_async_envs=bool(r.get("use_async_envs", False)),
        )
        if self.wandb is not None:
            cfg.wandb = self.wandb
            cfg.job_name, cfg.wandb_group = f"{exp.name}/{method.name}/seed{seed}", exp.name
        return train_online(cfg)

    def fingerprints(self, method: Method, seed: int, random_baseline: bool) -> tuple[str, str, str]:
        """Fingerprints of the run's pretrain, online and record phases (what each one's result depends on)."""
        # a field left at its default stays out, so that runs recorded before it existed keep their fingerprints
        spec = {
            k: str(v) if isinstance(v, Path) else v
            for k, v in vars(method).items()
            if not (k in ("share_from", "share") and not v)
        }
        fp_pre = fingerprint(
            "pretrain",
            spec,
            seed,
            str(self.exp.offline),
            str(self.exp.filtered),
            vars(self.exp.method(method.tokenizer_from)) if method.tokenizer_from else None,
            *([vars(self.exp.method(method.share_from))] if method.share_from else []),
        )
        fp_online = fingerprint(
            "online", fp_pre, self.exp.budget, list(self.exp.tasks), self.exp.env, random_baseline
        )
        return fp_pre, fp_online, fingerprint("done", fp_online, list(self.exp.eval_sets))

    def phases(self, method: Method, seed: int, random_baseline: bool) -> tuple[PhaseRunner, list[Phase]]:
        """One run as resumable phases (``RUN/run_state.json``): pretrain (or initialise), online, record."""
        from limt_lerobot.online.checkpoints import find_last_checkpoint, read_loop_state

        run_dir = self.run_dir(method, seed)
        runner = PhaseRunner(
            run_dir / RUN_STATE,
            say=lambda text: log.info("%s seed %d: %s", method.name, seed, text),
            adopt_unrecorded=True,
        )
        fp_pre, fp_online, fp_done = self.fingerprints(method, seed, random_baseline)

        def pretrain_done() -> bool:
            return self.start_checkpoint(method, seed, create=False) is not None

        def online_done() -> bool:
            ckpt = find_last_checkpoint(run_dir / "online")
            return (
                ckpt is not None
                and int(read_loop_state(ckpt)["epoch"]) == int(self.exp.budget["epochs"])
                and (run_dir / "online" / "metrics.json").is_file()
            )

        def online() -> None:
            self.online(method, seed, self.start_checkpoint(method, seed), random_baseline)

        phases = [
            Phase(
                "pretrain",
                lambda: self.start_checkpoint(method, seed),
                pretrain_done,
                fp_pre,
                [] if method.pretrained is not None else [run_dir / "pretrain"],
            ),
            Phase("online", online, online_done, fp_online, [run_dir / "online"]),
            Phase(
                "record",
                lambda: self.record(method, seed, runner, fp_done),
                lambda: self.result_path(method, seed).is_file(),
                fp_done,
                [],
            ),
        ]
        return runner, phases

    def run_one(self, method: Method, seed: int, random_baseline: bool) -> dict:
        runner, phases = self.phases(method, seed, random_baseline)
        runner.run(phases)
        return _read_json(self.result_path(method, seed))

    def final_by_set(self, checkpoint: Path, seed: int, online_final: dict | None) -> dict:
        """The final checkpoint's evaluation on each of ``eval_sets`` (the online phase's own final evaluation
        stands for its split), from the run's fixed start states."""
        from limt_lerobot.evaluation.rollouts import PolicyActor, evaluate_policy, load_policy
        from limt_lerobot.online.trainer import EVAL_SEED_OFFSET

        out = {online_final["split"]: online_final} if online_final else {}
        todo = [s for s in self.exp.eval_sets if s not in out]
        if not todo:
            return out
        env_cfg = self.env_config()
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
                progress=bool(self.exp.run.get("progress", False)),
                desc=f"final eval ({split})",
                split=split,
            ).as_dict()
        return out

    def record(self, method: Method, seed: int, runner: PhaseRunner, fp: str | None = None) -> dict:
        """The run's result, ``results_dir/<method>/seed<k>.json`` (small: commit it): the run's final
        evaluation (by instruction set), curve over env steps, budget and compute, from the online metrics."""
        run_dir = self.run_dir(method, seed)
        start = self.start_checkpoint(method, seed)
        doc = json.loads((run_dir / "online" / "metrics.json").read_text())
        hist = doc["history"]
        pre = _read_json(run_dir / "pretrain" / PRETRAIN_DONE) or {}
        train_rows = [h for h in hist if h.get("times")]
        seconds = {
            n: float(runner.entry(n).get("seconds") or runner.entry(n).get("seconds_so_far") or 0.0)
            for n in ("pretrain", "online")
        }
        done = {
            "method": method.name,
            "type": method.type,
            "seed": seed,
            "budget": self.exp.budget,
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
            "checkpoint": str(run_dir / "online" / "checkpoints" / "last" / "pretrained_model"),
        }
        per_epoch = self.exp.env_steps_per_run / max(int(self.exp.budget["epochs"]), 1)
        done.update(
            tier=self.exp.tier,
            fingerprint=fp,
            code=code_version(),
            environment=environment(),
            final_by_set=self.final_by_set(Path(done["checkpoint"]), seed, done["final"]),
            curve=[
                {
                    "epoch": h["epoch"],
                    "env_steps": int(h["epoch"] * per_epoch),
                    "multi_task": (h.get("eval") or {}).get("multi_task"),
                    "split": (h.get("eval") or {}).get("split"),
                }
                for h in hist
            ],
        )
        atomic_write_json(self.result_path(method, seed), done)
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
        for root, what in ((exp.offline, "offline"), (exp.filtered, "filtered")):
            _check_dataset(root, what)
        self.out.mkdir(parents=True, exist_ok=True)
        if exp.source is not None:
            shutil.copyfile(exp.source, self.out / "experiment.json")
        first = exp.methods[0]
        for seed in exp.seeds:
            for method in exp.methods:
                if (method.name, seed) not in chosen:
                    continue
                if self.done(method, seed) is not None:
                    log.info("%s seed %d: done, skipped", method.name, seed)
                    continue
                log.info("%s seed %d: running", method.name, seed)
                self.run_one(method, seed, random_baseline=method is first)
                self.write_results(figures=False)
        return self.write_results(figures=True)

    def selection(self, methods: list[str] | None, seeds: list[int] | None) -> set[tuple[str, int]]:
        """The (method, seed) pairs a run covers; unknown names or seeds are an error that lists the known ones."""
        names = [m.name for m in self.exp.methods]
        bad = [m for m in methods or [] if m not in names]
        if bad:
            raise KeyError(f"--methods: {bad} are not methods of {self.exp.name!r}; its methods: {names}")
        bad = [s for s in seeds or [] if s not in self.exp.seeds]
        if bad:
            raise KeyError(
                f"--seeds: {bad} are not seeds of {self.exp.name!r}; its seeds: {list(self.exp.seeds)}"
            )
        return {(m, s) for m in (methods or names) for s in (seeds or self.exp.seeds)}

    # -------------------------------------------------------------------------------------- results
    def collect(self) -> dict:
        exp = self.exp
        methods, randoms = {}, []
        for m in exp.methods:
            runs = [d for s in exp.seeds if (d := self.done(m, s)) is not None]
            methods[m.name] = runs
            randoms += [d["random_baseline"] for d in runs if d.get("random_baseline")]
        return {"methods": methods, "random": randoms}

    def write_results(self, figures: bool = True) -> dict:
        exp = self.exp
        got = self.collect()
        table = {}
        for name, runs in got["methods"].items():
            if runs:
                finals = [d["final_by_set"][exp.table_set] if exp.table_set else d["final"] for d in runs]
                table[name] = _summarise(finals, exp.tasks)
                table[name]["seeds"] = [d["seed"] for d in runs]
        random_row = _summarise(got["random"], exp.tasks) if got["random"] else None
        by_set = {}  # method -> instruction set -> multi-task summary over seeds
        for name, runs in got["methods"].items():
            sets = sorted({k for d in runs for k in (d.get("final_by_set") or {})})
            rows = {
                k: [d["final_by_set"][k] for d in runs if k in (d.get("final_by_set") or {})] for k in sets
            }
            if rows:
                by_set[name] = {k: _summarise(v, exp.tasks)["multi_task"] for k, v in rows.items()}
        curves = {name: _curves(runs, exp.tasks) for name, runs in got["methods"].items() if runs}
        comparison = compare(got["methods"], exp.tasks, exp.table_set)
        doc = {
            "name": exp.name,
            "tasks": list(exp.tasks),
            "seeds": exp.seeds,
            "budget": exp.budget,
            "env_steps_per_run": exp.env_steps_per_run,
            "updates_per_run": exp.updates_per_run,
            "tier": exp.tier,
            "table": table,
            "by_instruction_set": by_set,
            "random_policy": random_row,
            "curves": curves,
            "comparison": comparison,
            "runs": {
                n: [
                    {
                        k: d.get(k)
                        for k in (
                            "seed",
                            "epochs",
                            "updates",
                            "env_steps",
                            "seconds",
                            "update_s",
                            "pretrain",
                            "code",
                            "environment",
                        )
                    }
                    for d in runs
                ]
                for n, runs in got["methods"].items()
            },
        }
        figs = {}
        if figures:
            figs = self.figures(got, curves, random_row, table)
        doc["figures"] = figs or (_read_json(self.out / RESULTS_JSON) or {}).get("figures", {})
        atomic_write_json(self.out / RESULTS_JSON, doc)
        atomic_write_text(self.out / RESULTS_MD, _results_markdown(exp, doc))
        results = exp.results_dir.resolve()
        if not results.is_relative_to(self.out.resolve()):
            # the committed copy beside the result files; its figure links point back into output_dir
            rel = os.path.relpath(self.out.resolve(), results)
            linked = {**doc, "figures": {k: f"{rel}/{v}" for k, v in doc["figures"].items()}}
            atomic_write_text(results / RESULTS_MD, _results_markdown(exp, linked))
        return doc

    def figures(self, got: dict, curves: dict, random_row: dict | None, table: dict | None = None) -> dict:
        from limt_lerobot.evaluation import viz

        exp, figs = self.exp, {}
        if curves:
            base = (
                {
                    "per_task": {t: v["mean"] for t, v in random_row["per_task"].items()},
                    "multi_task": random_row["multi_task"]["mean"],
                }
                if random_row
                else None
            )
            figs["curves"] = str(
                viz.plot_method_curves(
                    curves,
                    exp.tasks,
                    self.out / CURVES_PNG,
                    baseline=base,
                    x="env_steps",
                    title=f"{exp.name}: success with the {exp.budget.get('eval_instructions', 'val')} instructions "
                    "(mean +- std over seeds)",
                ).name
            )
        if table:
            figs["bars"] = str(
                viz.plot_per_task_bars(
                    table,
                    exp.tasks,
                    self.out / BARS_PNG,
                    baseline=random_row,
                    title=f"{exp.name}: final success per task, `{exp.table_set or 'final-epoch'}` instructions "
                    "(mean, bars: std over seeds)",
                ).name
            )
        if exp.figures.get("tsne", True):
            try:
                figs["tsne"] = str(tsne_figure(exp.tasks, self.out / TSNE_PNG).name)
            except Exception as exc:  # noqa: BLE001 - a figure must never lose the results
                log.warning("t-SNE figure failed (%s: %s)", type(exc).__name__, exc)
        name = exp.figures.get("imagined", next((m.name for m in exp.methods if m.type == "limt"), None))
        if name:
            # checkpoints live in outputs/, not results/: the first seed whose final checkpoint is still here
            seeds = sorted(int(r["seed"]) for r in got["methods"].get(name) or [])
            ckpts = {
                s: self.run_dir(exp.method(name), s) / "online" / "checkpoints" / "last" / "pretrained_model"
                for s in seeds
            }
            seed = next((s for s in seeds if (ckpts[s] / "config.json").is_file()), None)
            if seeds and seed is None:
                log.warning(
                    "imagined-trajectory figure skipped: no final checkpoint of %s in %s", name, self.out
                )
            elif seed is not None:
                try:
                    figs.update(
                        imagined_figures(
                            ckpts[seed],
                            exp.filtered,
                            exp.tasks,
                            self.out / IMAGINED_PNG,
                            self.out / OPEN_LOOP_PNG,
                            seed=seed,
                            label=f"{name}, seed {seed}",
                        )
                    )
                except Exception as exc:  # noqa: BLE001
                    log.warning("imagined-trajectory figure failed (%s: %s)", type(exc).__name__, exc)
        return figs


def _summarise(evals: list[dict], tasks) -> dict:
    """Mean and std (over seeds, ddof 1 when there are two or more) of per-task and multi-task success."""

    def stat(values):
        v = np.asarray(values, float)
        return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}

    return {
        "per_task": {t: stat([e["per_task"].get(t, np.nan) for e in evals]) for t in tasks},
        "multi_task": stat([e["multi_task"] for e in evals]),
    }


def _curves(runs: list[dict], tasks) -> dict:
    """Per epoch (those every seed reached), mean and std over seeds of each task's and the multi-task success."""
    per_seed = [{h["epoch"]: h["eval"] for h in d["history"] if h.get("eval")} for d in runs]
    epochs = sorted(set.intersection(*(set(p) for p in per_seed))) if per_seed else []
    mean, std = {}, {}
    for key in (*tasks, "multi_task"):
        vals = np.asarray(
            [
                [
                    p[e]["multi_task"] if key == "multi_task" else p[e]["per_task"].get(key, np.nan)
                    for e in epochs
                ]
                for p in per_seed
            ],
            float,
        )
        mean[key] = vals.mean(0).tolist() if len(epochs) else []
        std[key] = (vals.std(0, ddof=1) if len(per_seed) > 1 else np.zeros(len(epochs))).tolist()
    steps = {c["epoch"]: c.get("env_steps") for d in runs for c in d.get("curve") or []}
    env_steps = [steps.get(e) for e in epochs]
    if any(v is None for v in env_steps):
        env_steps = None
    return {"epochs": epochs, "env_steps": env_steps, "mean": mean, "std": std, "seeds": len(per_seed)}


def _n(k, word: str) -> str:
    return f"{k} {word}{'' if str(k) == '1' else 's'}"


def _code_cell(code: str | None) -> str:
    """A result's commit, short (``+``: the tracked code differed from it)."""
    if not code:
        return "-"
    return code[:7] + ("+" if code.endswith("+dirty") else "")


def _environment_cell(env: dict | None) -> str:
    """A result's torch version and the CPU instruction set its kernels used."""
    if not env:
        return "-"
    torch_version = (env.get("packages") or {}).get("torch") or "?"
    return f"torch {torch_version}, {env.get('torch_cpu_capability') or '?'}"


def _pct(s: dict | None) -> str:
    if s is None or not math.isfinite(s["mean"]):
        return "-"
    return f"{100 * s['mean']:.1f} ± {100 * s['std']:.1f}"


def _start_of(m: Method, cfg) -> str:
    if m.pretrained is not None:
        return f"checkpoint `{m.pretrained}`"
    if m.pretrain is not None:
        shared = ""
        if m.share_from:
            # the shared stages count in the method's budget but ran in the other method's run
            a, _, c = cfg.stage_boundaries
            given = c if "world_model" in m.share else a
            shared = (
                f", starting from the {' and '.join(m.share)} of {m.share_from}"
                f" (its first {given} updates; {int(m.pretrain['steps']) - given} run here)"
            )
        return (
            f"lerobot-train, {m.pretrain['steps']} updates of batch {m.pretrain.get('batch_size', 8)} on the "
            f"{m.pretrain.get('dataset', 'offline')} data{shared}"
        )
    if m.tokenizer_from:
        return f"fresh, with the frozen pretrained tokenizer of {m.tokenizer_from}"
    return "fresh (no pretraining)"


LEVER_COLUMNS = (
    "pretraining",
    "BC term",
    "instruction front-end",
    "return normalisation",
    "online",
    "privileged state",
)


def method_levers(m: Method, exp: Experiment) -> dict[str, str]:
    """Which of the shared levers a method got, read from its resolved config (what the run used): the config's
    own ``levers()`` (each policy config describes its levers), else none."""
    cfg = _policy_config(m, exp, exp.seeds[0])
    out = {"pretraining": _start_of(m, cfg)}
    levers = getattr(cfg, "levers", None)
    out.update(levers() if callable(levers) else {c: "-" for c in LEVER_COLUMNS[1:]})
    return out


def _lever_lines(exp: Experiment) -> list[str]:
    lines = [
        "| method | type | " + " | ".join(LEVER_COLUMNS) + " |",
        "|" + "---|" * (len(LEVER_COLUMNS) + 2),
    ]
    for m in exp.methods:
        lev = method_levers(m, exp)
        note = f" ({m.note})" if m.note else ""
        lines.append(f"| {m.name}{note} | `{m.type}` | " + " | ".join(lev[c] for c in LEVER_COLUMNS) + " |")
    return lines


def _results_markdown(exp: Experiment, doc: dict) -> str:
    b = exp.budget
    short = {
        "open_drawer": "open drawer",
        "close_drawer": "close drawer",
        "move_slider_left": "slider left",
        "move_slider_right": "slider right",
        "turn_on_lightbulb": "lightbulb on",
        "turn_on_led": "LED on",
    }
    lines = [f"# Experiment `{exp.name}`", ""]
    n_done = sum(len(v) for v in doc["runs"].values())
    n_all = len(exp.methods) * len(exp.seeds)
    lines += [f"{n_done} of {n_all} runs finished ({len(exp.methods)} methods x seeds {exp.seeds}).", ""]
    offline_only = [
        n for n, runs in doc["runs"].items() if runs and all(d.get("env_steps") == 0 for d in runs)
    ]
    lines += [
        "## Budget (the same for every method and seed)",
        "",
        f"- online phase: {_n(b['epochs'], 'epoch')} x ({_n(b['n_rollout'], 'rollout')} of {b['episode_steps']} "
        f"steps, spread evenly over the {len(exp.tasks)} tasks; {_n(b['steps_per_epoch'], 'update')} of batch "
        f"{b['batch_size']}) = "
        f"**{exp.env_steps_per_run:,} env steps and {_n(f'{exp.updates_per_run:,}', 'update')} per run**; online "
        f"buffer cap "
        f"{b.get('n_max', 5000)} episodes, p_max {b.get('p_max', 0.5)}",
        *(
            [
                f"- {', '.join(offline_only)}: no env steps (learns from the offline data only; the same updates)"
            ]
            if offline_only
            else []
        ),
        f"- evaluation after every epoch: {_n(b['eval_episodes'], 'rollout')} per task of "
        f"{b.get('eval_steps') or b['episode_steps']} steps with the `{b.get('eval_instructions', 'val')}` "
        "instructions, from start states fixed per seed (the same for every method); "
        + (
            f"the main table is the final checkpoint on the `{exp.table_set}` instructions, from the same start states"
            if exp.table_set
            else "the table is the final epoch"
        ),
        f"- offline data: `{exp.offline}`; D_filtered (mixed with the online buffer): `{exp.filtered}`",
        "",
    ]
    tier = f" (tier: {exp.tier})" if exp.tier else ""
    lines += [f"## Methods and the levers each got{tier}", "", *_lever_lines(exp)]
    which = (
        f"the final checkpoint with the `{exp.table_set}` instructions"
        if exp.table_set
        else f"final epoch, `{b.get('eval_instructions', 'val')}` instructions"
    )
    lines += ["", f"## Multi-task success (%), {which}, mean ± std over seeds", ""]
    head = "| method | " + " | ".join(short.get(t, t) for t in exp.tasks) + " | **multi-task** | seeds |"
    lines += [head, "|" + "---|" * (len(exp.tasks) + 3)]
    if doc.get("random_policy"):
        r = doc["random_policy"]
        lines.append(
            "| random policy | "
            + " | ".join(_pct(r["per_task"][t]) for t in exp.tasks)
            + f" | {_pct(r['multi_task'])} | {r['multi_task']['n']} |"
        )
    for m in exp.methods:
        row = doc["table"].get(m.name)
        if row is None:
            lines.append(f"| {m.name} | " + " | ".join("-" for _ in exp.tasks) + " | - | 0 |")
            continue
        lines.append(
            f"| {m.name} | "
            + " | ".join(_pct(row["per_task"][t]) for t in exp.tasks)
            + f" | **{_pct(row['multi_task'])}** | {row['multi_task']['n']} |"
        )
    lines += ["", "Std is the sample standard deviation over seeds (0 with one seed).", ""]
    if doc.get("comparison"):
        lines += comparison_markdown(doc["comparison"], doc["table"], exp.env.get("type", "limt_playtable"))
    sets = sorted({k for v in (doc.get("by_instruction_set") or {}).values() for k in v})
    if sets:
        lines += [
            "## Multi-task success (%) of the final checkpoint by instruction set",
            "",
            "train: the paraphrases the methods learn from; dev: the set every choice was made on; test: written for",
            "the final tables only; val: the one validation instruction per task (the first of dev).",
            "",
            "| method | " + " | ".join(sets) + " | unseen wording costs (train - test, points) |",
            "|" + "---|" * (len(sets) + 2),
        ]
        for name, row in doc["by_instruction_set"].items():
            cost = (
                f"{100 * (row['train']['mean'] - row['test']['mean']):+.1f}"
                if "train" in row and "test" in row
                else "-"
            )
            lines.append(f"| {name} | " + " | ".join(_pct(row.get(k)) for k in sets) + f" | {cost} |")
        lines.append("")
    lines += [
        "## Runs",
        "",
        "Code: the commit a result file records (`+` where tracked code differed); environment: its torch and the CPU",
        "instruction set torch ran on (`-`: a file written before results recorded them).",
        "",
        "| method | seed | epochs | updates | env steps | s / update | pretraining | wall (min) | code | environment |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, runs in doc["runs"].items():
        for d in runs:
            pre = d.get("pretrain") or {}
            us = d.get("update_s")
            lines.append(
                f"| {name} | {d['seed']} | {d['epochs']} | {d['updates']} | {d['env_steps']} | "
                f"{'-' if us is None else f'{us:.3f}'} | {pre.get('kind', '-')}, {pre.get('updates', 0)} updates"
                f" | {(d.get('seconds') or 0) / 60:.1f} | {_code_cell(d.get('code'))} | {_environment_cell(d.get('environment'))} |"
            )
    figs = doc.get("figures") or {}
    if figs:
        lines += ["", "## Figures", ""]
        for key, title in (
            ("curves", "success over env steps per task (bands: std over seeds)"),
            ("bars", "final success per task (error bars: std over seeds)"),
            (
                "tsne",
                "t-SNE of the instruction embeddings (circles: training, triangles: dev, squares: test)",
            ),
            ("imagined", "imagined trajectories under the actor, decoded to images"),
            ("open_loop", "open-loop imagination with recorded actions"),
        ):
            if key in figs:
                lines.append(f"- {title}: ![{key}]({figs[key]})")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ figures
def tsne_figure(tasks, out: Path, seed: int = 0) -> Path:
    """MiniLM embeddings of every training, development and test instruction of ``tasks``, in 2-d."""
    from limt_lerobot.evaluation import viz
    from limt_lerobot.models.instructions import registry_encoder
    from limt_lerobot.tasks.registry import get_task

    texts, labels, splits = [], [], []
    for t in tasks:
        task = get_task(t)
        for split in ("train", "dev", "test"):
            for text in task.instructions_of(split):
                texts.append(text), labels.append(t), splits.append(split)
    emb = registry_encoder("minilm").encode(texts).numpy()
    return viz.plot_instruction_tsne(
        emb, labels, out, splits=splits, seed=seed, title="all-MiniLM-L6-v2 instruction embeddings (t-SNE)"
    )


def imagined_figures(
    ckpt: Path,
    dataset_root: Path,
    tasks,
    out: Path,
    open_loop_out: Path | None = None,
    seed: int = 0,
    label: str = "",
    max_tasks: int = 6,
) -> dict:
    """Imagined trajectories of a LIMT checkpoint: from real start frames of ``dataset_root``, the actor with
    each task's validation instruction drives the world model for H steps; frames decoded by the tokenizer.
    With ``open_loop_out`` also the diagnostics' open-loop figure (recorded actions, recorded frames beside)."""
    import torch

    from limt_lerobot.data.features import batch_tasks
    from limt_lerobot.data.keys import IMAGE_KEY, STATE_KEY
    from limt_lerobot.evaluation import viz
    from limt_lerobot.evaluation.diagnostics import held_out_batch, world_model_report
    from limt_lerobot.evaluation.rollouts import load_policy
    from limt_lerobot.tasks.registry import get_task, task_index

    policy = load_policy(ckpt, device="cpu")
    policy.eval()
    h = int(policy.config.horizon)
    torch.manual_seed(seed)
    batch = held_out_batch(dataset_root, h, n=32, seed=seed)
    tasks = list(tasks)[:max_tasks]
    k = min(len(tasks), batch[IMAGE_KEY].shape[0])
    # each task starts from a window of its own episodes where there is one (a state where it is feasible)
    tid = batch_tasks(batch).ids.tolist()
    rows_idx = [
        next((j for j, v in enumerate(tid) if v == task_index(t)), i) for i, t in enumerate(tasks[:k])
    ]
    images, state = batch[IMAGE_KEY][rows_idx, 0].float(), batch[STATE_KEY][rows_idx, 0].float()
    texts = [get_task(t).val_instruction for t in tasks[:k]]
    with torch.no_grad():
        model = policy.model
        pro = model.normalize_proprio(state)
        tokens = model.tokenize(images, pro)
        im = model.imagine(
            tokens,
            pro,
            model.embed_instructions(texts),
            model.embed_ac_instructions(texts),
            h,
            deterministic_policy=True,
        )
        dec = model.tokenizer.decode_tokens(im.tokens.flatten(0, 1)).images.view(k, h + 1, *images.shape[1:])
    rows = []
    for i in range(k):
        frames = [images[i].permute(1, 2, 0).numpy()] + [
            dec[i, j].permute(1, 2, 0).numpy() for j in range(1, h + 1)
        ]
        rows.append((f"{tasks[i]}", frames, im.rewards[i].tolist()))
    figs = {
        "imagined": str(
            viz.save_imagined_rows(
                rows,
                out,
                title=f"imagined under the actor with the validation instruction ({label}); r: predicted reward",
            ).name
        )
    }
    if open_loop_out is not None:
        world_model_report(policy, batch, seed=seed, png_path=open_loop_out)
        if Path(open_loop_out).is_file():
            figs["open_loop"] = Path(open_loop_out).name
    return figs


# ------------------------------------------------------------------------------------------------ entry
def run_experiment(
    config: str | Path,
    output_dir: str | Path | None = None,
    results_only: bool = False,
    methods: list[str] | None = None,
    seeds: list[int] | None = None,
    wandb=None,
) -> dict:
    """Run (or resume) the experiment of ``config``, or only ``methods`` x ``seeds`` of it; with ``results_only``
    just rewrite results and figures. ``wandb`` (LeRobot's ``WandBConfig``): log each run there."""
    exp = load_experiment(config, output_dir)
    runner = Runner(exp, wandb)
    if results_only:
        return runner.write_results(figures=True)
    return runner.run(methods, seeds)


@dataclass
class ExperimentCommandConfig:
    """``limt experiment``: methods x seeds under one budget (pretrain, train online, evaluate), then results.md;
    a rerun skips finished runs and resumes the one that was cut."""

    # the experiment's JSON, e.g. configs/experiments/cpu.json
    config: str | None = None
    # override the config's output_dir
    output_dir: str | None = None
    # only rewrite results.md and the figures from the finished runs
    results_only: bool = False
    # run only these methods (comma-separated names, e.g. "MT-SAC:raw,LC-BC"); default: all
    methods: str | None = None
    # run only these seeds (comma-separated, e.g. "1,2"); default: all of the config's
    seeds: str | None = None
    # Weights & Biases (LeRobot's --wandb.* fields): one W&B run per method and seed, grouped by experiment
    wandb: WandBConfig = field(default_factory=lambda: WandBConfig())


def main(argv: list[str] | None = None) -> int:
    import draccus

    cfg = draccus.parse(ExperimentCommandConfig, args=argv, prog="limt experiment")
    if not cfg.config:
        print(
            "limt experiment: error: pass --config=EXPERIMENT.json (e.g. configs/experiments/cpu.json)",
            file=sys.stderr,
        )
        return 2
    with contextlib.suppress(Exception):
        from lerobot.utils.utils import init_logging

        init_logging()
    methods = [m.strip() for m in cfg.methods.split(",") if m.strip()] if cfg.methods else None
    try:
        seeds = [int(k) for k in cfg.seeds.split(",") if k.strip()] if cfg.seeds else None
    except ValueError:
        print(
            f"limt experiment: error: --seeds={cfg.seeds!r} is not a comma-separated list of integers",
            file=sys.stderr,
        )
        return 2
    doc = run_experiment(cfg.config, cfg.output_dir, cfg.results_only, methods, seeds, cfg.wandb)
    out = load_experiment(cfg.config, cfg.output_dir).output_dir
    print(f"wrote {out / RESULTS_MD} ({sum(len(v) for v in doc['runs'].values())} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
