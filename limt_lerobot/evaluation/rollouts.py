"""Evaluation: vectorised rollouts with the validation instructions, per-task and multi-task success, and a
random-policy baseline measured the same way (task switching: ``switching``; instruction sets:
``instruction_sets``).

The rule (DESIGN.md, "Evaluation"): a rollout succeeds if the task's success predicate holds at any step
within T steps from a feasible start state; multi-task success is the mean over the target tasks of the
per-task success rates (the paper: 20 rollouts per task, T = 50, the validation instruction).

Everything runs on an env built from a LeRobot ``EnvConfig`` through its ``create_envs`` (LeRobot's
multi-task layout: one vector env per task), so ``--env.type=limt_playtable`` and, later, CALVIN go
through the same code. The config is copied (``limt_lerobot.factory.derive_env_config``) with the fields
the play table's config has (``task`` = the tasks, ``instruction_split``, ``terminate_on_success=False``,
``episode_length`` = T + 1: the loop counts the T steps itself, so no auto-reset happens inside a rollout).

Actors have ``reset()`` and ``act(raw_obs, instructions) -> (N, 7)`` on the vector env's raw
observations. ``PolicyActor`` turns them into a policy batch exactly as ``lerobot-eval`` does
(``preprocess_observation``, the env's processors, the checkpoint's pre/post-processors, ``task`` = the
instructions, ``select_action`` under inference mode); ``RandomActor`` samples uniform actions.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from limt_lerobot.evaluation.instruction_sets import check_held_out
from limt_lerobot.factory import derive_env_config, make_policy_processors, no_split_note
from limt_lerobot.tasks.registry import TARGET_TASKS

RECORD_KEYS = ("pixels", "robot_obs", "scene_obs")


# ------------------------------------------------------------------------------------------------ actors
class Actor(Protocol):
    def reset(self) -> None: ...

    def act(self, raw_obs: dict[str, np.ndarray], instructions: list[str]) -> np.ndarray:
        """Raw vector-env observations (N, ...) and N instructions -> actions (N, 7)."""
        ...


class RandomActor:
    """Uniform random actions in [-1, 1]^7 (the gripper is binarised by the env): the baseline."""

    def __init__(self, seed: int = 0, action_dim: int = 7):
        self.rng = np.random.default_rng(seed)
        self.action_dim = action_dim

    def reset(self) -> None:
        pass

    def act(self, raw_obs, instructions):
        n = len(instructions)
        return self.rng.uniform(-1.0, 1.0, (n, self.action_dim)).astype(np.float32)


class PolicyActor:
    """A LeRobot policy acting on raw env observations, through the same processors as ``lerobot-eval``.

    ``sample=True`` asks the policy to sample its actions (``select_action(batch, sample=True)``; LIMT draws
    from the actor's distribution instead of taking its mode): the online loop collects data that way.
    """

    def __init__(self, policy, env_cfg, preprocessor=None, postprocessor=None, sample: bool = False):
        from lerobot.envs import make_env_pre_post_processors

        self.policy = policy
        self.sample = bool(sample)
        if preprocessor is None or postprocessor is None:
            preprocessor, postprocessor = make_policy_processors(policy)
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.env_preprocessor, self.env_postprocessor = make_env_pre_post_processors(
            env_cfg=env_cfg, policy_cfg=policy.config
        )

    def reset(self) -> None:
        self.policy.reset()

    def act(self, raw_obs, instructions):
        import torch
        from lerobot.envs.utils import preprocess_observation
        from lerobot.utils.constants import ACTION

        obs = preprocess_observation({k: v for k, v in raw_obs.items()})
        obs["task"] = list(instructions)
        obs = self.env_preprocessor(obs)
        obs = self.preprocessor(obs)
        was_training = self.policy.training
        self.policy.eval()
        try:
            with torch.inference_mode():
                action = (
                    self.policy.select_action(obs, sample=True)
                    if self.sample
                    else self.policy.select_action(obs)
                )
        finally:
            self.policy.train(was_training)
        action = self.postprocessor(action)
        action = self.env_postprocessor({ACTION: action})[ACTION]
        return action.to("cpu").numpy()


# ------------------------------------------------------------------------------------------------ envs
class TaskEnvs:
    """One vector env of ``n_envs`` sub-envs per task, made by ``env_cfg.create_envs`` (close() when done)."""

    def __init__(
        self,
        env_cfg,
        tasks: Sequence[str],
        n_envs: int,
        split: str = "val",
        max_steps: int = 50,
        use_async_envs: bool = False,
        terminate_on_success: bool = False,
    ):
        self.tasks = tuple(tasks)
        has_split = "instruction_split" in {f.name for f in dataclasses.fields(env_cfg)}
        # an env without instruction splits evaluates with its own instructions: recorded as split "env"
        self.split = split if has_split else "env"
        self.note = None if has_split else no_split_note(env_cfg, split)
        self.max_steps = int(max_steps)
        self.env_cfg = derive_env_config(env_cfg, self.tasks, split, max_steps, terminate_on_success)
        made = self.env_cfg.create_envs(int(n_envs), use_async_envs=use_async_envs)
        suites = list(made.values())
        vecs = [suites[0][i] for i in sorted(suites[0])] if len(suites) == 1 else []
        if len(vecs) != len(self.tasks):
            for s in suites:
                for v in s.values():
                    v.close()
            raise ValueError(
                f"{type(env_cfg).__name__}.create_envs gave {sum(len(s) for s in suites)} vector envs "
                f"in {len(suites)} suites for the tasks {self.tasks}; expected one per task in one suite"
            )
        self.vecs = vecs
        for task, vec in zip(self.tasks, self.vecs):
            with _suppress_missing():
                got = vec.call("task_name")[0]
                if got != task:
                    raise ValueError(f"vector env for {task!r} runs task {got!r}")

    @property
    def n_envs(self) -> int:
        return self.vecs[0].num_envs

    def close(self) -> None:
        for v in self.vecs:
            v.close()
        self.vecs = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _suppress_missing:
    def __enter__(self):
        return self

    def __exit__(self, typ, exc, tb):
        return typ is not None and issubclass(typ, (AttributeError, NotImplementedError))


def env_instructions(vec) -> list[str]:
    try:
        return list(vec.call("task_description"))
    except (AttributeError, NotImplementedError):
        return list(vec.call("task"))


# ------------------------------------------------------------------------------------------------ rollouts
@dataclass
class Rollout:
    """One rollout: task, instruction, reset seed, success (any step), first successful step (1-based),
    steps run; with ``record=True`` the frames: images (T, H, W, 3), robot_obs (T, 15), scene_obs (T, 24),
    actions (T, 7) (frame t's observation and the action taken in it)."""

    task: str
    instruction: str
    seed: int
    success: bool
    success_step: int | None
    steps: int
    images: np.ndarray | None = None
    robot_obs: np.ndarray | None = None
    scene_obs: np.ndarray | None = None
    actions: np.ndarray | None = None


def split_counts(total: int, n: int, offset: int = 0) -> list[int]:
    """``total`` spread evenly over ``n`` slots; the remainder goes to slots offset, offset + 1, ..."""
    base, extra = divmod(int(total), int(n))
    counts = [base] * n
    for i in range(extra):
        counts[(offset + i) % n] += 1
    return counts


def run_rollouts(
    envs: TaskEnvs,
    actor: Actor,
    counts: Sequence[int],
    steps: int,
    seed: int,
    record: bool = False,
    stop_when_all_succeeded: bool = False,
    progress: bool = False,
    desc: str = "rollouts",
    instructions: Mapping[str, Sequence[str]] | None = None,
) -> list[Rollout]:
    """``counts[j]`` rollouts of ``steps`` steps on task ``envs.tasks[j]``, all tasks stepped in lockstep with
    one actor call per step. Rollout k of task j resets with seed ``seed + 100_000 * j + k``. The actor gets
    the env's instruction, or with ``instructions`` (task -> texts) text ``k % len(texts)`` of its task."""
    if instructions is not None:
        missing = [t for t in envs.tasks if not instructions.get(t)]
        if missing:
            raise ValueError(f"instructions has no text for the task(s) {missing}")
    if len(counts) != len(envs.tasks):
        raise ValueError(f"counts has {len(counts)} entries for {len(envs.tasks)} tasks")
    if steps > envs.max_steps:
        raise ValueError(f"steps={steps} exceeds the {envs.max_steps} the envs were made for")
    n_env = envs.n_envs
    done_per_task = [0] * len(counts)
    rounds = max((int(np.ceil(c / n_env)) for c in counts), default=0)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=rounds * steps, desc=desc, unit="step", leave=False)
    out: list[Rollout] = []
    try:
        for _ in range(rounds):
            active = [j for j, c in enumerate(counts) if done_per_task[j] < c]
            if not active:
                break
            take = {j: min(counts[j] - done_per_task[j], n_env) for j in active}
            seeds = {j: [seed + 100_000 * j + done_per_task[j] + i for i in range(n_env)] for j in active}
            obs = {}
            for j in active:
                obs[j], _ = envs.vecs[j].reset(seed=seeds[j])
            if instructions is None:
                texts = {j: env_instructions(envs.vecs[j]) for j in active}
            else:
                texts = {
                    j: [
                        instructions[envs.tasks[j]][(done_per_task[j] + i) % len(instructions[envs.tasks[j]])]
                        for i in range(n_env)
                    ]
                    for j in active
                }
            success = {j: np.zeros(n_env, bool) for j in active}
            first = {j: np.zeros(n_env, np.int64) for j in active}
            ended = {j: np.zeros(n_env, bool) for j in active}
            length = {j: np.zeros(n_env, np.int64) for j in active}
            rec = {j: {k: [] for k in (*RECORD_KEYS, "actions")} for j in active} if record else None
            actor.reset()
            for t in range(steps):
                raw = {k: np.concatenate([obs[j][k] for j in active]) for k in obs[active[0]]}
                acts = np.asarray(actor.act(raw, [s for j in active for s in texts[j]]), np.float32)
                if acts.shape != (n_env * len(active), 7):
                    raise ValueError(
                        f"actor returned actions of shape {acts.shape}, expected ({n_env * len(active)}, 7)"
                    )
                for a, j in enumerate(active):
                    act_j = acts[a * n_env : (a + 1) * n_env]
                    if record:
                        for k in RECORD_KEYS:
                            rec[j][k].append(np.asarray(obs[j][k]).copy())
                        rec[j]["actions"].append(act_j.copy())
                    obs[j], _, term, trunc, info = envs.vecs[j].step(act_j)
                    ok = step_success(info, term | trunc, n_env)
                    live = ~ended[j]
                    length[j][live] += 1
                    newly = ok & live & ~success[j]
                    first[j][newly] = t + 1
                    success[j] |= ok & live
                    ended[j] |= term | trunc
                if bar is not None:
                    bar.update(1)
                if stop_when_all_succeeded and all(success[j][: take[j]].all() for j in active):
                    if bar is not None:
                        bar.update(steps - t - 1)
                    break
            for j in active:
                for i in range(take[j]):
                    r = Rollout(
                        task=envs.tasks[j],
                        instruction=texts[j][i],
                        seed=seeds[j][i],
                        success=bool(success[j][i]),
                        success_step=int(first[j][i]) if success[j][i] else None,
                        steps=int(length[j][i]),
                    )
                    if record:
                        n = int(length[j][i])
                        r.images = np.stack([f[i] for f in rec[j]["pixels"][:n]])
                        r.robot_obs = np.stack([f[i] for f in rec[j]["robot_obs"][:n]]).astype(np.float32)
                        r.scene_obs = np.stack([f[i] for f in rec[j]["scene_obs"][:n]]).astype(np.float32)
                        r.actions = np.stack([f[i] for f in rec[j]["actions"][:n]]).astype(np.float32)
                    out.append(r)
                done_per_task[j] += take[j]
    finally:
        if bar is not None:
            bar.close()
    return out


def step_success(info: dict, done: np.ndarray, n: int) -> np.ndarray:
    """Per-env success of one vector step (the final info of envs that just ended, else ``is_success``)."""
    ok = np.zeros(n, bool)
    if "is_success" in info:
        ok |= np.asarray(info["is_success"], bool).reshape(n) & np.asarray(
            info.get("_is_success", np.ones(n, bool)), bool
        )
    final = info.get("final_info")
    if isinstance(final, dict) and "is_success" in final:
        fin = np.asarray(final["is_success"], bool).reshape(n) & np.asarray(
            final.get("_is_success", done), bool
        )
        ok = np.where(done, fin, ok)
    return ok


# ------------------------------------------------------------------------------------------------ evaluation
@dataclass
class EvalResult:
    """Per-task success rates, their mean (multi-task success) and the raw outcomes."""

    per_task: dict[str, float]
    multi_task: float
    episodes_per_task: int
    steps: int
    split: str
    successes: dict[str, list[bool]] = field(default_factory=dict)
    # task -> instruction -> success rate of the rollouts given it (what a wording costs)
    by_instruction: dict[str, dict[str, float]] = field(default_factory=dict)
    steps_to_success: dict[str, float | None] = field(default_factory=dict)
    seconds: float = 0.0
    env_steps: int = 0
    # None, or why the instructions are not the requested split's (an env config without instruction_split)
    note: str | None = None
    # instructions of a held-out set that the policy was trained on (evaluated with allow_seen)
    seen: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def evaluate(
    actor: Actor,
    envs: TaskEnvs,
    episodes_per_task: int = 20,
    steps: int = 50,
    seed: int = 10_000,
    progress: bool = True,
    desc: str = "eval",
    instructions: Mapping[str, Sequence[str]] | None = None,
    allow_seen: bool = False,
) -> EvalResult:
    """``episodes_per_task`` rollouts per task of ``envs`` (fixed seeds: the same start states every call), with
    the envs' instruction split, or ``instructions`` (task -> texts, cycled over the rollouts: split
    ``"given"``). A held-out set (any but ``train``) that shares an instruction with the policy's training
    instructions is refused unless ``allow_seen`` (then the shared ones are recorded in ``seen``)."""
    seen = check_held_out(actor, envs, instructions, allow_seen)
    t0 = time.perf_counter()
    rollouts = run_rollouts(
        envs,
        actor,
        [episodes_per_task] * len(envs.tasks),
        steps,
        seed,
        stop_when_all_succeeded=True,
        progress=progress,
        desc=desc,
        instructions=instructions,
    )
    succ = {t: [r.success for r in rollouts if r.task == t] for t in envs.tasks}
    by_text: dict[str, dict[str, list[bool]]] = {t: {} for t in envs.tasks}
    for r in rollouts:
        by_text[r.task].setdefault(r.instruction, []).append(r.success)
    per_task = {t: float(np.mean(v)) if v else 0.0 for t, v in succ.items()}
    to_success = {}
    for t in envs.tasks:
        s = [r.success_step for r in rollouts if r.task == t and r.success]
        to_success[t] = float(np.mean(s)) if s else None
    return EvalResult(
        per_task=per_task,
        multi_task=float(np.mean(list(per_task.values()))),
        episodes_per_task=int(episodes_per_task),
        steps=int(steps),
        split=envs.split if instructions is None else "given",
        successes=succ,
        by_instruction={t: {x: float(np.mean(v)) for x, v in d.items()} for t, d in by_text.items()},
        steps_to_success=to_success,
        seconds=time.perf_counter() - t0,
        env_steps=int(sum(r.steps for r in rollouts)),
        note=getattr(envs, "note", None),
        seen=seen,
    )


def evaluate_policy(
    actor: Actor,
    env_cfg,
    tasks: Sequence[str] = TARGET_TASKS,
    episodes_per_task: int = 20,
    steps: int = 50,
    seed: int = 10_000,
    n_envs: int | None = None,
    use_async_envs: bool = False,
    progress: bool = True,
    desc: str = "eval",
    split: str = "val",
    instructions: Mapping[str, Sequence[str]] | None = None,
    allow_seen: bool = False,
) -> EvalResult:
    """``evaluate`` on fresh envs made from ``env_cfg`` (closed afterwards) with instruction split ``split``
    (``train`` / ``dev`` / ``test`` / ``val``), or the given ``instructions`` (task -> texts)."""
    n = int(n_envs or min(episodes_per_task, 4))
    with TaskEnvs(env_cfg, tasks, n, split=split, max_steps=steps, use_async_envs=use_async_envs) as envs:
        return evaluate(
            actor,
            envs,
            episodes_per_task,
            steps,
            seed,
            progress=progress,
            desc=desc,
            instructions=instructions,
            allow_seen=allow_seen,
        )
