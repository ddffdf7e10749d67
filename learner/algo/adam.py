"""``Adam.step()`` for the learner's fused CPU optimizers, without the per-call bookkeeping.

An update of the joint learner takes ~140 optimizer steps on a few dozen small tensors; in
``torch.optim.Adam.step`` most of each step's time is Python (grouping the tensors by device and
dtype, profiler wrappers, checks), not the update. :func:`adam_step` calls the same ATen kernel
(``torch._fused_adam_``) on the same state tensors that ``step()`` keeps in ``opt.state``, with
the group's current hyperparameters, so the result is the same to the bit (tested) and a
checkpoint of the optimizer is unchanged. Anything outside the one case it handles (the first
step, which creates the state; several groups; amsgrad; a parameter without a gradient; a torch
without the kernel) goes through ``opt.step()``.
"""

from __future__ import annotations

import torch

_KERNEL = getattr(torch, "_fused_adam_", None)


def adam_step(opt: torch.optim.Optimizer) -> None:
    """One step of ``opt`` (a ``torch.optim.Adam(..., fused=True)``), as ``opt.step()``."""
    groups = opt.param_groups
    g = groups[0]
    params = g["params"]
    if (_KERNEL is None or type(opt) is not torch.optim.Adam or len(groups) != 1 or not g.get("fused")
            or g["amsgrad"] or g.get("decoupled_weight_decay", False) or g["maximize"] or g["differentiable"]):
        opt.step()
        return
    state = opt.state
    try:
        sts = [state[p] for p in params]
        exp_avgs = [s["exp_avg"] for s in sts]
        exp_avg_sqs = [s["exp_avg_sq"] for s in sts]
        steps = [s["step"] for s in sts]
    except KeyError:        # first step: step() creates the state
        opt.step()
        return
    grads = [p.grad for p in params]
    if any(gr is None for gr in grads):
        opt.step()
        return
    beta1, beta2 = (float(b) for b in g["betas"])
    torch._foreach_add_(steps, 1)
    _KERNEL(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=g["lr"], beta1=beta1,
            beta2=beta2, weight_decay=g["weight_decay"], eps=g["eps"], maximize=False, grad_scale=None,
            found_inf=None)


def clear_grads(*groups: list[torch.nn.Parameter]) -> None:
    """``zero_grad(set_to_none=True)`` for parameter lists (the next backward allocates them)."""
    for params in groups:
        for p in params:
            p.grad = None
