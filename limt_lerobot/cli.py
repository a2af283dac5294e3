"""The ``limt`` command: ``limt train-online``, ``limt eval``, ``limt demo``.

Every subcommand is a draccus config, flags as in LeRobot's own commands (``--field=value``); ``train-online``
and ``eval`` go through ``lerobot.configs.parser.wrap`` (LeRobot's third-party plugins imported first, so
``--policy.path``,
``--policy.<field>=...``, ``--env.type=limt_playtable`` and ``--env.<field>=...`` work as in
``lerobot-train`` / ``lerobot-eval``)::

    limt train-online --policy.path=CKPT/pretrained_model --env.type=limt_playtable \\
        --dataset.root=DIR_filtered [--n_rollout=120] [--episode_steps=50] [--epochs=100] \\
        [--steps_per_epoch=200] [--eval_episodes=20] [--output_dir=outputs/online] [--resume=true]
    limt eval --policy.path=CKPT/pretrained_model --env.type=limt_playtable [--episodes_per_task=20] \\
        [--steps=50] [--random_baseline=true] [--task_switching='[turn_on_lightbulb,move_slider_left,move_slider_right]'] \\
        [--output_dir=outputs/eval]
    limt experiment --config_path=CONFIG.json [--output_dir=DIR] [--results_only=true] [--only_methods=A,B] [--only_seeds=0,1]
        (methods x seeds under one budget: pretrain, train online, evaluate; results.md; reruns skip finished runs)
    limt demo [--preset=default|tiny|PATH.json] [--out=outputs/demo] [--<preset field>=VALUE ...]
        (the whole pipeline: record play, pretrain, train online, evaluate, report.md; reruns resume)
    limt scripted-demo [--out=outputs/scripted] [--trials=20]     (the scripted controller on the target tasks)
    limt migrate-checkpoint PATH [--out=DIR]
        (rewrite an old checkpoint's config.json, e.g. LIMT's flat pre-nesting fields, so it loads as is)

Every flag of a subcommand is listed by ``limt <subcommand> --help``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

try:
    from lerobot.configs import parser
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
except ImportError:  # pragma: no cover
    parser = PreTrainedConfig = EnvConfig = None


@dataclass
class EvalCommandConfig:
    """``limt eval``: success with an instruction set; without ``--policy.path`` a random policy.

    ``instructions``: ``train``, ``dev``, ``test`` (limt_lerobot.tasks.registry: the development set is for every choice
    of recipe, lever and checkpoint, the test set for final tables only), ``val`` (the one validation
    instruction per task, the default as before), or a JSON file ``{task: [instruction, ...]}``. A set other than
    ``train`` that shares an instruction with the policy's training instructions is refused, naming them, unless
    ``allow_seen``.
    """

    env: EnvConfig | None = None
    policy: PreTrainedConfig | None = None
    output_dir: Path | None = None
    tasks: list[str] | None = None  # default: the policy's target tasks, else the paper's six
    instructions: str = "val"
    allow_seen: bool = (
        False  # evaluate on a held-out set that shares instructions with the policy's training ones
    )
    episodes_per_task: int = 20
    steps: int = 50  # T
    seed: int = 1000
    envs_per_task: int = 4
    random_baseline: bool = False  # also evaluate a random policy the same way
    task_switching: list[str] | None = (
        None  # a task sequence, e.g. [turn_on_lightbulb,move_slider_left,move_slider_right]
    )
    switch_steps: int | None = None  # steps per task of the sequence (default: steps)
    switch_repeats: int = 1
    switch_figure: str = "task_switching.png"  # .png strip or .gif, under output_dir
    torch_threads: int = 0  # torch intra-op threads (0: torch's default)
    progress: bool = True

    def __post_init__(self):
        if self.policy is None and parser is not None:
            path = parser.get_path_arg("policy")
            if path:
                self.policy = PreTrainedConfig.from_pretrained(
                    path, cli_overrides=parser.get_cli_overrides("policy") or []
                )
                self.policy.pretrained_path = Path(path)

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def run_eval(cfg: EvalCommandConfig) -> dict:
    """``limt eval``: writes ``OUTPUT/eval.json`` (and the task-switching figure); returns its content."""
    from lerobot.utils.random_utils import set_seed

    from limt_lerobot.evaluation.instruction_sets import load_instructions
    from limt_lerobot.evaluation.rollouts import PolicyActor, RandomActor, evaluate_policy
    from limt_lerobot.evaluation.switching import task_switching
    from limt_lerobot.factory import load_policy
    from limt_lerobot.tasks.registry import INSTRUCTION_SPLITS, TARGET_TASKS

    if cfg.env is None:
        raise ValueError("limt eval needs an env: --env.type=limt_playtable")
    split, given = cfg.instructions, None
    if split not in INSTRUCTION_SPLITS:
        if not Path(split).is_file():
            raise ValueError(
                f"--instructions={split!r} is neither a split ({', '.join(INSTRUCTION_SPLITS)}) nor a file"
            )
        given = load_instructions(split)
    out = Path(cfg.output_dir or Path("outputs/eval") / time.strftime("%Y-%m-%d/%H-%M-%S")).absolute()
    out.mkdir(parents=True, exist_ok=True)
    if cfg.torch_threads > 0:
        import torch

        torch.set_num_threads(cfg.torch_threads)
    set_seed(cfg.seed)
    actor, policy_type = None, "random"
    if cfg.policy is not None:
        policy = load_policy(cfg.policy.pretrained_path, config=cfg.policy)
        actor, policy_type = PolicyActor(policy, cfg.env), cfg.policy.type
    tasks = tuple(
        cfg.tasks
        or (list(given) if given is not None else None)
        or (getattr(cfg.policy, "target_tasks", None) if cfg.policy is not None else None)
        or TARGET_TASKS
    )
    doc: dict = {
        "policy": str(cfg.policy.pretrained_path) if cfg.policy is not None else None,
        "policy_type": policy_type,
        "env": cfg.env.type,
        "tasks": list(tasks),
        "instructions": cfg.instructions,
        "episodes_per_task": cfg.episodes_per_task,
        "steps": cfg.steps,
        "seed": cfg.seed,
    }
    kw = dict(
        split="val" if given is not None else split,
        instructions=given,
        tasks=tasks,
        episodes_per_task=cfg.episodes_per_task,
        steps=cfg.steps,
        seed=cfg.seed,
        n_envs=min(cfg.envs_per_task, cfg.episodes_per_task),
        progress=cfg.progress,
    )
    if actor is not None:
        kw["allow_seen"] = cfg.allow_seen
        doc["eval"] = evaluate_policy(actor, cfg.env, desc="eval policy", **kw).as_dict()
        print(
            f"policy ({cfg.instructions}): multi-task success {doc['eval']['multi_task']:.3f}  {_fmt(doc['eval']['per_task'])}"
        )
    if actor is None or cfg.random_baseline:
        doc["random_baseline"] = evaluate_policy(
            RandomActor(cfg.seed),
            cfg.env,
            desc="eval random",
            **{k: v for k, v in kw.items() if k != "allow_seen"},
        ).as_dict()
        print(
            f"random ({cfg.instructions}): multi-task success {doc['random_baseline']['multi_task']:.3f}  "
            f"{_fmt(doc['random_baseline']['per_task'])}"
        )
    if cfg.task_switching:
        doc["task_switching"] = task_switching(
            actor or RandomActor(cfg.seed),
            cfg.env,
            cfg.task_switching,
            steps_per_task=cfg.switch_steps or cfg.steps,
            repeats=cfg.switch_repeats,
            seed=cfg.seed + 7,
            out=out / cfg.switch_figure,
        )
        print(
            f"task switching: {doc['task_switching']['segment_success']} -> {doc['task_switching']['figure']}"
        )
    (out / "eval.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out / 'eval.json'}")
    return doc


def _fmt(per_task: dict) -> str:
    return ", ".join(f"{t} {v:.2f}" for t, v in per_task.items())


@dataclass
class MigrateCheckpointConfig:
    """``limt migrate-checkpoint PATH [--out=DIR]``: rewrite a checkpoint whose config uses field names of an
    older layout (LIMT's flat pre-nesting fields: ``vocab_size``, ``wm_layers``, ...) so it loads with plain
    ``from_pretrained`` / ``--policy.path`` / ``lerobot-eval``. Nothing migrates an old config on load.

    ``path``: a ``pretrained_model`` directory (config.json, model.safetensors, processors), a LeRobot checkpoint
    directory holding one (``checkpoints/last``), or the config.json itself (also given as the first argument).
    Its config.json and, when there, the ``policy`` of its train_config.json go through the policy class's
    ``migrate_fields`` (looked up in LeRobot's registry by the config's ``type``) and must then decode.
    In place, each file is rewritten atomically (a temporary file, then a rename) and its original kept as
    ``NAME.orig``; with ``out`` the directory is copied to the new directory ``out`` (whole or not at all) and the
    copy is migrated, leaving ``path`` untouched. A checkpoint already in the current layout is left as it is.
    """

    path: Path | None = None
    out: Path | None = None  # a new directory for the migrated copy (default: migrate in place)


class CheckpointMigrationError(Exception):
    """What ``limt migrate-checkpoint`` refuses: a missing checkpoint, an existing --out, an unknown type."""


def _migrated_policy(d: dict, where: str) -> dict:
    """``d`` (a policy config dict with its ``type``) through its class's ``migrate_fields``, checked to decode."""
    import draccus

    ptype = d.get("type")
    if ptype is None:
        raise CheckpointMigrationError(f"{where}: no 'type' field, so no policy class to migrate it with")
    try:
        cls = PreTrainedConfig.get_choice_class(ptype)
    except Exception as exc:
        raise CheckpointMigrationError(
            f"{where}: policy type {ptype!r} is not registered ({', '.join(PreTrainedConfig.get_known_choices())})"
        ) from exc
    migrate = getattr(cls, "migrate_fields", None)
    new = migrate(d) if migrate is not None else d
    if new != d:
        try:
            draccus.decode(PreTrainedConfig, new)
        except Exception as exc:
            raise CheckpointMigrationError(f"{where}: the migrated config does not decode: {exc}") from exc
    return new


def migrate_checkpoint(path: str | Path, out: str | Path | None = None) -> list[Path]:
    """Migrate the checkpoint at ``path`` (see ``MigrateCheckpointConfig``); returns the files rewritten (under
    ``out`` when given)."""
    import os
    import shutil

    from limt_lerobot.factory import ensure_plugins
    from limt_lerobot.io import atomic_write_bytes, atomic_write_json

    ensure_plugins()  # the policy types of the plugins (limt, mtsac, mbrl_st, lcbc)
    path = Path(path)
    root = path.parent if path.is_file() else path
    ckpt = next((d for d in (root, root / "pretrained_model") if (d / "config.json").is_file()), None)
    if ckpt is None:
        raise CheckpointMigrationError(f"{path}: no config.json there nor in {root / 'pretrained_model'}")
    changed: list[tuple[Path, dict]] = []
    config_file = ckpt / "config.json"
    config = json.loads(config_file.read_text())
    new = _migrated_policy(config, str(config_file))
    if new != config:
        changed.append((config_file, new))
    train_file = ckpt / "train_config.json"
    if train_file.is_file():
        train = json.loads(train_file.read_text())
        if isinstance(train.get("policy"), dict):
            policy = _migrated_policy(train["policy"], f"{train_file} (policy)")
            if policy != train["policy"]:
                changed.append((train_file, {**train, "policy": policy}))
    if out is None:
        for file, content in changed:
            backup = file.with_name(file.name + ".orig")
            if not backup.exists():  # a second run keeps the first original
                atomic_write_bytes(backup, file.read_bytes())
            atomic_write_json(file, content, indent=4)
        return [f for f, _ in changed]
    out = Path(out)
    if out.exists():
        raise CheckpointMigrationError(f"--out={out} exists; name a new directory")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        shutil.copytree(root, tmp)
        for file, content in changed:
            atomic_write_json(tmp / file.relative_to(root), content, indent=4)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / f.relative_to(root) for f, _ in changed]


