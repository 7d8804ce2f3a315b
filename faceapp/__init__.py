"""faceapp: map FACS Action Unit expressions onto any 3D face, animate and export them.

Layers, bottom up (see docs/adr/0001-layers.md):
core (arrays only) -> io (files) -> session (the document) -> pipeline (headless job)
-> gui (the only Qt/VTK user) and cli (argparse over pipeline).
"""

from pathlib import Path as _Path
import os as _os

__version__ = "0.1.0"


def resources_dir() -> _Path:
    """The folder of shipped resources (template, AU table, emotions, licences).

    ``FACEAPP_RESOURCES`` overrides it (the standalone build sets it); otherwise it is the
    ``resources/`` folder beside the package (an editable or source install).
    """
    override = _os.environ.get("FACEAPP_RESOURCES")
    if override:
        return _Path(override)
    return _Path(__file__).resolve().parent.parent / "resources"


def shared_data_dir() -> _Path:
    """The shared data folder (``../shared/data`` beside the project), or ``FACEAPP_SHARED_DATA``."""
    override = _os.environ.get("FACEAPP_SHARED_DATA")
    if override:
        return _Path(override)
    return _Path(__file__).resolve().parent.parent.parent / "shared" / "data"
