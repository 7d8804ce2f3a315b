"""``faceapp gui [FILE]``: open the desktop application (with FILE as the target)."""

from __future__ import annotations

NAME = "gui"
HELP = "open the desktop application (optionally with a target mesh or point cloud)"
ORDER = 10


def configure(parser) -> None:
    parser.add_argument("file", nargs="?", metavar="FILE",
                        help="target to open: OBJ, PLY, STL, OFF, glTF/GLB or VTK/VTP")


def run(args) -> int:
    from pathlib import Path

    from faceapp.errors import MeshFileError
    from faceapp.gui.app import run_gui

    path = None
    if args.file is not None:
        path = Path(args.file)
        if not path.is_file():
            raise MeshFileError(path, "no such file" if not path.exists() else "not a file")
    return run_gui(path)
