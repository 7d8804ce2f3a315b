"""Render packaging/icons/faceapp.svg to the 256 px PNG the window and the desktop entry use.

Run from the repository root after editing the SVG:  python packaging/render_icon.py
"""

from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtGui import QGuiApplication, QImage, QPainter
from PySide6.QtSvg import QSvgRenderer

ICONS = Path(__file__).resolve().parent / "icons"


def render(svg: Path, png: Path, size: int = 256) -> None:
    renderer = QSvgRenderer(str(svg))
    if not renderer.isValid():
        raise SystemExit(f"{svg}: not a valid SVG")
    image = QImage(size, size, QImage.Format.Format_ARGB32)
    image.fill(Qt.GlobalColor.transparent)
    painter = QPainter(image)
    painter.setRenderHint(QPainter.RenderHint.Antialiasing)
    renderer.render(painter)
    painter.end()
    if not image.save(str(png)):
        raise SystemExit(f"{png}: cannot write")


if __name__ == "__main__":
    app = QGuiApplication(["render_icon", "-platform", "offscreen"])
    render(ICONS / "faceapp.svg", ICONS / "faceapp.png")
    print(ICONS / "faceapp.png")
