"""One update step for any LeRobot policy: loss, backward, clipping, optimiser, schedule, ``policy.update()``.

The online learner and the benchmarks' offline loops call it; ``lerobot-train`` runs its own step of the same
shape (``update_policy``). The loss itself is the policy's ``forward`` (LIMT: ``LIMTModel.compute_loss``,
which raises on a non-finite loss).
"""

from __future__ import annotations

import torch


def update_step(policy, optimizer, batch: dict, max_grad_norm: float, scheduler=None) -> dict:
    """One optimiser step on ``batch``; returns the metrics (loss, grad_norm, the policy's own, lr_scale)."""
    policy.train()
    loss, metrics = policy.forward(batch)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"the loss became {loss.item()} (metrics: {metrics})")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), max_grad_norm)
    optimizer.step()
    if hasattr(policy, "update"):
        policy.update()
    row = {k: float(v) for k, v in (metrics or {}).items() if isinstance(v, (int, float))}
    row["loss"], row["grad_norm"] = float(loss.item()), float(grad_norm)
    if scheduler is not None:
        row["lr_scale"] = scheduler.get_last_lr()[0] / max(scheduler.base_lrs[0], 1e-30)
        scheduler.step()
    return row
