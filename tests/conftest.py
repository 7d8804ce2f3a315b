"""Shared test set-up and fixtures.

Before anything imports Qt: ``QT_API=pyside6`` (qtpy, used by pyvistaqt and superqt, would
pick PyQt5) and a private ``XDG_CONFIG_HOME`` so QSettings written by the GUI tests (window
geometry, recent files) never touch the user's own settings. pytest-xvfb starts Xvfb for the
whole session, so the GUI tests get a real X display with Mesa.

Fixtures:
    repo_root    the project folder
    shared_data  ``faceapp.shared_data_dir()`` (../shared/data), failing clearly if missing
    ict_dir      shared_data / "ict-facekit"
    target_file  target_file("nefertiti") -> the one mesh file in that shared target folder
    make_file    make_file("name.obj", "text or bytes") -> a file in tmp_path
    template     the bundled template (``faceapp.io.template.load_template()``), loaded once
"""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

os.environ["QT_API"] = "pyside6"
_CONFIG_HOME = tempfile.mkdtemp(prefix="faceapp-test-config-")
os.environ["XDG_CONFIG_HOME"] = _CONFIG_HOME
atexit.register(shutil.rmtree, _CONFIG_HOME, ignore_errors=True)

import pytest  # noqa: E402

import faceapp  # noqa: E402

MESH_SUFFIXES = {".obj", ".ply", ".stl", ".off", ".glb", ".gltf", ".vtk", ".vtp"}


@pytest.fixture(scope="session")
def template():
    from faceapp.io.template import load_template

    return load_template()


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = faceapp.shared_data_dir()
    if not (path / "ict-facekit").is_dir() or not (path / "targets").is_dir():
        pytest.fail(f"shared data not found at {path}: put the shared folder beside the project "
                    "(../shared/data) or set FACEAPP_SHARED_DATA", pytrace=False)
    return path


@pytest.fixture(scope="session")
def ict_dir(shared_data) -> Path:
    return shared_data / "ict-facekit"


@pytest.fixture(scope="session")
def target_file(shared_data):
    """target_file(folder) -> the mesh file of ``shared/data/targets/<folder>/``."""

    def find(folder: str) -> Path:
        files = sorted(p for p in (shared_data / "targets" / folder).iterdir()
                       if p.suffix.lower() in MESH_SUFFIXES)
        if len(files) != 1:
            pytest.fail(f"expected one mesh file in targets/{folder}, found {[p.name for p in files]}")
        return files[0]

    return find


@pytest.fixture
def make_file(tmp_path):
    """make_file(name, content) -> Path: write text (UTF-8) or bytes to ``tmp_path / name``."""

    def make(name: str, content: str | bytes) -> Path:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content, encoding="utf-8")
        return path

    return make


def pytest_sessionfinish(session, exitstatus):
    """Let Qt background workers (GUI tests) finish before the interpreter shuts down."""
    if "PySide6.QtCore" in sys.modules:
        from PySide6.QtCore import QThreadPool

        QThreadPool.globalInstance().waitForDone(120000)
