"""MBRLSTConfig: MBRL-ST, one single-task LIMT per target task, ``--policy.type=mbrl_st``.

Every LIMT field applies to each member; a member's config is this one with ``target_tasks=(its task,)``
and ``task_weights=(1,)`` (``member_config``). No sharing: each member has its own tokenizer, world model and
actor-critic, and a sample trains only the member of its task (a sample of a non-target play task goes to a
member drawn uniformly, which relabels it to its task: LIMT's relabeling, "a task chosen from T with equal
probability"). The budget is split evenly: one update of MBRL-ST is one update of every member on its share
of the batch (about B / N samples, the share of its task that LIMT's multi-task model sees too). Each per-update
sample count LIMT caps is split the same way: a member's tokenizer trains on ``ceil(tokenizer.batch_size / N)``
frames, its world model on at most ``ceil(world_model.batch_size / N)`` windows and its actor-critic imagines from
``ceil(actor_critic.batch_size / N)`` start states. So updates, samples, imagined rollouts and env steps (the
online loop spreads rollouts evenly over the tasks) equal LIMT's in total.

``cache_dataset`` works as LIMT's: the preprocessor holds the training dataset in memory once and builds each
sample's window from it before the policy routes it; every member caches its own tokenizer's tokens by frame id.

This config subclasses the LIMT plugin's ``LIMTConfig``, so the baselines package depends on the plugin here
(and only here and in ``modeling_mbrl_st``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from .configuration_limt import LIMTConfig


@PreTrainedConfig.register_subclass("mbrl_st")
@dataclass
class MBRLSTConfig(LIMTConfig):
    def member_config(self, task: str) -> LIMTConfig:
        """The LIMT config of the member for ``task`` (the same fields, one target task)."""
        kw = {f.name: copy.deepcopy(getattr(self, f.name)) for f in dataclasses.fields(LIMTConfig) if f.init}
        n = len(self.target_tasks)

        def share(count: int) -> int:
            return max(1, math.ceil(count / n))

        kw.update(
            target_tasks=(task,),
            task_weights=(1.0,),
            push_to_hub=False,
            repo_id=None,
            cache_dataset=False,  # MBRL-ST's preprocessor gives the members their windows
            tokenizer=dataclasses.replace(self.tokenizer, batch_size=share(self.tokenizer.batch_size)),
            world_model=dataclasses.replace(self.world_model, batch_size=share(self.world_model.batch_size)),
            actor_critic=dataclasses.replace(
                self.actor_critic, batch_size=share(self.actor_critic.batch_size)
            ),
        )
        return LIMTConfig(**kw)
