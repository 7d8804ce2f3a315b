"""The desktop application: the only package that imports PySide6, pyvista, pyvistaqt, superqt.

Importing this package sets ``QT_API=pyside6`` so that qtpy (used by pyvistaqt and superqt,
which default to PyQt5) binds to PySide6, the one Qt binding faceapp depends on. Modules of
this package import PySide6 before pyvistaqt or superqt.
"""

import os as _os

_os.environ["QT_API"] = "pyside6"
