"""An experiment's configuration: the draccus schema of its file, the files it inherits from, and the resolved
experiment the runner executes.

Resolving it into the experiment the runner executes is ``resolve``'s job.

A file may name a ``base`` file (relative to itself); it is the base with the file's own fields on top: mappings
merge key by key, ``methods`` merge by name (a new name is appended), other lists are replaced. Relative paths
are relative to the file that writes them. Then draccus decodes the result into :class:`ExperimentConfig`, with
command-line overrides on top (``--config_path=FILE --budget.epochs=4``), the way LeRobot parses its configs.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot.configs.default import WandBConfig

_PATH_FIELDS = ("output_dir", "results_dir")
_OWN_FIELDS = ("name", "output_dir", "results_dir")  # not inherited from a base file
SHARABLE_PARTS = ("tokenizer", "world_model")


@dataclass
class DataConfig:
    """The play data (``limt-dataset record-play``; with ``record``: OUTPUT_DIR/data/play) and D_filtered, mixed
    with the online buffer (``limt-dataset filter``; default: the play data)."""

    offline: str | None = None
    filtered: str | None = None


@dataclass
class RecordConfig:
    """Record the play data first, in the experiment's env (``limt-dataset record-play``, then ``filter``)."""

    episodes: int = 200  # annotated episodes (about four per play sequence)
    sequence_length: int = 360  # frames per play sequence
    workers: int = 2
    seed: int = 0


@dataclass
class BudgetConfig:
    """The online phase, the same for every method: epochs x (``n_rollout`` rollouts of ``episode_steps`` steps,
    ``steps_per_epoch`` updates of ``batch_size``), evaluated every epoch with ``eval_episodes`` rollouts per task.
    A field left unset takes ``limt train-online``'s default; a result file records the fields that are set."""

    epochs: int | None = None
    n_rollout: int | None = None
    episode_steps: int | None = None
    steps_per_epoch: int | None = None
    batch_size: int | None = None
    eval_episodes: int | None = None
    n_max: int | None = None  # online buffer cap, episodes
    p_max: float | None = None  # maximum online share of a batch
    eval_steps: int | None = None
    envs_per_task: int | None = None
    eval_envs_per_task: int | None = None
    rollout_sampling: bool | None = None
    eval_instructions: str | None = None  # the per-epoch evaluation's instruction split
    lr_schedule: str | None = None  # "constant" or "cosine" (every optimiser's rate to zero over the run)

    REQUIRED = ("epochs", "n_rollout", "episode_steps", "steps_per_epoch", "batch_size", "eval_episodes")

    def as_dict(self) -> dict:
        return {f.name: v for f in dataclasses.fields(self) if (v := getattr(self, f.name)) is not None}


@dataclass
class RunConfig:
    """How the runs execute (not what they compute)."""

    torch_threads: int = 0  # 0: torch's default
    progress: bool = False
    keep_checkpoints: int = 1
    log_freq: int = 0
    use_async_envs: bool = False


@dataclass
class FiguresConfig:
    tsne: bool = True  # MiniLM embeddings of the training, dev and test instructions
    imagined: str | None = (
        "auto"  # the method whose imagination is drawn ("auto": the first LIMT; null: none)
    )


@dataclass
class PretrainConfig:
    """``lerobot-train`` on the offline data before the online phase."""

    steps: int | None = None
    batch_size: int | None = None
    dataset: str = "offline"  # "offline" or "filtered"
    num_workers: int | None = None
    save_freq: int | None = None
    log_freq: int | None = None

    def as_dict(self) -> dict:
        return {f.name: v for f in dataclasses.fields(self) if (v := getattr(self, f.name)) is not None}


@dataclass
class MethodConfig:
    name: str = ""
    type: str | None = None  # a LeRobot policy type (limt, mtsac, mbrl_st, lcbc, ...)
    base: str | None = None  # another method whose type, policy, overrides and pretraining this one inherits
    policy: Any = None  # policy fields, or a lerobot-train config file whose ``policy`` block they are
    overrides: dict = field(default_factory=dict)  # fields on top of ``policy`` (nested parts merge)
    pretrain: PretrainConfig | None = None  # None: a fresh policy (or ``pretrained``)
    pretrained: str | None = None  # start from this checkpoint instead
    tokenizer_from: str | None = None  # MT-SAC:token: the frozen tokenizer of this LIMT method of the seed
    share_from: str | None = None  # start from parts of this LIMT method's pretrained checkpoint of the seed
    share: list[str] | None = None  # those parts: ["tokenizer"] or ["tokenizer", "world_model"]
    # policy fields changed for the online phase only (train-online's --policy.* flags), e.g. a learning rate
    online_overrides: dict = field(default_factory=dict)
    note: str | None = None  # one line for the levers table