def migrate_checkpoint_main(args: list[str]) -> int:
    """``limt migrate-checkpoint PATH [--out=DIR]`` (PATH may also be given as ``--path=PATH``)."""
    import draccus

    if args and not args[0].startswith("-"):
        args = [f"--path={args[0]}", *args[1:]]
    cfg = draccus.parse(MigrateCheckpointConfig, args=args, prog="limt migrate-checkpoint")
    if cfg.path is None:
        print(
            "limt migrate-checkpoint: name the checkpoint: limt migrate-checkpoint PATH [--out=DIR]",
            file=sys.stderr,
        )
        return 2
    try:
        files = migrate_checkpoint(cfg.path, cfg.out)
    except CheckpointMigrationError as exc:
        print(f"limt migrate-checkpoint: {exc}", file=sys.stderr)
        return 2
    if not files:
        print(
            f"{cfg.path}: already in the current layout, nothing to migrate"
            + (f" (copied to {cfg.out})" if cfg.out else "")
        )
    for f in files:
        kept = "" if cfg.out else f" (the original: {f.name}.orig)"
        print(f"migrated {f}{kept}")
    return 0


@contextlib.contextmanager
def _argv(prog: str, args: list[str]):
    """LeRobot's parser reads ``sys.argv``: show it the subcommand's arguments only."""
    saved = sys.argv
    sys.argv = [prog, *args]
    try:
        yield
    finally:
        sys.argv = saved


