"""Table writers (Markdown and LaTeX) shared by every study, and the paper's "(mean, std)" cell."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def mean_std(mean: float, std: float) -> str:
    """The paper's cell format: (mean, std) with one decimal."""
    return f"({mean:.1f}, {std:.1f})"


def markdown_table(header: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table; every line ends with a newline."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|---" * len(header) + "|"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def latex_table(header: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    """A LaTeX tabular: first column left-aligned, the others centred."""
    lines = ["\\begin{tabular}{l" + "c" * (len(header) - 1) + "}", "\\hline", " & ".join(map(str, header)) + " \\\\"]
    lines += ["\\hline"] + [" & ".join(map(str, row)) + " \\\\" for row in rows] + ["\\hline", "\\end{tabular}"]
    return "\n".join(lines) + "\n"


def count(n: int, noun: str) -> str:
    """``n`` and the noun, singular for one: "1 episode", "20 episodes"."""
    return f"{n} {noun}" + ("" if n == 1 else "s")