@dataclass
class ExperimentConfig:
    """``limt experiment``: methods x seeds under one budget (pretrain, train online, evaluate), then results.md;
    a rerun skips finished runs and resumes the one that was cut (see ``configs/experiments/``)."""

    name: str | None = None
    tier: str | None = None
    output_dir: str | None = None  # default outputs/experiments/NAME
    results_dir: str | None = None  # one small JSON per finished run (committed); default OUTPUT_DIR/results
    seeds: list[int] = field(default_factory=list)
    tasks: list[str] | None = None  # default: the registry's target tasks
    data: DataConfig = field(default_factory=DataConfig)
    record: RecordConfig | None = None  # record the data into OUTPUT_DIR/data first (``limt demo``'s presets)
    env: dict = field(default_factory=lambda: {"type": "limt_playtable"})  # a LeRobot EnvConfig's fields
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    eval_sets: list[str] = field(
        default_factory=list
    )  # instruction splits the final checkpoint is evaluated on
    table_set: str | None = None  # the split of the main table (one of eval_sets); None: the last epoch's
    # the method that stands for a row of the paper's table when the names differ, e.g. {"LIMT": "LIMT:paper"}
    # where "LIMT" is not the paper's recipe; a row not named here is read by the method of its name
    paper_rows: dict[str, str] = field(default_factory=dict)
    run: RunConfig = field(default_factory=RunConfig)
    figures: FiguresConfig = field(default_factory=FiguresConfig)
    methods: list[MethodConfig] = field(default_factory=list)
    # the command's options
    results_only: bool = False  # only rewrite results.md and the figures from the finished runs
    only_methods: str | None = None  # run only these methods (comma-separated names); default: all
    only_seeds: str | None = None  # run only these seeds (comma-separated); default: all of the config's
    wandb: WandBConfig = field(default_factory=WandBConfig)  # one W&B run per method and seed


# ------------------------------------------------------------------------------------------------ files
def _absolute(value: str | None, base: Path) -> str | None:
    if value is None:
        return None
    p = Path(os.path.expanduser(str(value)))
    return str(p if p.is_absolute() else (base / p).resolve())


def _read(path: Path) -> dict:
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(
            f"experiment config {path} does not exist (see configs/experiments/cpu.json)"
        ) from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"experiment config {path} is not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"experiment config {path} must hold a JSON object")
    return raw


def _with_absolute_paths(raw: dict, base: Path) -> dict:
    raw = copy.deepcopy(raw)
    for k in _PATH_FIELDS:
        if raw.get(k) is not None:
            raw[k] = _absolute(raw[k], base)
    for k in ("offline", "filtered"):
        if (raw.get("data") or {}).get(k) is not None:
            raw["data"][k] = _absolute(raw["data"][k], base)
    for m in raw.get("methods") or []:
        if isinstance(m.get("policy"), str):
            m["policy"] = _absolute(m["policy"], base)
        if m.get("pretrained") is not None:
            m["pretrained"] = _absolute(m["pretrained"], base)
    return raw


def deep_merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``; nested dicts merge key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _merge_files(base: dict, over: dict) -> dict:
    out = deep_merge(
        {k: v for k, v in base.items() if k != "methods"}, {k: v for k, v in over.items() if k != "methods"}
    )
    methods = [dict(m) for m in base.get("methods") or []]
    index = {m.get("name"): i for i, m in enumerate(methods)}
    for m in over.get("methods") or []:
        if m.get("name") in index:
            methods[index[m["name"]]] = deep_merge(methods[index[m["name"]]], m)
        else:
            methods.append(m)
    out["methods"] = methods
    return out


def read_config_file(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """The file as one JSON object: its bases applied, its paths absolute; its name and folders are its own
    (``name`` defaults to the file's stem, the folders to ``outputs/experiments/NAME``)."""
    path = Path(path).absolute()
    if path in _seen:
        raise ValueError(f"experiment configs inherit in a circle: {' -> '.join(map(str, (*_seen, path)))}")
    raw = _with_absolute_paths(_read(path), path.parent)
    base = raw.pop("base", None)
    if base is not None:
        inherited = read_config_file(_absolute(base, path.parent), (*_seen, path))
        for (
            k
        ) in _OWN_FIELDS:  # a file's name and folders are its own: two configs never share runs by accident
            inherited.pop(k, None)
        raw = _merge_files(inherited, raw)
    raw["name"] = raw.get("name") or path.stem
    return raw


def parse_config(path: str | Path, overrides: list[str] | None = None) -> ExperimentConfig:
    """The file (its bases applied) decoded by draccus, the command line's ``--field=value`` on top."""
    import draccus

    raw = read_config_file(path)
    with tempfile.TemporaryDirectory() as tmp:
        merged = Path(tmp) / "experiment.json"
        merged.write_text(json.dumps(raw))
        try:
            return draccus.parse(ExperimentConfig, config_path=str(merged), args=list(overrides or []))
        except draccus.utils.DecodingError as exc:
            raise KeyError(f"experiment config {Path(path).absolute()}: {exc}") from None
