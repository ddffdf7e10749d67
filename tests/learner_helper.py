"""A test-only view of a learner: a LearnerState with its trainer, under one name.

The library keeps the two apart (``learner/algo/state.py``, ``learner/algo/trainers.py``); many
tests want both at hand, and a few want the representation terms' loss on their own, which the
library does not need (``representation_loss`` / ``representation_step``)."""

from __future__ import annotations

from learner.algo.state import LearnerState
from learner.algo.steps import _clip_step, _max_norm
from learner.algo.trainers import make_trainer


class Learner:
    """``state`` and ``trainer``; attribute reads fall through to the trainer, then the state."""

    def __init__(self, cfg, spec, expert) -> None:
        self.state = LearnerState(cfg, spec, expert)
        self.trainer = make_trainer(self.state)

    def __getattr__(self, name):
        for part in (self.__dict__["trainer"], getattr(self.__dict__["trainer"], "joint", None), self.__dict__["state"]):
            if part is not None and hasattr(part, name):
                return getattr(part, name)
        raise AttributeError(name)

    # the old names of the pieces that moved
    def bc_step(self):
        return self.trainer.step()

    def draw_joint(self, steps, *, rollout_terms=True):
        return self.trainer.joint.draw(steps, rollout_terms=rollout_terms)

    @property
    def opt_pe(self):
        return self.state.optimizers["pe"]

    @property
    def opt_v(self):
        return self.state.optimizers["v"]

    @property
    def opt_d(self):
        return self.state.optimizers["d"]

    def representation_loss(self):
        """The joint terms that need no rollouts (cVAE, contrastive), on fresh expert draws."""
        joint = self.trainer.joint
        loss, stats, _, _ = joint.joint_forward(joint.draw(1, rollout_terms=False)[0])
        return loss, {k: float(v) for k, v in stats.items()}

    def representation_step(self):
        """One optimizer step on :meth:`representation_loss` alone."""
        loss, stats = self.representation_loss()
        if _clip_step(self.state.optimizers["pe"], self.state.params["pe"], loss, _max_norm(self.state.cfg)) is None:
            self.state.skipped_steps += 1
        return stats
