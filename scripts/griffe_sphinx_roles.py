"""A griffe extension for the docs site: the docstrings' Sphinx roles and doctest examples as Markdown.

qcsane's docstrings are written for ``help()`` and Sphinx (``:class:`~qcsane.model.Model```, ``>>>``
examples); mkdocstrings renders Markdown, where a role would show as its raw text and ``>>>`` as a
quote. Roles become code spans of the name (``~`` keeps the last part, as Sphinx does); a run of
``>>>`` lines becomes a Python code block. Nothing else of a docstring changes.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj):`(~?)([^`]+)`")


def _name(match: re.Match) -> str:
    short, target = match.group(1), match.group(2)
    return f"`{target.rsplit('.', 1)[-1] if short else target}`"


def _doctests(text: str) -> str:
    out: list[str] = []
    block: list[str] = []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith((">>>", "...")):
            block.append(re.sub(r"\s*# doctest:.*$", "", stripped[4:]))
            continue
        if block:
            out += ["```python", *block, "```"]
            block = []
        out.append(line)
    if block:
        out += ["```python", *block, "```"]
    return "\n".join(out)


def markdown(text: str) -> str:
    """A docstring with its roles and doctest examples in Markdown."""
    return _doctests(ROLE.sub(_name, text))


class SphinxRoles(griffe.Extension):
    def on_instance(self, *, node: Any, obj: griffe.Object, agent: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown(obj.docstring.value)
