"""An experiment as the runner executes it: methods with their inheritance resolved and policy fields merged,
paths absolute, every field checked (errors name the field and the file)."""

from __future__ import annotations

import copy
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from limt_lerobot.evaluation.comparison import paper_methods
from limt_lerobot.runs.experiment.config import (
    SHARABLE_PARTS,
    BudgetConfig,
    ExperimentConfig,
    FiguresConfig,
    MethodConfig,
    RecordConfig,
    RunConfig,
    deep_merge,
    parse_config,
)

# policy fields that come from the dataset or the run, never from a method's config
_DROP_FIELDS = ("type", "input_features", "output_features", "pretrained_path", "repo_id", "push_to_hub")


@dataclass
class Method:
    """A method as its runs use it: inheritance resolved, policy fields merged."""

    name: str
    type: str
    policy: dict
    pretrain: dict | None = None
    pretrained: Path | None = None
    tokenizer_from: str | None = None
    share_from: str | None = None
    share: tuple[str, ...] = ()
    online_overrides: dict = field(default_factory=dict)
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
    budget: dict  # the budget's set fields (what a result file records)
    run: RunConfig
    methods: list[Method]
    figures: FiguresConfig = field(default_factory=FiguresConfig)
    source: Path | None = None
    tier: str | None = None
    results_dir: Path | None = None
    eval_sets: tuple[str, ...] = ()
    table_set: str | None = None
    record: RecordConfig | None = None  # the data is recorded into offline / filtered first
    paper_rows: dict[str, str] = field(
        default_factory=dict
    )  # the paper's row -> the method that stands for it

    def __post_init__(self) -> None:
        if self.results_dir is None:
            self.results_dir = self.output_dir / "results"

    def method(self, name: str) -> Method:
        for m in self.methods:
            if m.name == name:
                return m
        raise KeyError(f"no method {name!r} in the experiment; methods: {[m.name for m in self.methods]}")

    def run_dir(self, method: Method, seed: int) -> Path:
        return self.output_dir / "runs" / method.slug / f"seed{seed}"

    def result_path(self, method: Method, seed: int) -> Path:
        return self.results_dir / method.slug / f"seed{seed}.json"

    @property
    def env_steps_per_run(self) -> int:
        return int(self.budget["epochs"]) * int(self.budget["n_rollout"]) * int(self.budget["episode_steps"])

    @property
    def updates_per_run(self) -> int:
        return int(self.budget["epochs"]) * int(self.budget["steps_per_epoch"])


def config_class(policy_type: str):
    """The LeRobot config class registered for ``policy_type`` (the project's plugins loaded)."""
    from lerobot.configs.policies import PreTrainedConfig

    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    return PreTrainedConfig.get_choice_class(policy_type)


def _policy_fields(spec: MethodConfig, where: str) -> dict:
    pol = spec.policy
    if isinstance(pol, str):
        block = json.loads(Path(pol).read_text())
        pol = block.get("policy", block)
    if pol is not None and not isinstance(pol, dict):
        raise ValueError(f"{where}: policy must be a file name or a mapping of fields, got {pol!r}")
    return dict(pol or {})


def _resolve_methods(cfg: ExperimentConfig, where: str) -> list[Method]:
    by_name: dict[str, MethodConfig] = {}
    for i, spec in enumerate(cfg.methods):
        if not spec.name:
            raise KeyError(f"{where}, methods[{i}]: the field 'name' is missing")
        if spec.name in by_name:
            raise ValueError(f"{where}: two methods are called {spec.name!r}")
        by_name[spec.name] = spec

    def resolve(name: str, seen: tuple[str, ...] = ()) -> dict:
        if name in seen:
            raise ValueError(f"{where}: methods inherit in a circle: {' -> '.join((*seen, name))}")
        if name not in by_name:
            raise KeyError(
                f"{where}: method {seen[-1] if seen else name!r} has base {name!r}, which is not a method"
            )
        spec = by_name[name]
        out = (
            copy.deepcopy(resolve(spec.base, (*seen, name))) if spec.base else {"policy": {}, "overrides": {}}
        )
        if spec.policy is not None:
            out["policy"], out["overrides"] = _policy_fields(spec, f"{where}, method {name!r}"), {}
        out["overrides"] = deep_merge(out["overrides"], spec.overrides)  # a part's fields key by key
        for k in ("type", "pretrain", "pretrained", "tokenizer_from", "share_from", "share", "note"):
            if getattr(spec, k) is not None:
                out[k] = getattr(spec, k)
        out["online_overrides"] = deep_merge(out.get("online_overrides", {}), spec.online_overrides)
        return out

    methods = []
    for name in by_name:
        r = resolve(name)
        mtype = r.get("type") or r["policy"].get("type") or r["overrides"].get("type") or "limt"
        migrate = getattr(config_class(mtype), "migrate_fields", dict)  # older field names, when read
        fields = deep_merge(migrate(r["policy"]), migrate(r["overrides"]))
        fields = {k: v for k, v in fields.items() if k not in _DROP_FIELDS}
        pre = r.get("pretrain")
        if pre is not None:
            if pre.steps is None:
                raise KeyError(f"{where}, method {name!r}, pretrain: the field 'steps' is missing")
            if pre.dataset not in ("offline", "filtered"):
                raise ValueError(
                    f"{where}, method {name!r}: pretrain.dataset must be 'offline' or 'filtered'"
                )
        share = tuple(r.get("share") or (("tokenizer",) if r.get("share_from") else ()))
        pretrained = r.get("pretrained")
        methods.append(
            Method(
                name=name,
                type=mtype,
                policy=fields,
                pretrain=None if pre is None else pre.as_dict(),
                pretrained=Path(pretrained) if pretrained else None,
                tokenizer_from=r.get("tokenizer_from"),
                share_from=r.get("share_from"),
                share=share,
                online_overrides=r.get("online_overrides") or {},
                note=r.get("note"),
            )
        )
    _check_sources(methods, where)
    return methods


