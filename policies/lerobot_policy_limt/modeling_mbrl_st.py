"""MBRLSTPolicy: N single-task LIMT policies behind one LeRobot policy, routed by task (``configuration_mbrl_st``)."""

# No ``from __future__ import annotations``: LeRobot checks ``__init__``'s ``config`` annotation as a class.
import torch
import torch.nn as nn
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from limt_lerobot.data.features import batch_tasks
from limt_lerobot.tasks.registry import task_index, task_of_instruction

from .baseline_common import observation_inputs
from .config_inputs import adopt_dataset_instructions
from .configuration_mbrl_st import MBRLSTConfig
from .dataset_windows import check_windowed
from .distributed import same_keys_on_every_rank
from .modeling_limt import LIMTPolicy


def _sub_batch(batch: dict, idx: Tensor, size: int) -> dict:
    """The samples ``idx`` of a batch of ``size``: tensors and lists of that length are indexed, the rest kept."""
    out = {}
    rows = idx.tolist()
    for k, v in batch.items():
        if isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == size:
            out[k] = v[idx.to(v.device)]
        elif isinstance(v, (list, tuple)) and len(v) == size:
            out[k] = [v[i] for i in rows]
        else:
            out[k] = v
    return out


class MBRLSTPolicy(PreTrainedPolicy):
    config_class = MBRLSTConfig
    name = "mbrl_st"

    def __init__(self, config: MBRLSTConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        adopt_dataset_instructions(config, dataset_meta, "MBRL-ST")
        self.config = config
        self.members = nn.ModuleList(
            LIMTPolicy(config.member_config(t), dataset_stats=dataset_stats, dataset_meta=dataset_meta)
            for t in config.target_tasks
        )
        # one instruction encoder for all members (MiniLM loads once), not part of the checkpoint
        self.__dict__["_encoders"] = {}
        for m in self.members:
            m.__dict__["_encoders"] = self._encoders
        self._target_ids = torch.tensor([task_index(t) for t in config.target_tasks])
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))

    def get_optim_params(self) -> list[dict]:
        return [g for m in self.members for g in m.get_optim_params()]

    def reset(self):
        for m in self.members:
            m.reset()

    def update(self):
        for m in self.members:
            m.update()
        self.train_step += 1

    def _route(self, task_ids: Tensor) -> Tensor:
        """(B,) member index per sample: its task's member; non-target tasks go to a uniformly drawn member."""
        targets = self._target_ids.to(task_ids.device)
        match = task_ids[:, None] == targets[None]
        route = match.long().argmax(1)
        other = ~match.any(1)
        if bool(other.any()):
            route[other] = torch.randint(len(targets), (int(other.sum()),), device=task_ids.device)
        return route

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        if self.config.cache_dataset and self.training:
            check_windowed(batch, "MBRL-ST")
        size = len(batch["task"])
        tasks = batch_tasks(batch)
        # tasks the registry does not know (dataset task_index) are no member's task: each goes to a drawn member
        route = self._route(tasks.ids if tasks.registry else torch.full_like(tasks.ids, -1))
        total, metrics, parts = None, {}, {}
        for k, m in enumerate(self.members):
            m.config.online = self.config.online
            idx = (route == k).nonzero().flatten()
            if idx.numel() == 0:
                continue
            loss, met = m.forward(_sub_batch(batch, idx, size), sync_metrics=False)
            total = loss if total is None else total + loss
            metrics[f"{self.config.target_tasks[k]}/loss"] = loss.item()
            for key, v in met.items():
                if isinstance(v, (int, float)):
                    parts.setdefault(key, []).append(float(v))
        if total is None:
            raise ValueError("MBRL-ST: an empty batch")
        metrics.update({k: sum(v) / len(v) for k, v in parts.items()})  # the members' mean of each metric
        metrics["loss"] = total.item()
        metrics["members_trained"] = float(len(route.unique()))
        return total, same_keys_on_every_rank(metrics)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        images, _, texts = observation_inputs(batch, self.config.inputs.image_key)
        route = []
        for text in texts:
            name = task_of_instruction(text)
            if name not in self.config.target_tasks:
                raise ValueError(
                    f"MBRL-ST has one model per target task {self.config.target_tasks}; the instruction "
                    f"{text!r} belongs to {name!r}"
                )
            route.append(self.config.target_tasks.index(name))
        route = torch.tensor(route)
        out = None
        for k in route.unique().tolist():
            idx = (route == k).nonzero().flatten()
            sub = _sub_batch({**batch, "task": texts}, idx, len(texts))
            act = self.members[k].predict_action_chunk(sub, **kwargs)
            if out is None:
                out = act.new_zeros((len(texts), *act.shape[1:]))
            out[idx.to(act.device)] = act
        return out

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.predict_action_chunk(batch, **kwargs)[:, 0]
