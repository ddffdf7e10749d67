"""Optimizer-step helpers every trainer shares: gradient clipping by group, the finite check that
skips a step on NaN/inf, one clipped step, and the per-step statistics averaged per update."""

from __future__ import annotations

import math
from typing import Sequence

import torch

from common.config import TrainConfig
from learner.algo.adam import adam_step, clear_grads


def _max_norm(cfg: TrainConfig) -> float:
    return cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf")


def _clip_grads(groups: Sequence[list[torch.nn.Parameter]], max_norm: float) -> list[torch.Tensor]:
    """``clip_grad_norm_`` of each parameter group (each clipped to ``max_norm`` on its own), with
    the norms of all groups taken in one pass; returns each group's norm before clipping."""
    grads = [[p.grad for p in g if p.grad is not None] for g in groups]
    flat = [x for g in grads for x in g]
    norms = torch._foreach_norm(flat) if flat else []
    out, i = [], 0
    for g in grads:
        total = torch.linalg.vector_norm(torch.stack(norms[i:i + len(g)])) if g else torch.zeros(())
        i += len(g)
        if g and max_norm != float("inf"):
            torch._foreach_mul_(g, torch.clamp(max_norm / (total + 1e-6), max=1.0))
        out.append(total)
    return out


def _finite(*xs: torch.Tensor) -> bool:
    """Whether every given loss / gradient norm (one-element tensors) is finite."""
    return all(math.isfinite(x.item()) for x in xs)


def _clip_step(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], loss: torch.Tensor,
               max_norm: float) -> float | None:
    """backward, clip, step; returns the gradient norm, or None when the loss or the gradient is
    not finite: then the step is skipped (every optimizer step of the learner goes through here
    or through the same check in the joint step)."""
    clear_grads(params)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    if not _finite(loss, norm):
        clear_grads(params)
        return None
    adam_step(opt)
    return float(norm)


def _mean_stats(steps: list[dict[str, torch.Tensor]]) -> dict[str, float]:
    """Per-step statistics (0-dim tensors, or floats) averaged per key, converted to floats once."""
    keys = list(dict.fromkeys(k for st in steps for k in st))
    if not keys:
        return {}

    def column(k: str) -> torch.Tensor:
        vals = [st[k] for st in steps if k in st]
        if all(isinstance(v, torch.Tensor) for v in vals):
            return torch.stack([v.reshape(()) for v in vals]).to(torch.float64)
        return torch.tensor([float(v) for v in vals], dtype=torch.float64)

    means = torch.stack([column(k).mean() for k in keys])
    return dict(zip(keys, means.tolist()))
