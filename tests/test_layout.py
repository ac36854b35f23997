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


CHECK_SCRIPTS = """
import runpy, sys
from pathlib import Path
root, scripts = Path(sys.argv[1]), sys.argv[2:]
clean = [p for p in sys.path if p and Path(p).resolve() != root]
ours = ("bench", "pipeline", "models", "geometry", "studies", "cli")
for script in scripts:
    sys.path[:] = clean  # as `python bench/x.py` from elsewhere: its own folder first, not the repository's root
    sys.path.insert(0, str(Path(script).parent))
    for name in [m for m in sys.modules if m.split(".")[0] in ours]:
        del sys.modules[name]
    runpy.run_path(script, run_name="imported_by_the_layout_test")  # its imports, not its main()
"""


def test_every_benchmark_script_starts_from_any_folder(tmp_path):
    """The benchmarks are run as scripts (``python bench/x.py``), where the repository's root is not on the path
    and ``bench`` is not an installed package: each must import from anywhere."""
    import subprocess
    import sys

    scripts = sorted(str(p) for p in (ROOT / "bench").glob("*.py") if p.name != "__init__.py")
    done = subprocess.run([sys.executable, "-c", CHECK_SCRIPTS, str(ROOT), *scripts], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr.strip().splitlines()[-1]
