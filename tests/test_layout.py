"""The house's import rules (docs/LAYOUT.md): data flows cli -> studies -> pipeline -> models -> geometry."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# what each room may not import
FORBIDDEN = {"geometry": {"models", "pipeline", "studies", "cli"}, "models": {"pipeline", "studies", "cli"},
             "pipeline": {"studies", "cli"}, "studies": {"cli"}}


def imported_packages(path: Path) -> set[str]:
    """The top-level packages a module imports, anywhere in it (function-level imports too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("room", sorted(FORBIDDEN))
def test_no_room_imports_upward(room):
    wrong = {str(p.relative_to(ROOT)): sorted(imported_packages(p) & FORBIDDEN[room])
             for p in (ROOT / room).rglob("*.py")}
    assert {k: v for k, v in wrong.items() if v} == {}


def test_the_import_scan_sees_function_level_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import os\n\ndef f():\n    from pipeline.train import train\n    import studies.dynamic\n")
    assert imported_packages(module) == {"os", "pipeline", "studies"}
