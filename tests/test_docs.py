"""The documentation site: it builds strictly (a broken link or anchor fails), every public name has an API
entry, the pages' and the README's Python examples run, and the README stays a front page."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import qcsane

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
MKDOCS = Path(sys.executable).with_name("mkdocs")
SHOWN_ONLY = ("<!-- not run:", "<!-- host-loop -->")
"""Comments that mark a Python block as shown only: ``not run: why`` says why; the host loop of
docs/deploy.md is run by tests/test_export.py on the files it reads."""


def pages() -> list[Path]:
    """The site's pages written by hand (the results pages are records of runs, not examples) and the README."""
    found = [p for p in DOCS.rglob("*.md") if "results" not in p.relative_to(DOCS).parts[:1]]
    return sorted(found) + [REPO / "README.md"]


def python_blocks(text: str) -> list[tuple[int, str, str | None]]:
    """(line, code, why it is not run or None) of every ```python block of a Markdown text."""
    blocks, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].strip() == "```python":
            start = i
            before = next((lines[j].strip() for j in range(i - 1, -1, -1) if lines[j].strip()), "")
            i += 1
            code = []
            while lines[i].strip() != "```":
                code.append(lines[i])
                i += 1
            skip = before if before.startswith(SHOWN_ONLY) else None
            blocks.append((start + 1, "\n".join(code) + "\n", skip))
        i += 1
    return blocks


def examples() -> list[tuple[str, str]]:
    """(where, code) of every example to run, each distinct code once (the README repeats the quickstart's)."""
    seen: dict[str, str] = {}
    for page in pages():
        for line, code, skip in python_blocks(page.read_text()):
            if skip is None and code not in seen:
                seen[code] = f"{page.relative_to(REPO)}:{line}"
    return [(where, code) for code, where in seen.items()]


def build(docs_root: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(MKDOCS), "build", "--strict", "--config-file", str(docs_root / "mkdocs.yml"), "--site-dir", str(out)],
        cwd=docs_root,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )


@pytest.mark.slow
def test_the_site_builds_with_no_warning_and_a_broken_link_or_anchor_fails_it(tmp_path) -> None:
    built = build(REPO, tmp_path / "site")
    assert built.returncode == 0, built.stdout + built.stderr
    assert (tmp_path / "site" / "reference" / "qcsane" / "index.html").is_file()
    copy = tmp_path / "copy"
    shutil.copytree(DOCS, copy / "docs")
    shutil.copy(REPO / "mkdocs.yml", copy / "mkdocs.yml")
    os.symlink(REPO / "src", copy / "src")  # the API reference reads the package's source
    os.symlink(REPO / "scripts", copy / "scripts")  # and its docstrings through the griffe extension there
    guide = copy / "docs" / "guide" / "api.md"
    for broken in ("[gone](no-such-page.md)", "[gone](training.md#no-such-heading)"):
        guide.write_text((DOCS / "guide" / "api.md").read_text() + f"\n{broken}\n")
        failed = build(copy, tmp_path / "broken")
        assert failed.returncode != 0 and "Aborted with 1 warnings in strict mode" in failed.stdout + failed.stderr


def test_every_public_name_of_qcsane_has_an_api_entry() -> None:
    entries = set()
    for page in (DOCS / "reference").glob("*.md"):
        entries.update(re.findall(r"^::: ([\w.]+)", page.read_text(), flags=re.M))
    homes = {name: f"{module}.{name}" for name, module in qcsane._PUBLIC.items()}
    homes["__version__"] = "qcsane.version"
    missing = sorted(name for name in qcsane.__all__ if homes[name] not in entries)
    assert missing == []
    assert set(qcsane.__all__) == set(homes)  # a public name added to __all__ needs a home here too


def test_the_readme_is_a_front_page_whose_links_exist() -> None:
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    targets = [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if not t.startswith(("http", "#"))]
    assert targets and [t for t in targets if not (REPO / t).exists()] == []


def test_every_python_block_is_run_or_says_why_not() -> None:
    reasons = [
        (page.name, line, skip)
        for page in pages()
        for line, _, skip in python_blocks(page.read_text())
        if skip is not None and skip.startswith("<!-- not run:") and len(skip) < len("<!-- not run: x -->")
    ]
    assert reasons == []
    assert len(examples()) >= 2
    assert (
        python_blocks("<!-- not run: needs a GPU -->\n```python\nx = 1\n```\n")[0][2] == "<!-- not run: needs a GPU -->"
    )


@pytest.mark.slow
@pytest.mark.parametrize("where,code", examples(), ids=[w for w, _ in examples()])
def test_the_pages_python_examples_run(where, code, tmp_path) -> None:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}  # one thread: conftest.py
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env
    )
    assert done.returncode == 0, f"{where}:\n{done.stderr[-3000:]}"
