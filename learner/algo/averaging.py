"""An exponential moving average of the generation model's weights (policy and encoder).

Training rolls out and updates the current weights; the average is what evaluation and
generation use when ``average_decay`` > 0. After each update,

    avg <- decay * avg + (1 - decay) * current

for every parameter of the policy and the window encoder (the normalizers are fixed buffers
and are not averaged). The average starts at the initial weights; with decay d it weighs the
last ~1 / (1 - d) updates.
"""

from __future__ import annotations

import torch

from learner.algo.networks import Nets

#: The networks whose weights are averaged: what generation and evaluation use.
AVERAGED_NETS = ("policy", "encoder")


class WeightAverage:
    """Keeps the average of ``AVERAGED_NETS``' parameters of ``nets``, keyed as in
    ``nets.state_dict()`` (``"policy.net.0.weight"``, ...)."""

    def __init__(self, nets: Nets, *, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"WeightAverage: decay must be in (0, 1), got {decay!r}")
        self.decay = float(decay)
        self._live = {f"{name}.{k}": p for name in AVERAGED_NETS
                      for k, p in getattr(nets, name).named_parameters()}
        self.params = {k: p.detach().clone() for k, p in self._live.items()}

    @torch.no_grad()
    def update(self) -> None:
        avg = list(self.params.values())
        live = [p.detach() for p in self._live.values()]
        torch._foreach_lerp_(avg, live, 1.0 - self.decay)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "params": {k: v.clone() for k, v in self.params.items()}}

    def load_state_dict(self, state: dict) -> None:
        params = state["params"]
        missing = sorted(set(self.params) - set(params))
        extra = sorted(set(params) - set(self.params))
        if missing or extra:
            raise KeyError(f"weight average: missing {missing[:3]}, unexpected {extra[:3]}")
        for k, v in params.items():
            if v.shape != self.params[k].shape:
                raise KeyError(f"weight average: {k} has shape {tuple(v.shape)}, the network "
                               f"{tuple(self.params[k].shape)}")
            self.params[k].copy_(v)


def averaged_state(nets_state: dict, average: dict) -> dict:
    """``nets_state`` (a ``Nets.state_dict()``) with the averaged parameters substituted."""
    params = average["params"]
    unknown = sorted(set(params) - set(nets_state))
    if unknown:
        raise KeyError(f"weight average names parameters the networks lack: {unknown[:3]}")
    return {**nets_state, **params}
