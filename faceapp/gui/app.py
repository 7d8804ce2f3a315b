"""Starting the desktop application: ``run_gui`` creates the QApplication and the main window.

Nothing heavy is imported at module level so the CLI can check :func:`display_available`
cheaply; PySide6 is imported before pyvistaqt/superqt (``QT_API=pyside6``, see faceapp.gui).
"""

from __future__ import annotations

import os
import sys

from faceapp.errors import FaceappError

NO_DISPLAY = ("no display to open the window on (DISPLAY and WAYLAND_DISPLAY are unset): "
              "run it under xvfb-run, or use `faceapp demo --headless`")


def display_available() -> bool:
    """Whether a window can be shown: an X or Wayland display, or a Qt platform chosen explicitly."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                or os.environ.get("QT_QPA_PLATFORM"))


def create_application(argv: list[str] | None = None):
    """The process's QApplication (created on first call) with faceapp's name and icon."""
    if not display_available():
        raise FaceappError(NO_DISPLAY)
    import faceapp.gui  # noqa: F401  (QT_API=pyside6)
    from PySide6.QtGui import QIcon
    from PySide6.QtWidgets import QApplication

    from faceapp.gui.main_window import icon_path

    app = QApplication.instance()
    if app is None:
        app = QApplication(list(argv) if argv is not None else [sys.argv[0]])
    app.setApplicationName("faceapp")
    app.setOrganizationName("faceapp")
    app.setApplicationDisplayName("faceapp")
    app.setDesktopFileName("faceapp")
    path = icon_path()
    if path is not None:
        app.setWindowIcon(QIcon(str(path)))
    return app


def run_gui(path=None) -> int:
    """Open the main window (and ``path`` in it, when given); returns the exit code."""
    app = create_application()
    from PySide6.QtCore import QThreadPool, QTimer

    from faceapp.gui.main_window import MainWindow

    window = MainWindow()
    window.show()
    if path is not None:
        QTimer.singleShot(0, lambda: window.open_file(path))
    else:
        QTimer.singleShot(0, window.offer_recovery)  # work an earlier session left unsaved
    code = int(app.exec())
    QThreadPool.globalInstance().waitForDone(30000)  # let background workers finish their step
    return code