def _check_sources(methods: list[Method], where: str) -> None:
    names = {m.name: m for m in methods}
    for m in methods:
        if m.tokenizer_from is not None and m.tokenizer_from not in names:
            raise KeyError(f"{where}, method {m.name!r}: tokenizer_from {m.tokenizer_from!r} is not a method")
        if m.tokenizer_from is not None and m.type != "mtsac":
            raise ValueError(f"{where}, method {m.name!r}: tokenizer_from applies to type 'mtsac' only")
        if m.share_from is None:
            continue
        src = names.get(m.share_from)
        if src is None:
            raise KeyError(f"{where}, method {m.name!r}: share_from {m.share_from!r} is not a method")
        if m.type != "limt" or src.type != "limt" or m.pretrain is None or src.pretrain is None:
            raise ValueError(
                f"{where}, method {m.name!r}: share_from joins two pretrained methods of type 'limt'"
            )
        if src.share_from is not None:
            raise ValueError(f"{where}, method {m.name!r}: {src.name!r} shares parts itself; name its source")
        if set(m.share) - set(SHARABLE_PARTS) or "tokenizer" not in m.share:
            raise ValueError(
                f"{where}, method {m.name!r}: share must be ['tokenizer'] or ['tokenizer', 'world_model'], "
                f"got {list(m.share)}"
            )


def resolve_experiment(cfg: ExperimentConfig, source: Path | None = None) -> Experiment:
    """Check ``cfg`` and resolve it into the experiment the runner executes; errors name the field."""
    from limt_lerobot.tasks.registry import INSTRUCTION_SPLITS, TARGET_TASKS, get_task

    where = f"experiment config {source}" if source else "experiment config"
    tasks = tuple(cfg.tasks or TARGET_TASKS)
    for t in tasks:
        get_task(t)
    name = cfg.name or (source.stem if source else "experiment")
    out = Path(cfg.output_dir or f"outputs/experiments/{name}").absolute()
    offline, filtered = cfg.data.offline, cfg.data.filtered
    if cfg.record is not None and offline is None:
        offline, filtered = out / "data" / "play", out / "data" / "play_filtered"
    if offline is None:
        raise KeyError(f"{where}, data: the field 'offline' is missing (or give a 'record' block)")
    budget = cfg.budget.as_dict()
    for k in BudgetConfig.REQUIRED:
        if k not in budget:
            raise KeyError(f"{where}, budget: the field {k!r} is missing")
    seeds = [int(s) for s in cfg.seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"{where}: seeds must be a non-empty list of distinct integers, got {seeds}")
    bad = [x for x in cfg.eval_sets if x not in INSTRUCTION_SPLITS]
    if bad:
        raise ValueError(
            f"{where}: eval_sets {bad} are not instruction splits ({', '.join(INSTRUCTION_SPLITS)})"
        )
    if cfg.table_set is not None and cfg.table_set not in cfg.eval_sets:
        raise ValueError(
            f"{where}: table_set {cfg.table_set!r} must be one of eval_sets {list(cfg.eval_sets)}"
        )
    methods = _resolve_methods(cfg, where)
    try:
        paper_methods(cfg.paper_rows)
    except (KeyError, ValueError) as exc:
        raise type(exc)(f"{where}: {exc.args[0]}") from None
    names = {m.name for m in methods}
    missing = {p: m for p, m in cfg.paper_rows.items() if m not in names}
    if missing:
        raise KeyError(f"{where}, paper_rows: {missing} name no method; methods: {sorted(names)}")
    return Experiment(
        name=name,
        output_dir=out,
        seeds=seeds,
        tasks=tasks,
        offline=Path(offline),
        filtered=Path(filtered or offline),
        env=dict(cfg.env or {"type": "limt_playtable"}),
        budget=budget,
        run=cfg.run,
        methods=methods,
        figures=cfg.figures,
        source=source,
        tier=cfg.tier,
        results_dir=Path(cfg.results_dir).absolute() if cfg.results_dir else None,
        eval_sets=tuple(cfg.eval_sets),
        table_set=cfg.table_set,
        record=cfg.record,
        paper_rows=dict(cfg.paper_rows),
    )


def load_experiment(
    path: str | Path, output_dir: str | Path | None = None, overrides: list[str] | None = None
) -> Experiment:
    """Read, check and resolve an experiment config file (its bases, then ``overrides`` on top)."""
    path = Path(path).absolute()
    args = list(overrides or []) + ([f"--output_dir={Path(output_dir).absolute()}"] if output_dir else [])
    return resolve_experiment(parse_config(path, args), path)
