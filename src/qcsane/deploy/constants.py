"""The energy per operation the estimates use (no torch here: the command line reads it for its help)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EnergyConstants:
    """Energy per operation, in picojoules."""

    e_ac: float = 0.9
    """One 32-bit floating-point accumulate (a synaptic operation), 45 nm (Horowitz 2014)."""
    e_mac: float = 4.6
    """One 32-bit floating-point multiply-accumulate, 45 nm (Horowitz 2014)."""
    e_read: float = 5.0
    """One 32-bit weight read from an 8 KB SRAM, 45 nm (Horowitz 2014: 10 pJ per 64-bit word): the memory term."""


DEFAULT_ENERGY = EnergyConstants()
"""The published 45 nm figures."""