def _draccus(fn, config_cls, prog: str, args: list[str]):
    from lerobot.utils.utils import init_logging

    from limt_lerobot.factory import ensure_plugins

    init_logging()
    ensure_plugins()  # registers --policy.type=limt and --env.type=limt_playtable

    def entry(cfg):
        return fn(cfg)

    entry.__annotations__ = {"cfg": config_cls}
    with _argv(prog, args):
        return parser.wrap()(entry)()


def main(argv: list[str] | None = None) -> int:
    from limt_lerobot.data.instructions import SeenInstructionsError
    from limt_lerobot.envs.calvin import CalvinAssetsError, CalvinNotInstalledError

    try:
        return _main(argv)
    except (
        CalvinNotInstalledError,
        CalvinAssetsError,
        SeenInstructionsError,
    ) as exc:  # an install instruction, a named path or the seen instructions, no traceback
        print(f"limt: {exc}", file=sys.stderr)
        return 2


def _main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    cmd, rest = args[0], args[1:]
    if cmd == "train-online":
        from limt_lerobot.online.config import TrainOnlineConfig
        from limt_lerobot.online.trainer import train_online

        _draccus(train_online, TrainOnlineConfig, "limt train-online", rest)
        return 0
    if cmd == "eval":
        _draccus(run_eval, EvalCommandConfig, "limt eval", rest)
        return 0
    if cmd == "experiment":
        from limt_lerobot.runs.experiment import command

        return command.main(rest)
    if cmd == "demo":
        from limt_lerobot.runs import demo

        return demo.main(rest)
    if cmd == "migrate-checkpoint":
        return migrate_checkpoint_main(rest)
    if cmd == "scripted-demo":
        from limt_lerobot.envs import scripted_demo

        scripted_demo.main(rest)
        return 0
    print(
        f"limt: unknown command {cmd!r}; commands: train-online, eval, experiment, demo, scripted-demo, "
        "migrate-checkpoint (limt --help)",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
