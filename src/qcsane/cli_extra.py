"""Subcommands beyond training: benchmarks and the paper's studies."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the extra subcommands to the ``qcsane`` parser."""
    from qcsane import bench, studies

    bench.register(sub)
    studies.register(sub)
