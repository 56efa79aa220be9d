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
