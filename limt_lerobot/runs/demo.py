"""``limt demo``: the whole pipeline on the built-in play table (or CALVIN's scene D), ending in ``OUT/report.md``.

The preset's ``env`` decides where: ``limt_playtable`` (default) or ``calvin`` (calvin_env's scene D, ``make
calvin``: play recorded there with CALVIN's own directives, rewards with scene D's geometry, fine-tuning and
evaluation there with CALVIN's validation directives; ``configs/demo_calvin.json``).

Phases (each a command a user can run by hand; the report lists them as run):

1. ``record``: play data with the scripted expert (``limt-dataset record-play``): annotated windows in
   ``OUT/data/play`` and the unsegmented play beside it;
2. ``filter``: D_filtered, the target-task episodes (``limt-dataset filter``), for the online phase;
3. ``pretrain``: LeRobot's trainer through LIMT's offline stages (``lerobot-train --config_path=configs/cpu.json``
   with the preset's step counts; ``cache_dataset`` keeps the data in memory) into ``OUT/pretrain``, the
   offline policy;
4. ``online``: ``limt train-online`` from the offline policy into ``OUT/online``;
5. ``evaluate``: the random policy, the pretrained and the final checkpoint, each with the held-out
   validation instructions from the same start states (``limt_lerobot.evaluation.rollouts.evaluate_policy``):
   ``OUT/eval/{random,pretrained,final}.json``;
6. ``report``: ``OUT/report.md`` (success per task and multi-task, wall time per phase, the commands) and
   ``OUT/success_curves.png`` (``limt_lerobot.evaluation.viz``).

The budget knobs (episodes, steps, epochs, rollouts) are one ``DemoPreset``: ``configs/demo.json`` (the
default, sized for about 30 minutes on 2 cores) or ``configs/demo_<name>.json`` (``tiny``: the test's).

Resuming: ``OUT/demo_state.json`` records a fingerprint of each phase's settings and inputs. A phase whose
output is complete and whose fingerprint matches is skipped; an interrupted one continues (record-play's
finished shards, lerobot-train's and train-online's last checkpoints); a phase whose settings changed is
redone from scratch, and so is everything after it. Rerunning the same command after a kill resumes.

Command line: ``limt demo [--preset=default|tiny|PATH.json] [--out=outputs/demo] [--<preset field>=VALUE ...]``
(``limt demo --help`` lists every field).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from limt_lerobot.io import atomic_write_json
from limt_lerobot.runs.phases import (
    REPO_ROOT,
    Phase,
    PhaseError,
    PhaseRunner,
    console_command,
    fingerprint,
    format_seconds,
    lerobot_train,
    lerobot_train_step,
    offline_env,
    run_logged,
)

CONFIG_DIR = REPO_ROOT / "configs"
STATE_FILE = "demo_state.json"
REPORT_FILE = "report.md"
CURVES_FILE = "success_curves.png"
PHASES = ("record", "filter", "pretrain", "online", "evaluate")
POLICIES = ("random", "pretrained", "final")
EVAL_SEED_OFFSET = 10_000


class DemoError(RuntimeError):
    """A phase failed or the demo was misconfigured; the message says what to do."""


# ------------------------------------------------------------------------------------------------ preset
ENVS = {"limt_playtable": "playtable", "calvin": "calvin_d"}  # env type -> the geometry its rewards use
ENV_TITLES = {"limt_playtable": "the built-in play table", "calvin": "CALVIN's environment D (calvin_env)"}


@dataclass
class DemoPreset:
    """Every budget knob of the demo. ``configs/demo.json`` is the default, ``configs/demo_tiny.json`` the test's."""

    name: str
    # 1. record-play
    episodes: int  # annotated episodes (about four per 360-frame play sequence)
    sequence_length: int  # frames per play sequence
    record_workers: int
    # 3. lerobot-train (stage boundaries: tokenizer, + world model, + filtered; the rest is the actor-critic)
    train_steps: int
    tokenizer_steps: int
    world_model_steps: int
    filtered_steps: int
    train_batch_size: int
    # 4. train-online
    epochs: int
    n_rollout: int  # rollouts per epoch, spread over the tasks
    episode_steps: int  # T of a rollout
    steps_per_epoch: int  # updates per epoch
    online_batch_size: int  # windows per update
    online_eval_episodes: (
        int  # per task, train-online's curve; 0: the evaluate phase measures every epoch's policy
    )
    envs_per_task: int
    # 5. evaluation (the paper: 20 rollouts per task, T = 50)
    eval_episodes: int
    eval_steps: int
    online_overrides: list[str] = field(default_factory=list)  # extra train-online flags
    train_config: str = "configs/cpu.json"  # relative to the repository root
    train_overrides: list[str] = field(default_factory=list)  # extra lerobot-train flags
    tasks: list[str] | None = None  # default: the six target tasks
    env: str = (
        "limt_playtable"  # where to record, fine-tune and evaluate: limt_playtable or calvin (make calvin)
    )
    seed: int = 0
    torch_threads: int = 0  # torch intra-op threads in every phase (0: torch's default)
    description: str = ""

    def __post_init__(self):
        from limt_lerobot.tasks.registry import get_task

        for name in (
            "episodes",
            "sequence_length",
            "record_workers",
            "train_steps",
            "train_batch_size",
            "n_rollout",
            "episode_steps",
            "steps_per_epoch",
            "online_batch_size",
            "envs_per_task",
            "eval_episodes",
            "eval_steps",
        ):
            if int(getattr(self, name)) < 1:
                raise DemoError(f"preset {self.name!r}: {name} must be >= 1, got {getattr(self, name)!r}")
        if (
            self.epochs < 0
            or self.online_eval_episodes < 0
            or min(self.tokenizer_steps, self.world_model_steps, self.filtered_steps) < 0
        ):
            raise DemoError(f"preset {self.name!r}: epochs and stage steps must be >= 0")
        for t in self.tasks or ():
            get_task(t)
        if self.env not in ENVS:
            raise DemoError(f"preset {self.name!r}: env must be one of {', '.join(ENVS)}, got {self.env!r}")

    @property
    def reward_geometry(self) -> str:
        return ENVS[self.env]

    @property
    def task_list(self) -> tuple[str, ...]:
        from limt_lerobot.tasks.registry import TARGET_TASKS

        return tuple(self.tasks or TARGET_TASKS)

    def train_config_path(self) -> Path:
        p = Path(self.train_config)
        return p if p.is_absolute() else REPO_ROOT / p


