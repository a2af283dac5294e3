"""LIMT's instruction front-end: instruction strings -> the embeddings the world model and the actor-critic read.

The world model reads each instruction's own embedding (frozen MiniLM, or task ids for LIMT:nl). The
actor-critic reads ``LanguageConfig.actor_critic_encoder``'s embedding, optionally

* snapped (``snap``): a MiniLM embedding replaced by its task's nearest training paraphrase, the task picked
  by mean cosine or by a classifier fitted on the training paraphrases (``snap_by``);
* as a task prototype (``prototype``): the mean embedding of the named task's training paraphrases.

Training paraphrases map to themselves (or their own task), so both only change what unseen instructions
become. The paraphrases are the training dataset's (``LanguageConfig.training_instructions``), never the
registry's lists of another environment. The departures and their measured effects are listed in ``docs/departures.md``.
"""

from __future__ import annotations

import random
import threading
from dataclasses import dataclass, field

import torch
from torch import Tensor

from limt_lerobot.models.language import MINILM_DIM, InstructionEncoder, TaskIdEncoder
from limt_lerobot.tasks.registry import ALL_TASKS, PLAY_TASKS, get_task, task_index, task_of_instruction

ENCODERS = ("minilm", "task_id")
SNAP_RULES = ("mean_cosine", "classifier")


