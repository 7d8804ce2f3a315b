"""Helpers shared by the GUI tests."""

from __future__ import annotations

from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QApplication, QMessageBox


class DialogAnswer:
    """Answers every modal message box that appears (keeping its text) with ``button``."""

    def __init__(self, button=None):
        self.button = button
        self.texts: list[str] = []
        self.timer = QTimer()
        self.timer.setInterval(30)
        self.timer.timeout.connect(self._answer)
        self.timer.start()

    def _answer(self):
        box = QApplication.activeModalWidget()
        if isinstance(box, QMessageBox):
            self.texts.append(box.text())
            target = box.button(self.button) if self.button is not None else None
            (target.click() if target is not None else box.accept())

    def stop(self):
        self.timer.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
