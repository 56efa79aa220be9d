"""The house's shape, read from the source: no circle between its parts, no arrow back up, studies off the trainer."""

from __future__ import annotations

import ast
from pathlib import Path

import qcsane

ROOT = Path(qcsane.__file__).parent


def imports() -> dict[str, set[str]]:
    """Each module of qcsane -> the qcsane modules it imports (at the top or inside a function)."""
    found: dict[str, set[str]] = {}
    for file in ROOT.rglob("*.py"):
        parts = file.relative_to(ROOT.parent).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        targets = found.setdefault(module, set())
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("qcsane"):
                base = str(node.module)
                targets.update(f"{base}.{a.name}" if base == "qcsane" else base for a in node.names)
            elif isinstance(node, ast.Import):
                targets.update(a.name for a in node.names if a.name.startswith("qcsane"))
    return found


def part(module: str) -> str:
    """The part of the house a module belongs to: qcsane.<part>[...]."""
    return module.split(".")[1] if "." in module else module


def arrows() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for module, targets in imports().items():
        for target in targets:
            if part(module) != part(target):
                out.setdefault(part(module), set()).add(part(target))
    return out


def test_the_parts_of_the_house_import_each_other_without_a_circle() -> None:
    graph = arrows()
    seen: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> None:
        seen[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            assert seen.get(nxt) != "open", f"import circle: {' -> '.join([*path, nxt])}"
            if nxt not in seen:
                visit(nxt, [*path, nxt])
        seen[node] = "done"

    for node in sorted(graph):
        if node not in seen:
            visit(node, [node])


def test_nothing_below_the_command_line_imports_it() -> None:
    assert [m for m, t in arrows().items() if "cli" in t and m not in ("__main__",)] == []


def test_studies_sweeps_and_deployment_never_reach_into_the_trainer() -> None:
    """They read run directories through qcsane.rundir; a sweep trains through QCSANE.learn."""
    users = {m: sorted(t) for m, t in imports().items() if part(m) in ("studies", "sweep", "deploy")}
    assert {
        m: [t for t in ts if part(t) == "train"] for m, ts in users.items() if any(part(t) == "train" for t in ts)
    } == {}


def test_the_reference_is_independent_of_the_library_it_specifies() -> None:
    """The specification imports only configuration, environments and seeds; the model never imports it."""
    graph = arrows()
    assert graph["reference"] <= {"config", "envs", "seeds"}, graph["reference"]
    assert "reference" not in graph["model"] and "reference" not in graph.get("studies", set())


def test_the_test_would_see_a_circle(tmp_path, monkeypatch) -> None:
    """The circle check can fail: an added arrow back is found."""
    real = arrows()
    monkeypatch.setitem(globals(), "arrows", lambda: {**real, "config": {*real.get("config", ()), "model"}})
    try:
        test_the_parts_of_the_house_import_each_other_without_a_circle()
    except AssertionError as exc:
        assert "import circle" in str(exc)
    else:
        raise AssertionError("a circle config -> model -> config went unseen")


def misplaced_docstrings(source: str) -> list[str]:
    """Functions whose first statement is not their docstring but their second is a string: a docstring an
    import slipped above (Python then keeps no ``__doc__``). Not classes: there a string after a field is
    that field's docstring."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and len(node.body) > 1:
            first, second = node.body[0], node.body[1]
            is_text = [
                isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant) and isinstance(s.value.value, str)
                for s in (first, second)
            ]
            if is_text == [False, True]:
                found.append(f"{node.name} (line {node.lineno})")
    return found


def test_every_docstring_is_where_python_reads_it() -> None:
    found = {str(f.relative_to(ROOT)): misplaced_docstrings(f.read_text()) for f in ROOT.rglob("*.py")}
    assert {f: names for f, names in found.items() if names} == {}
    assert misplaced_docstrings('def f():\n    import torch\n\n    """What f does."""\n') == ["f (line 1)"]


def root_names(source: str) -> list[str]:
    """Names a module takes from the package root that are not submodules (``from qcsane import QCSANE``):
    an arrow back up to the top, through the package's lazy public table."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module == "qcsane":
            found += [
                a.name
                for a in node.names
                if not (ROOT / f"{a.name}.py").exists() and not (ROOT / a.name / "__init__.py").exists()
            ]
    return found


def test_no_module_reads_a_name_through_the_package_root() -> None:
    """The version is a leaf (qcsane.version); the root's public names are for users, not for qcsane's modules."""
    found = {str(f.relative_to(ROOT)): root_names(f.read_text()) for f in ROOT.rglob("*.py")}
    assert {f: names for f, names in found.items() if names} == {}
    assert root_names("from qcsane import __version__, losses\n") == ["__version__"]
    top = ast.parse((ROOT / "__init__.py").read_text()).body  # what importing the package runs (not TYPE_CHECKING)
    eager = {n.module for n in top if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("qcsane")}
    assert eager == {"qcsane.version"} and imports()["qcsane.version"] == set()


STUDY_LAYERS = ("defaults", "figures", "attacks", "paper", "analysis")
"""studies/ by job, bottom up: every study's defaults; presentation primitives (tables, plots, video); the
attacks (methods, searches, robust Sarsa, a model's grid); the paper's studies of a model; many runs at once
(aggregation, statistics, the report)."""


def test_studies_is_split_by_job_and_its_folders_import_only_downwards() -> None:
    studies = ROOT / "studies"
    folders = sorted(p.name for p in studies.iterdir() if (p / "__init__.py").is_file())
    assert folders == sorted(STUDY_LAYERS[1:]) and sorted(p.stem for p in studies.glob("*.py")) == [
        "__init__",
        "defaults",
    ]
    upward = []
    for module, targets in imports().items():
        if module.startswith("qcsane.studies.") and module.count(".") >= 2:
            mine = module.split(".")[2]
            for target in targets:
                if target.startswith("qcsane.studies.") and target.count(".") >= 2:
                    theirs = target.split(".")[2]
                    if STUDY_LAYERS.index(theirs) > STUDY_LAYERS.index(mine):
                        upward.append(f"{module} -> {target}")
    assert upward == []