@dataclass
class LanguageConfig:
    """How instructions are encoded (the paper: frozen all-MiniLM-L6-v2 for both models).

    Args:
        encoder: the world model's encoder, "minilm" (frozen all-MiniLM-L6-v2) or "task_id" (the task's integer
            id repeated to ``dim``: LIMT:nl).
        actor_critic_encoder: the actor-critic's encoder ("task_id" with a MiniLM world model is LIMT:nlac).
        dim: embedding width (MiniLM's 384; task ids are repeated to it).
        standardize: standardise the actor-critic's instruction input per dimension with the statistics of the
            training paraphrases (departure).
        snap: replace an unseen MiniLM instruction by the nearest training paraphrase of the task it names
            (departure).
        snap_by: how an unseen instruction's task is picked, "mean_cosine" or "classifier" (a logistic
            regression on the training paraphrases' standardised embeddings).
        prototype: the actor-critic reads the named task's prototype, the mean MiniLM embedding of its training
            paraphrases (departure; MiniLM only).
        paraphrase_noise: sigma > 0 jitters the actor-critic's MiniLM instruction embeddings in training by
            sigma * z * (e_a - e_b), z ~ N(0, 1), e_a and e_b two training paraphrases of the task drawn at random:
            the actor learns the spread of wordings a task has, not only the bank's points; acting reads the
            instruction's own embedding (departure).
        training_instructions: ``{task: [instruction, ...]}``, the instructions of the dataset the policy trains
            on (filled from it when the policy is built; saved in config.json). The bank, classifier, prototypes,
            standardisation and relabeling texts use these and nothing else. Empty: the task registry's play-task
            paraphrases (checkpoints written before the bank was saved).
    """

    encoder: str = "minilm"
    actor_critic_encoder: str = "minilm"
    dim: int = MINILM_DIM
    standardize: bool = False
    snap: bool = False
    snap_by: str = "mean_cosine"
    prototype: bool = False
    paraphrase_noise: float = 0.0
    training_instructions: dict[str, list[str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("encoder", "actor_critic_encoder"):
            if getattr(self, name) not in ENCODERS:
                raise ValueError(f"language.{name} must be one of {ENCODERS}, got {getattr(self, name)!r}")
        if self.snap_by not in SNAP_RULES:
            raise ValueError(f"language.snap_by must be one of {SNAP_RULES}, got {self.snap_by!r}")
        if self.paraphrase_noise < 0:
            raise ValueError(f"language.paraphrase_noise must be >= 0, got {self.paraphrase_noise}")


def describe_front_end(
    encoder: str, standardize: bool, snap: bool, snap_by: str, prototype: bool, world_model: str | None = None
) -> str:
    """The instruction front-end a policy's actor (or actor-critic) reads, for a levers table; ``world_model``:
    the world model's encoder, for LIMT. Snap and prototype act on MiniLM instructions only."""
    if world_model is not None:
        front = [f"world model {world_model}", f"actor-critic {encoder}"]
        front += [f"snap ({snap_by})"] * (snap and "minilm" in (encoder, world_model))
        if encoder == "minilm":
            front += ["standardised"] * standardize + ["task prototype"] * prototype
        return ", ".join(front)
    front = [encoder] + [f"snap ({snap_by})"] * (snap and encoder == "minilm")
    front += ["standardised"] * standardize + ["task prototype"] * (prototype and encoder == "minilm")
    return ", ".join(front)


def registry_bank() -> dict[str, list[str]]:
    """The play tasks' training paraphrases, ``{task: [instruction, ...]}``: the bank of a policy whose config
    names none (checkpoints written before the bank was saved with them, or a policy built without a dataset)."""
    return {name: list(get_task(name).train_instructions) for name in PLAY_TASKS}


def policy_bank(bank: dict[str, list[str]] | None) -> dict[str, list[str]]:
    """A config's ``training_instructions``, or the registry's play-task bank when it names none."""
    return {k: list(v) for k, v in bank.items() if v} if bank else registry_bank()


def config_bank(config) -> dict[str, list[str]]:
    """``{task: [instruction, ...]}`` a policy of ``config`` was fitted on: its ``training_instructions``, or the
    registry's play-task bank for a config that names none (checkpoints written before they were saved)."""
    return policy_bank(getattr(config, "training_instructions", None))


def relabel_targets(bank: dict[str, list[str]], targets, weights) -> tuple[Tensor, Tensor]:
    """Registry ids and weights of the ``targets`` the bank has instructions for (relabeling draws a goal's text
    from the bank: a target task the training data never named cannot be a relabeled goal)."""
    keep = [(task_index(t), float(w)) for t, w in zip(targets, weights) if bank.get(t)]
    return (
        torch.tensor([k for k, _ in keep], dtype=torch.long),
        torch.tensor([w for _, w in keep], dtype=torch.float32),
    )


def training_instructions(task_ids: Tensor, bank: dict[str, list[str]]) -> list[str]:
    """One random training instruction of each task id (a registry index) from ``bank``."""
    out = []
    for i in task_ids.tolist():
        texts = bank.get(ALL_TASKS[int(i)])
        if not texts:
            raise ValueError(
                f"task {ALL_TASKS[int(i)]!r} has no training instruction in the policy's bank (its tasks: "
                f"{', '.join(bank)}); relabeling can only give a goal the training data names"
            )
        out.append(random.choice(texts))
    return out


def relabel_goals(
    task_ids: Tensor,
    texts: list[str],
    targets: Tensor,
    weights: Tensor,
    probability: float,
    bank: dict[str, list[str]],
) -> tuple[Tensor, list[str], Tensor]:
    """The paper's directive relabeling: non-target samples always, the others with ``probability``, get a target
    task drawn with ``weights`` and one of its training instructions from ``bank``. Returns (task ids, texts,
    swapped (B,)). With no ``targets`` nothing is swapped."""
    tid, texts = task_ids.clone(), list(texts)
    if targets.numel() == 0:
        return tid, texts, torch.zeros_like(tid, dtype=torch.bool)
    targets = targets.to(tid.device)
    swap = ~torch.isin(tid, targets) | (torch.rand(tid.shape, device=tid.device) < probability)
    if bool(swap.any()):
        draw = torch.multinomial(weights.float(), int(swap.sum()), replacement=True).to(tid.device)
        tid[swap] = targets[draw]
        for i, text in zip(swap.nonzero().flatten().tolist(), training_instructions(tid[swap], bank)):
            texts[i] = text
    return tid, texts, swap


class InstructionFrontEnd:
    """Encoders, the training-instruction bank and the snap classifier. The bank is the config's
    ``training_instructions`` (the training dataset's, saved with the checkpoint); its embeddings and the
    classifier are computed lazily from it."""

    def __init__(self, config: LanguageConfig):
        self.config = config
        self._instructions: dict[str, list[str]] | None = None
        self._bank: tuple[Tensor, ...] | None = None
        self._classifier: tuple[Tensor, ...] | None = None

    @property
    def instructions(self) -> dict[str, list[str]]:
        """``{task: [instruction, ...]}`` the front-end is fitted on (read from the config on first use)."""
        if self._instructions is None:
            self._instructions = policy_bank(self.config.training_instructions)
        return self._instructions

    def training_texts(self) -> list[str]:
        """Every training instruction of the bank (never a held-out one)."""
        return [t for texts in self.instructions.values() for t in texts]

    def encoder(self, kind: str):
        return registry_encoder(kind)

    def embed(
        self,
        texts: list[str],
        kind: str | None = None,
        task_ids: Tensor | None = None,
        device: torch.device | str = "cpu",
    ) -> Tensor:
        """(B, dim) embeddings with encoder ``kind`` (default: the world model's). Task-id encoders use
        ``task_ids`` when given, so instructions the registry does not know work."""
        kind = kind or self.config.encoder
        if kind == "task_id" and task_ids is not None:
            return self.encoder(kind).encode_ids(task_ids).to(device)
        emb = self.encoder(kind).encode(list(texts)).to(device)
        if self.config.snap and kind == "minilm":
            emb = self._snap(emb)
        return emb

    def embed_world_model(self, texts: list[str], task_ids: Tensor | None = None, device="cpu") -> Tensor:
        return self.embed(texts, self.config.encoder, task_ids, device)

    def embed_actor_critic(self, texts: list[str], task_ids: Tensor | None = None, device="cpu") -> Tensor:
        """The actor-critic's input: its encoder's embedding, or with ``prototype`` the named task's prototype."""
        c = self.config
        if not (c.prototype and c.actor_critic_encoder == "minilm"):
            return self.embed(texts, c.actor_critic_encoder, task_ids, device)
        emb = self.encoder("minilm").encode(list(texts)).to(device)
        task, _ = self.instruction_tasks(emb)
        return self.bank()[4].to(emb.device)[task].to(emb.dtype)

    def jitter(self, emb: Tensor) -> Tensor:
        """Training-time ``paraphrase_noise`` on the actor-critic's MiniLM embeddings (B, D) (unchanged when off, for
        task-id or prototype inputs): each moved along the difference of two random training paraphrases of the
        task it names (a bank instruction its own task), scaled by sigma times a standard normal draw."""
        c = self.config
        if c.paraphrase_noise <= 0 or c.actor_critic_encoder != "minilm" or c.prototype or not len(emb):
            return emb
        raw, _, owner = (t.to(emb.device) for t in self.bank()[:3])
        task, _ = self.instruction_tasks(emb)
        same = (owner[None] == task[:, None]).float()  # (B, P) the paraphrases of each sample's task
        a, b = torch.multinomial(same, 1).squeeze(1), torch.multinomial(same, 1).squeeze(1)
        z = torch.randn(len(emb), 1, device=emb.device)
        return emb + (c.paraphrase_noise * z * (raw[a] - raw[b])).to(emb.dtype)

    def bank(self) -> tuple[Tensor, ...]:
        """The bank's instructions under MiniLM: raw embeddings (P, D), unit vectors, owning task (P,), per-task
        averaging weights (P, N) and task prototypes (N, D), tasks in the bank's order."""
        if self._bank is None:
            bank = self.instructions
            pairs = [(i, text) for i, texts in enumerate(bank.values()) for text in texts]
            raw = self.encoder("minilm").encode([t for _, t in pairs]).float().cpu()
            owner = torch.tensor([i for i, _ in pairs])
            onehot = torch.nn.functional.one_hot(owner, len(bank)).float()
            avg = onehot / onehot.sum(0).clamp(min=1)
            self._bank = (raw, torch.nn.functional.normalize(raw, dim=-1), owner, avg, avg.T @ raw)
        return self._bank

    def instruction_tasks(self, emb: Tensor) -> tuple[Tensor, Tensor]:
        """(B,) index of the bank task each MiniLM embedding names, and (B, P) cosines to the bank's instructions.
        A training instruction names its own task; any other instruction the ``snap_by`` rule picks."""
        bank = self.bank()
        _, vecs, owner, avg, _ = (t.to(emb.device) for t in bank)
        sim = torch.nn.functional.normalize(emb.float(), dim=-1) @ vecs.T
        if self.config.snap_by == "classifier":
            if self._classifier is None:
                self._classifier = fit_instruction_classifier(bank[0], bank[2], bank[4].shape[0])
            mean, std, w, b = (t.to(emb.device) for t in self._classifier)
            task = (((emb.float() - mean) / std) @ w + b).argmax(-1)
        else:
            task = (sim @ avg).argmax(-1)
        exact = sim.max(-1).values > 0.9999
        return torch.where(exact, owner[sim.argmax(-1)], task), sim

    def _snap(self, emb: Tensor) -> Tensor:
        raw, _, owner = (t.to(emb.device) for t in self.bank()[:3])
        task, sim = self.instruction_tasks(emb)
        pick = sim.masked_fill(owner[None] != task[:, None], -2.0).argmax(-1)
        return raw[pick].to(emb.dtype)


def fit_instruction_classifier(x: Tensor, y: Tensor, n_classes: int, weight_decay: float = 0.1):
    """Multinomial logistic regression on standardised embeddings (deterministic: zero init, L-BFGS).
    Returns (mean, std, W, b)."""
    # evaluation may run under torch.inference_mode: fit outside it, on plain copies of the inputs
    with torch.inference_mode(False), torch.enable_grad():
        x, y = x.detach().clone(), y.detach().clone()
        mean, std = x.mean(0), x.std(0) + 1e-6
        z = (x - mean) / std
        w = torch.zeros(x.shape[1], n_classes, requires_grad=True)
        b = torch.zeros(n_classes, requires_grad=True)
        opt = torch.optim.LBFGS([w, b], max_iter=300)

        def closure():
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(z @ w + b, y) + weight_decay * (w**2).sum()
            loss.backward()
            return loss

        opt.step(closure)
    return mean, std, w.detach(), b.detach()


_ENCODERS: dict[str, object] = {}
_ENCODERS_LOCK = threading.Lock()


def registry_encoder(kind: str):
    """One instruction encoder of ``kind`` for the whole process, shared by LIMT and the baselines: "minilm"
    (all-MiniLM-L6-v2, loaded once) or "task_id" (the registry's task index; the dataset's task_index for tasks
    the registry does not know)."""
    if kind not in ("minilm", "task_id"):
        raise ValueError(f"instruction encoder must be 'minilm' or 'task_id', got {kind!r}")
    with _ENCODERS_LOCK:
        if kind not in _ENCODERS:
            _ENCODERS[kind] = (
                InstructionEncoder() if kind == "minilm" else TaskIdEncoder(ALL_TASKS, _registry_task)
            )
        return _ENCODERS[kind]


def _registry_task(text: str) -> str:
    name = task_of_instruction(text)
    if name is None:
        raise ValueError(
            f"instruction {text!r} is not in the task registry; integer task ids (LIMT:nl/nlac, the "
            "baselines' task-id encoder) need a registry instruction or the sample's task id "
            "(observation.task_id or LeRobot's task_index)"
        )
    return name
