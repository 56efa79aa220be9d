"""The errors qcsane raises for bad input; each message names the problem.

The command line prints these as one line and exits with status 2; anything else is a
bug and is shown with its traceback.
"""

from __future__ import annotations

import signal


class QcsaneError(Exception):
    """Base of every expected (user-facing) error."""


class ConfigError(QcsaneError, ValueError):
    """A configuration or runtime value is invalid; the message names the field and what is allowed."""


class EnvError(QcsaneError, ValueError):
    """An environment cannot be used (unknown id, unsupported spaces, cannot be copied)."""


class ModelError(QcsaneError, ValueError):
    """A model file is missing, corrupt, or does not fit the environment."""


class CorruptFileError(QcsaneError, ValueError):
    """A file's content does not match the SHA-256 recorded with it (damaged, or edited by hand)."""


class TrainingError(QcsaneError, RuntimeError):
    """Training cannot go on (bad environment output, unusable run directory or checkpoint)."""


class StudyError(QcsaneError, ValueError):
    """A study's inputs do not fit (unknown dimension, runs that differ in more than one field, ...)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM stopped a sweep as Ctrl-C would (its trials checkpointed); the command line exits 143."""

    signum = signal.SIGTERM


ABORTED_STATUS = 4
"""Exit status of a run that a second stop signal aborted before it could save: not 130 or 143 (a saved stop)."""


class Aborted(KeyboardInterrupt):
    """A second stop signal (Ctrl-C twice, SIGTERM then SIGINT) stopped a run inside a step, where no checkpoint
    can be taken: nothing of that step was saved. The message says from where ``--resume`` continues."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    @classmethod
    def during(cls, step: int, run_dir: object, last: int | None) -> Aborted:
        """The abort of ``step``; ``last``: the step of the run's last checkpoint, None when it has none."""
        where = (
            f"--resume {run_dir} continues from step {last}, its last checkpoint"
            if last is not None
            else "the run has no checkpoint: it starts again from step 0"
        )
        return cls(
            f"aborted by a second signal during step {step}: nothing of it was saved, no checkpoint was "
            f"written; {where}"
        )