def preset_path(name_or_path: str) -> Path:
    """``default`` -> configs/demo.json, ``NAME`` -> configs/demo_NAME.json, else a JSON file path."""
    p = Path(name_or_path)
    if p.suffix == ".json" or p.exists():
        return p
    return CONFIG_DIR / ("demo.json" if name_or_path == "default" else f"demo_{name_or_path}.json")


def load_preset(name_or_path: str = "default", overrides: dict | None = None) -> DemoPreset:
    path = preset_path(name_or_path)
    if not path.is_file():
        known = sorted(
            p.stem.replace("demo_", "").replace("demo", "default") for p in CONFIG_DIR.glob("demo*.json")
        )
        raise DemoError(
            f"no demo preset {name_or_path!r} ({path} does not exist); known presets: {', '.join(known)}"
        )
    data = json.loads(path.read_text())
    data.update(overrides or {})
    names = {f.name for f in dataclasses.fields(DemoPreset)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise DemoError(f"{path}: unknown preset keys {unknown}; known: {', '.join(sorted(names))}")
    try:
        return DemoPreset(**data)
    except TypeError as exc:
        raise DemoError(f"{path}: {exc}") from None


class Demo:
    """One demo run in ``out`` with ``preset``; ``run()`` does the phases that are not complete."""

    def __init__(self, preset: DemoPreset, out: str | Path, verbose: bool = True):
        self.preset = preset
        self.out = Path(out).absolute()
        self.verbose = verbose  # the commands' own output on the terminal too (always in OUT/logs/)
        self.bin = Path(sys.executable).parent
        self.data = self.out / "data" / "play"
        self.filtered = self.out / "data" / "play_filtered"
        self.pretrain_dir = self.out / "pretrain"
        self.online_dir = self.out / "online"
        self.eval_dir = self.out / "eval"
        self.logs = self.out / "logs"
        self.runner = PhaseRunner(
            self.out / STATE_FILE,
            say=self._say,
            extra_state=lambda: {"preset": dataclasses.asdict(self.preset)},
        )
        self.state = self.runner.state
        self.fingerprints = self._fingerprints()

    # ------------------------------------------------------------ fingerprints: a phase's settings + its inputs'
    def _fingerprints(self) -> dict[str, str]:
        p = self.preset
        cfg_text = p.train_config_path().read_text() if p.train_config_path().is_file() else p.train_config
        fp = {"record": fingerprint("record", p.episodes, p.sequence_length, p.seed)}
        fp["filter"] = fingerprint("filter", fp["record"])
        fp["pretrain"] = fingerprint(
            "pretrain",
            fp["record"],
            cfg_text,
            p.train_steps,
            p.tokenizer_steps,
            p.world_model_steps,
            p.filtered_steps,
            p.train_batch_size,
            p.train_overrides,
            p.seed,
        )
        fp["online"] = fingerprint(
            "online",
            fp["pretrain"],
            fp["filter"],
            p.online_overrides,
            p.epochs,
            p.n_rollout,
            p.episode_steps,
            p.steps_per_epoch,
            p.online_batch_size,
            p.online_eval_episodes,
            p.envs_per_task,
            p.task_list,
            p.seed,
        )
        fp["evaluate"] = fingerprint(
            "evaluate", fp["online"], p.eval_episodes, p.eval_steps, p.task_list, p.seed
        )
        return fp

    def _phase_outputs(self, name: str) -> list[Path]:
        return {
            "record": [self.out / "data"],
            "filter": [self.filtered],
            "pretrain": [self.pretrain_dir],
            "online": [self.online_dir],
            "evaluate": [self.eval_dir],
        }[name]

    # ------------------------------------------------------------ the run
    def phases(self) -> list[Phase]:
        steps = {
            "record": (self._record, self._record_done),
            "filter": (self._filter, self._filter_done),
            "pretrain": (self._pretrain, self._pretrain_done),
            "online": (self._online, self._online_done),
            "evaluate": (self._evaluate, self._evaluate_done),
        }
        return [
            Phase(name, run, done, self.fingerprints[name], self._phase_outputs(name), self._describe(name))
            for name, (run, done) in steps.items()
        ]

    def run(self) -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(exist_ok=True)
        t_start = time.perf_counter()
        try:
            self.runner.run(self.phases())
        except PhaseError as exc:
            raise DemoError(f"{exc}\nRerun the same `limt demo` command to resume.") from exc
        report = self._report()
        self._say(
            f"demo finished in {format_seconds(time.perf_counter() - t_start)} (this run); report: {report}"
        )
        return report

    def _describe(self, name: str) -> str:
        p = self.preset
        return {
            "record": f"record-play, {p.episodes} annotated episodes of the scripted expert "
            f"(workers: {p.record_workers})",
            "filter": "the target-task episodes (D_filtered)",
            "pretrain": f"lerobot-train {p.train_config}, {p.train_steps} updates (tokenizer {p.tokenizer_steps}, "
            f"world model {p.world_model_steps}, filtered {p.filtered_steps}, then actor-critic)",
            "online": f"train-online, {p.epochs} epochs x ({p.n_rollout} rollouts of {p.episode_steps} steps, "
            f"{p.steps_per_epoch} updates)",
            "evaluate": f"random / pretrained{' / every epoch' if p.online_eval_episodes == 0 and p.epochs > 1 else ''}"
            f" / final, {p.eval_episodes} rollouts per task x {p.eval_steps} steps, validation instructions",
        }[name]

    def _say(self, text: str) -> None:
        print(f"limt demo: {text}", flush=True)

    # ------------------------------------------------------------ subprocesses
    def _env(self) -> dict:
        return offline_env(self.preset.torch_threads)

    def _run(self, phase: str, script: str, module: str, args: list[str]) -> None:
        """Run ``script args``, its output to ``OUT/logs/<phase>.log`` (and the terminal when verbose)."""
        self.runner.record_command(phase, " ".join([script, *args]))
        run_logged(
            console_command(script, module) + list(args),
            self.logs / f"{phase}.log",
            env=self._env(),
            cwd=REPO_ROOT,
            echo=self.verbose,
            what=f"phase {phase}: {script}",
        )

    # ------------------------------------------------------------ 1. record
    def _record_done(self) -> bool:
        play = self.data.parent / "play-play"  # record-play publishes it first, the annotated set last
        return (play / "meta" / "info.json").is_file() and (self.data / "meta" / "info.json").is_file()

    def _record(self) -> None:
        p = self.preset
        self._run(
            "record",
            "limt-dataset",
            "dataset_tools.cli",
            [
                "record-play",
                "--out",
                str(self.data),
                "--episodes",
                str(p.episodes),
                "--workers",
                str(p.record_workers),
                "--seed",
                str(p.seed),
                "--sequence_length",
                str(p.sequence_length),
                "--env",
                "calvin" if p.env == "calvin" else "playtable",
            ],
        )

    # ------------------------------------------------------------ 2. filter
    def _filter_done(self) -> bool:
        return (self.filtered / "meta" / "info.json").is_file()

    def _filter(self) -> None:
        self._run(
            "filter",
            "limt-dataset",
            "dataset_tools.cli",
            ["filter", "--src", str(self.data), "--out", str(self.filtered)],
        )

    # ------------------------------------------------------------ 3. pretrain
    @property
    def pretrained_model(self) -> Path:
        return self.pretrain_dir / "checkpoints" / "last" / "pretrained_model"

    def _pretrain_done(self) -> bool:
        return (
            lerobot_train_step(self.pretrain_dir) == self.preset.train_steps
            and (self.pretrained_model / "model.safetensors").is_file()
        )

    def _pretrain(self) -> None:
        p = self.preset
        args = [
            f"--config_path={p.train_config_path()}",
            "--dataset.repo_id=local/play",
            f"--dataset.root={self.data}",
            "--dataset.video_backend=pyav",  # the demo's datasets hold images; this skips the torchcodec probe
            f"--steps={p.train_steps}",
            f"--batch_size={p.train_batch_size}",
            f"--save_freq={max(1, p.train_steps // 4)}",
            f"--seed={p.seed}",
            "--wandb.enable=false",
            f"--policy.tokenizer_steps={p.tokenizer_steps}",
            f"--policy.world_model_steps={p.world_model_steps}",
            f"--policy.filtered_steps={p.filtered_steps}",
            f"--policy.reward_geometry={p.reward_geometry}",
            *p.train_overrides,
        ]
        self.runner.record_command(
            "pretrain", " ".join(["lerobot-train", *args, f"--output_dir={self.pretrain_dir}"])
        )
        lerobot_train(
            self.pretrain_dir,
            args,
            self.logs / "pretrain.log",
            env=self._env(),
            cwd=REPO_ROOT,
            echo=self.verbose,
            say=self._say,
            what="phase pretrain: lerobot-train",
        )

    @property
    def offline_model(self) -> Path:
        """The policy the online phase starts from (and the demo evaluates as "pretrained")."""
        return self.pretrained_model

    # ------------------------------------------------------------ 4. online
    @property
    def final_model(self) -> Path:
        return self.online_dir / "checkpoints" / "last" / "pretrained_model"

    def _online_epoch(self) -> int | None:
        from limt_lerobot.online.checkpoints import find_last_checkpoint, read_loop_state

        ckpt = find_last_checkpoint(self.online_dir)
        return None if ckpt is None else int(read_loop_state(ckpt)["epoch"])

    def _online_done(self) -> bool:
        return self._online_epoch() == self.preset.epochs and (self.online_dir / "metrics.json").is_file()

    def _online(self) -> None:
        p = self.preset
        resume = self._online_epoch() is not None
        if not resume and self.online_dir.exists():  # no complete checkpoint: start over
            shutil.rmtree(self.online_dir)
        self._run(
            "online",
            "limt",
            "limt_lerobot.cli",
            [
                "train-online",
                f"--policy.path={self.offline_model}",
                f"--env.type={p.env}",
                f"--dataset.root={self.filtered}",
                f"--output_dir={self.online_dir}",
                f"--epochs={p.epochs}",
                f"--n_rollout={p.n_rollout}",
                f"--episode_steps={p.episode_steps}",
                f"--steps_per_epoch={p.steps_per_epoch}",
                f"--batch_size={p.online_batch_size}",
                f"--eval_episodes={p.online_eval_episodes}",
                f"--envs_per_task={p.envs_per_task}",
                f"--tasks=[{','.join(p.task_list)}]",
                f"--seed={p.seed}",
                "--random_baseline=false",  # the evaluate phase measures it, with more rollouts
                f"--torch_threads={p.torch_threads}",
                *p.online_overrides,
                *(["--resume=true"] if resume else []),
            ],
        )

    # ------------------------------------------------------------ 5. evaluate (in process: one code path, three actors)
    def _eval_file(self, name: str) -> Path:
        return self.eval_dir / f"{name}.json"

    def _epoch_models(self) -> list[tuple[str, Path]]:
        """(name, model) of the online epochs before the last ("epoch_k"), when train-online does not evaluate each
        epoch: the evaluate phase measures them for the curve, as it measures the others."""
        from limt_lerobot.online.checkpoints import checkpoint_complete, read_loop_state

        if self.preset.online_eval_episodes > 0 or not (self.online_dir / "checkpoints").is_dir():
            return []
        out = []
        for d in sorted((self.online_dir / "checkpoints").iterdir(), key=lambda d: d.name):
            if d.name.isdigit() and not d.is_symlink() and checkpoint_complete(d):
                epoch = int(read_loop_state(d)["epoch"])
                if 0 < epoch < self.preset.epochs:
                    out.append((f"epoch_{epoch}", d / "pretrained_model"))
        return out

    def _evaluate_done(self) -> bool:
        return all(self._eval_file(n).is_file() for n in [*POLICIES, *(n for n, _ in self._epoch_models())])

    def _evaluate(self) -> None:
        import torch
        from lerobot.envs.configs import EnvConfig

        from limt_lerobot.evaluation.rollouts import PolicyActor, RandomActor, evaluate_policy
        from limt_lerobot.factory import ensure_plugins, load_policy

        p = self.preset
        ensure_plugins()
        env_cfg = EnvConfig.get_choice_class(p.env)()
        threads = torch.get_num_threads()
        if p.torch_threads > 0:
            torch.set_num_threads(p.torch_threads)
        seed = p.seed + EVAL_SEED_OFFSET
        try:
            for name, path in (
                ("random", None),
                ("pretrained", self.offline_model),
                *self._epoch_models(),
                ("final", self.final_model),
            ):
                if self._eval_file(name).is_file():
                    continue
                if path is None:
                    actor = RandomActor(seed)
                else:
                    actor = PolicyActor(load_policy(path), env_cfg)
                res = evaluate_policy(
                    actor,
                    env_cfg,
                    tasks=p.task_list,
                    episodes_per_task=p.eval_episodes,
                    steps=p.eval_steps,
                    seed=seed,
                    n_envs=min(4, p.eval_episodes),
                    progress=self.verbose,
                    desc=f"eval {name}",
                )
                atomic_write_json(
                    self._eval_file(name),
                    {"policy": name, "path": str(path) if path else None, "seed": seed, **res.as_dict()},
                )
                self._say(f"evaluate {name}: multi-task success {res.multi_task:.3f}")
        finally:
            torch.set_num_threads(threads)
        self.state["phases"]["evaluate"]["commands"] = [
            "# evaluate: the demo runs this in process, the same way for the final model; equivalent to",
            f"limt eval --policy.path={self.offline_model} --env.type={p.env} --random_baseline=true "
            f"--episodes_per_task={p.eval_episodes} --steps={p.eval_steps} --seed={seed} "
            f"--tasks=[{','.join(p.task_list)}]",
        ]

    # ------------------------------------------------------------ 6. report
    def _report(self) -> Path:
        from limt_lerobot.evaluation.viz import plot_success_curves

        p = self.preset
        evals = {n: json.loads(self._eval_file(n).read_text()) for n in POLICIES}
        metrics_path = self.online_dir / "metrics.json"
        history = json.loads(metrics_path.read_text()).get("history", []) if metrics_path.is_file() else []
        if p.online_eval_episodes == 0:  # the curve: this phase's evaluations of every epoch's policy
            measured = {0: evals["pretrained"], p.epochs: evals["final"]}
            measured.update(
                {
                    int(n.split("_")[1]): json.loads(self._eval_file(n).read_text())
                    for n, _ in self._epoch_models()
                }
            )
            history = [{**h, "eval": measured.get(int(h["epoch"]))} for h in history]
        curves = plot_success_curves(
            history,
            self.out / CURVES_FILE,
            baseline=evals["random"],
            title="LIMT demo: online fine-tuning, success with validation instructions",
        )
        phases = self.state["phases"]
        total = sum(float(phases.get(n, {}).get("seconds") or 0.0) for n in PHASES)
        lines = [
            f"# LIMT demo: the whole pipeline in {ENV_TITLES[p.env]}",
            "",
            f"Preset `{p.name}` ({p.description or 'see the settings below'}). Machine: {os.cpu_count()} CPUs"
            f"{', CUDA' if _cuda() else ''}. Wall time of the phases: **{format_seconds(total)}**. "
            f"Written {time.strftime('%Y-%m-%d %H:%M:%S')}.",
            "",
            "## Success with the held-out validation instructions",
            "",
            f"{p.eval_episodes} rollouts per task of at most {p.eval_steps} steps from feasible start states, the same "
            f"start states for every policy (seed {p.seed + EVAL_SEED_OFFSET}); a rollout succeeds if the task's "
            "success rule holds at any step. Multi-task success is the mean over the tasks.",
            "",
            "| task | random policy | pretrained (offline) | final (after online) |",
            "|---|---|---|---|",
        ]
        for t in p.task_list:
            rates = " | ".join(f"{evals[n]['per_task'].get(t, float('nan')):.2f}" for n in POLICIES)
            lines.append(f"| {t} | {rates} |")
        lines.append(
            "| **multi-task** | " + " | ".join(f"**{evals[n]['multi_task']:.3f}**" for n in POLICIES) + " |"
        )
        lines += [
            "",
            "## Online fine-tuning",
            "",
            f"![success curves]({curves.name})",
            "",
            (
                f"Per epoch: {p.online_eval_episodes} validation rollouts per task (epoch 0 = the pretrained "
                "policy; the dashed line is the random policy above)."
                if p.online_eval_episodes
                else f"Per epoch: the policy after that epoch under the evaluation above ({p.eval_episodes} rollouts per "
                "task, the same start states; epoch 0 = the pretrained policy, the last = the final one; the "
                "dashed line is the random policy)."
            ),
            "",
        ]
        if history:
            lines += ["| epoch | updates | online episodes | multi-task success |", "|---|---|---|---|"]
            for h in history:
                if h.get("eval"):
                    lines.append(
                        f"| {h['epoch']} | {h.get('step', 0)} | {h.get('buffer_episodes', 0)} | "
                        f"{h['eval']['multi_task']:.3f} |"
                    )
            lines.append("")
        lines += [
            "## Data",
            "",
            f"Play data: {_counts(self.data)} (annotated windows), "
            f"{_counts(self.data.parent / 'play-play')} (the unsegmented play); "
            f"D_filtered: {_counts(self.filtered)}.",
            "",
        ]
        lines += ["## Phases", "", "| phase | what | wall time | output |", "|---|---|---|---|"]
        outputs = {
            "record": self.data,
            "filter": self.filtered,
            "pretrain": self.pretrained_model,
            "online": self.final_model,
            "evaluate": self.eval_dir,
        }
        for n in PHASES:
            ph = phases.get(n, {})
            lines.append(
                f"| {n} | {self._describe(n)} | {format_seconds(ph.get('seconds'))} | "
                f"`{_rel(outputs[n], self.out)}` |"
            )
        lines += [
            "",
            f"Total: {format_seconds(total)} (a phase skipped on a rerun keeps the time it took when it ran).",
            "",
            "## Commands",
            "",
            "```bash",
        ]
        for n in PHASES:
            lines += phases.get(n, {}).get("commands", [])
        lines += [
            "```",
            "",
            "## Preset",
            "",
            "```json",
            json.dumps(dataclasses.asdict(p), indent=2),
            "```",
            "",
        ]
        path = self.out / REPORT_FILE
        path.write_text("\n".join(lines))
        return path


def _counts(root: Path) -> str:
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
        return f"{info['total_episodes']} episodes, {info['total_frames']} frames"
    except (OSError, ValueError, KeyError):
        return "(missing)"


def _rel(path: Path, root: Path) -> str:
    try:
        return str(path.relative_to(root))
    except ValueError:
        return str(path)


def _cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except ImportError:  # pragma: no cover
        return False


def run_demo(
    preset: DemoPreset | str = "default", out: str | Path = "outputs/demo", verbose: bool = True
) -> Path:
    """Run (or resume) the demo; returns the report's path."""
    if isinstance(preset, str):
        preset = load_preset(preset)
    return Demo(preset, out, verbose=verbose).run()


@dataclass
class DemoCommandConfig(DemoPreset):
    """``limt demo``: a preset's fields (``--preset=default|tiny|calvin|PATH.json``), any of them overridden on
    the command line (``--seed=1 --epochs=2``), and where the run goes."""

    # output folder; a rerun with the same settings resumes
    out: Path = Path("outputs/demo")
    # only the phase lines on the terminal (the commands always log to OUT/logs/)
    quiet: bool = False

    def preset(self) -> DemoPreset:
        names = {f.name for f in dataclasses.fields(DemoPreset)}
        return DemoPreset(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


def parse_demo_args(args: list[str]) -> DemoCommandConfig:
    """``--preset`` chooses the preset file (as LeRobot's ``--policy.path`` is read before its parser runs);
    draccus then reads that file and the command line's overrides."""
    import draccus

    preset, rest = "default", []
    it = iter(args)
    for a in it:
        if a == "--preset":
            preset = next(it, "default")
        elif a.startswith("--preset="):
            preset = a.split("=", 1)[1]
        else:
            rest.append(a)
    path = preset_path(preset)
    if not path.is_file():
        load_preset(preset)  # the error that names the known presets
    return draccus.parse(DemoCommandConfig, config_path=path, args=rest, prog="limt demo")


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = parse_demo_args(args)
        report = run_demo(cfg.preset(), cfg.out, verbose=not cfg.quiet)
    except DemoError as exc:
        print(f"limt demo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("limt demo: interrupted; rerun the same command to resume.", file=sys.stderr)
        return 130
    sections = report.read_text().split("\n## ")
    print("\n## ".join(sections[:2]).strip())  # the title and the success table; the rest is in the file
    print(f"\nfull report: {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
