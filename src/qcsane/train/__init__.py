"""Algorithm 1: the training loop (:mod:`.loop`), its checkpoints and exact resume (:mod:`.checkpoint`),
and what a run writes while it trains (:mod:`.logger`)."""

from qcsane.errors import TrainingError
from qcsane.train.loop import Trainer

__all__ = ["Trainer", "TrainingError"]
