"""The trainer of a model, picked from the model registry's ``trainer`` field.

A trainer updates a :class:`~learner.algo.state.LearnerState` and holds nothing a checkpoint
needs: ``adversarial`` (:class:`~learner.algo.adversarial_trainer.AdversarialTrainer`,
``update(rollouts)``) or ``bc`` (:class:`~learner.algo.bc.BCTrainer`, ``step()``).
"""

from __future__ import annotations

from learner.algo.adversarial_trainer import AdversarialTrainer
from learner.algo.bc import BCTrainer
from learner.algo.state import LearnerState

TRAINERS = {"adversarial": AdversarialTrainer, "bc": BCTrainer}


def make_trainer(state: LearnerState) -> AdversarialTrainer | BCTrainer:
    return TRAINERS[state.model.trainer](state)
