"""The layer contract of docs/adr/0001 and STYLE.md, checked on every module's imports.

    core      numpy/scipy/trimesh only: no faceapp.io/session/pipeline/gui/cli, no Qt, no VTK
    io        files: no session/pipeline/gui/cli, no Qt; pyvista/VTK only in the modules of
              PYVISTA_IN_IO (VTK file reading, off-screen rendering)
    session   no pipeline/gui/cli, no Qt, no VTK
    pipeline  no gui/cli, no Qt, no VTK
    tools     build scripts: no gui/cli, no Qt; pyvista only in PYVISTA_IN_TOOLS (figures)
    gui       the only package importing Qt (PySide6, qtpy, pyvistaqt, superqt); no cli
    cli       argparse over pipeline (and gui for `faceapp gui`): no Qt or VTK of its own

Imports are read with ``ast`` from every ``.py`` file of the package, including imports
inside functions (the deferred heavy imports are still dependencies).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import faceapp

PACKAGE_DIR = Path(faceapp.__file__).resolve().parent
LAYERS = ("core", "io", "session", "pipeline", "tools", "gui", "cli")
QT = {"PySide6", "PySide2", "PyQt5", "PyQt6", "shiboken6", "qtpy", "pyvistaqt", "superqt"}
VTK = {"pyvista", "vtk", "vtkmodules"}

# faceapp modules each layer must not import
FORBIDDEN_LAYERS = {
    "base": {"core", "io", "session", "pipeline", "tools", "gui", "cli"},
    "core": {"io", "session", "pipeline", "tools", "gui", "cli"},
    "io": {"session", "pipeline", "tools", "gui", "cli"},
    "session": {"pipeline", "tools", "gui", "cli"},
    "pipeline": {"tools", "gui", "cli"},
    "tools": {"gui", "cli"},
    "gui": {"cli", "tools"},
    "cli": {"tools"},
}
# third-party packages each layer must not import
FORBIDDEN_PACKAGES = {
    "base": QT | VTK,
    "core": QT | VTK,
    "io": QT | VTK,
    "session": QT | VTK,
    "pipeline": QT | VTK,
    "tools": QT | VTK,
    "gui": set(),
    "cli": QT | VTK,
}
# The explicit exceptions: modules allowed to use pyvista/VTK (never Qt), by name.
PYVISTA_IN_IO = {
    "faceapp.io.vtk",            # reading and writing .vtk/.vtp files
    "faceapp.io.render_views",   # off-screen renderings for the landmark detector
    "faceapp.io.render_maps",    # off-screen deviation colour-map pictures
    "faceapp.io.export_video",   # off-screen frames encoded to video
}
PYVISTA_IN_TOOLS = {
    "faceapp.tools.build_template",  # renders the docs/landmarks*.png figures off-screen
}
# Top-level modules outside the layers (``faceapp/__init__.py``, ``errors.py``) are "base";
# ``__main__`` is the entry point (it imports the cli).
ENTRY_POINTS = {"faceapp.__main__"}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else "base"


def imported_modules(source: str, module: str, is_package: bool) -> set[str]:
    """Absolute names of every module ``source`` imports (relative imports resolved)."""
    package = module if is_package else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module
            names.add(prefix)
            if prefix == "faceapp":  # ``from faceapp import gui`` imports the layer faceapp.gui
                names.update(f"faceapp.{alias.name}" for alias in node.names if alias.name != "*")
    return names


def violations(module: str, imports: set[str]) -> list[str]:
    """Every import of ``module`` that breaks the layer contract, as readable lines."""
    if module in ENTRY_POINTS:
        return []
    layer = layer_of(module)
    found = []
    for name in sorted(imports):
        top = name.split(".")[0]
        if top == "faceapp":
            target = layer_of(name)
            if name.count(".") >= 1 and target in FORBIDDEN_LAYERS[layer]:
                found.append(f"{module} ({layer}) imports {name} ({target})")
        elif top in FORBIDDEN_PACKAGES[layer]:
            allowed = (top in VTK and ((layer == "io" and module in PYVISTA_IN_IO)
                                       or (layer == "tools" and module in PYVISTA_IN_TOOLS)))
            if not allowed:
                found.append(f"{module} ({layer}) imports {name}")
    return found


def package_modules():
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        yield path, module_name(path)


def test_every_module_keeps_to_its_layer():
    problems = []
    count = 0
    for path, module in package_modules():
        source = path.read_text(encoding="utf-8")
        problems += violations(module, imported_modules(source, module, path.name == "__init__.py"))
        count += 1
    assert count > 10
    assert not problems, "layer contract broken:\n" + "\n".join(problems)


@pytest.mark.parametrize("module, source, expected", [
    ("faceapp.core.x", "import PySide6.QtCore", ["imports PySide6.QtCore"]),
    ("faceapp.core.x", "def f():\n    import pyvista as pv", ["imports pyvista"]),
    ("faceapp.core.x", "from faceapp.io.obj import parse_obj", ["imports faceapp.io.obj (io)"]),
    ("faceapp.core.x", "from ..io import obj", ["imports faceapp.io (io)"]),
    ("faceapp.core.x", "from faceapp import gui", ["imports faceapp.gui (gui)"]),
    ("faceapp.io.x", "import pyvista", ["imports pyvista"]),
    ("faceapp.io.vtk", "import pyvista", []),
    ("faceapp.io.vtk", "from qtpy import QtCore", ["imports qtpy"]),
    ("faceapp.io.x", "from faceapp.session import history", ["imports faceapp.session (session)"]),
    ("faceapp.session.x", "import superqt", ["imports superqt"]),
    ("faceapp.pipeline.x", "from faceapp.gui.app import run_gui", ["imports faceapp.gui.app (gui)"]),
    ("faceapp.pipeline.x", "from faceapp.io.meshes import load_mesh", []),
    ("faceapp.cli.commands.x", "from PySide6.QtWidgets import QApplication", ["imports PySide6.QtWidgets"]),
    ("faceapp.cli.commands.x", "from faceapp.gui.app import run_gui", []),
    ("faceapp.gui.x", "import pyvistaqt\nfrom faceapp.pipeline import demo", []),
    ("faceapp.gui.x", "from faceapp.cli.main import main", ["imports faceapp.cli.main (cli)"]),
    ("faceapp.errors", "from faceapp.core.mesh import Mesh", ["imports faceapp.core.mesh (core)"]),
])
def test_the_checker_catches_what_it_should(module, source, expected):
    found = violations(module, imported_modules(source, module, is_package=False))
    assert len(found) == len(expected)
    for line, fragment in zip(found, expected):
        assert fragment in line


def test_lower_layers_import_no_qt_at_run_time():
    """Import every core/io/session/pipeline module (except the named pyvista users) in a fresh
    process: no Qt or VTK module may end up loaded, not even through a third-party package."""
    modules = [module for path, module in package_modules()
               if layer_of(module) in ("core", "io", "session", "pipeline")
               and module not in PYVISTA_IN_IO]
    code = (
        "import importlib, json, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        f"bad = sorted({{m.split('.')[0] for m in sys.modules}} & set({sorted(QT | VTK)!r}))\n"
        "print(json.dumps(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    import json

    assert json.loads(result.stdout.strip().splitlines()[-1]) == []
