"""The run directory as a contract: its layout and readers (:mod:`.layout`), its lock and lease (:mod:`.lock`).

Training, sweeps, studies and deployment reach a run directory only through this package.
"""

from qcsane.rundir.layout import (
    CONFIG,
    METRICS,
    MODEL_BEST,
    MODEL_LAST,
    POINTER,
    SNAPSHOTS,
    Checkpoint,
    latest,
    snapshot,
    trained_config,
)
from qcsane.rundir.lock import RunDirLocked, RunLock, describe, lock_state

__all__ = [
    "CONFIG",
    "METRICS",
    "MODEL_BEST",
    "MODEL_LAST",
    "POINTER",
    "SNAPSHOTS",
    "Checkpoint",
    "RunDirLocked",
    "RunLock",
    "describe",
    "latest",
    "lock_state",
    "snapshot",
    "trained_config",
]
