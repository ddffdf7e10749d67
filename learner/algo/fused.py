"""Compiling the learner's two per-minibatch loss functions (the joint step and the
discriminator step) with ``torch.compile``, once per process, with a clean fallback.

Both functions are pure tensor code of their inputs (every random draw is made beforehand), so
the compiled and the plain function compute the same loss and the same gradients (a test holds
them to 1e-5 on a fixed batch). A compiler that is missing or fails is reported once and the
plain function is used from then on: compilation only ever changes speed.
"""

from __future__ import annotations

import sys
from typing import Callable


def should_compile(setting: str, iterations: int) -> bool:
    """``compile = "auto"``: compile for runs long enough to repay the ~30 s it costs once."""
    if setting == "auto":
        return iterations >= AUTO_MIN_ITERATIONS
    return setting == "on"


AUTO_MIN_ITERATIONS = 500


class Fused:
    """``fn`` compiled on first use; on any compiler error the plain ``fn`` from then on."""

    def __init__(self, fn: Callable, name: str, *, log: Callable[[str], None] | None = None) -> None:
        self.fn, self.name = fn, name
        self.log = log or (lambda m: print(m, file=sys.stderr))
        self._compiled: Callable | None = None
        self.failed: str | None = None

    def __call__(self, *args, **kwargs):
        if self.failed is None:
            try:
                if self._compiled is None:
                    import torch
                    self._compiled = torch.compile(self.fn, dynamic=False)
                return self._compiled(*args, **kwargs)
            except Exception as exc:   # no C++ compiler, unsupported op, ... : speed only
                self.failed = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                self.log(f"warning: compiling the {self.name} failed ({self.failed}); using the plain version")
        return self.fn(*args, **kwargs)
