"""The layering of DESIGN.md, read from every module's imports (ast; lazy imports included),
and the one error base class every project error derives from."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

from common.errors import MbrmError

REPO = Path(__file__).resolve().parents[1]
LIBRARIES = ("common", "data", "models", "ensemble", "experiments", "sampling", "metrics")
CLI_LAYER = ("cli", "train", "trainer", "evaluate", "predict", "demo")
# package -> what it must never import (DESIGN.md's rules, plus the layers above each one)
FORBIDDEN = {
    "common": {*LIBRARIES} - {"common"},
    "sampling": {"models", "data", "ensemble", "experiments"},
    "metrics": {"models", "ensemble", "experiments"},
    "data": {"models", "ensemble", "experiments"},
    "models": {"ensemble", "experiments"},
    "ensemble": {"experiments"},
    "experiments": set(),
}


def modules(package: str) -> list[Path]:
    return sorted(p for p in (REPO / package).rglob("*.py") if "__pycache__" not in p.parts)


def imports(path: Path) -> set[tuple[str, int]]:
    """(top-level name, line) of every import in the file, at any depth."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {(alias.name.split(".")[0], node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module.split(".")[0], node.lineno))
        elif isinstance(node, ast.ImportFrom):  # relative: stays inside its own package
            found.add((path.relative_to(REPO).parts[0], node.lineno))
    return found


@pytest.mark.parametrize("package", list(FORBIDDEN))
def test_package_imports_follow_the_layers(package):
    forbidden = FORBIDDEN[package] | set(CLI_LAYER) | {"tests", "bench"}
    broken = [
        f"{path.relative_to(REPO)}:{line} imports {name}"
        for path in modules(package)
        for name, line in sorted(imports(path))
        if name in forbidden
    ]
    assert broken == []


def test_the_rules_see_imports_inside_functions(tmp_path):
    probe = REPO / "data" / "frames.py"
    names = {name for name, _ in imports(probe)}
    assert {"numpy", "torch"} <= names
    lazy = tmp_path / "lazy.py"
    lazy.write_text("def f():\n    import models.base\n    from ensemble import pool\n")
    assert {name for name, _ in imports(lazy)} == {"models", "ensemble"}


def project_error_classes() -> list[tuple[str, str]]:
    """(module, class) of every exception class defined in the project's own code."""
    found = []
    files = [p for package in LIBRARIES for p in modules(package)]
    files += [REPO / f"{name}.py" for name in CLI_LAYER if (REPO / f"{name}.py").is_file()]
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            bases = [ast.unparse(b) for b in getattr(node, "bases", [])]
            if isinstance(node, ast.ClassDef) and any(
                b.endswith(("Error", "Exception")) for b in bases
            ):
                module = ".".join(path.relative_to(REPO).with_suffix("").parts)
                found.append((module.removesuffix(".__init__"), node.name))
    return found


@pytest.mark.parametrize(("module", "name"), project_error_classes(), ids=lambda value: value)
def test_every_project_error_derives_from_one_base(module, name):
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, MbrmError), f"{module}.{name} does not derive from MbrmError"


def test_the_error_scan_finds_the_known_errors():
    found = set(project_error_classes())
    assert {
        ("common.errors", "DataError"),
        ("common.errors", "EnsembleError"),
        ("common.errors", "ResultsExistError"),
        ("common.errors", "MetricsError"),
        ("common.errors", "ModelError"),
        ("sampling.types", "SamplingError"),
        ("common.errors", "UsageError"),
    } <= found
