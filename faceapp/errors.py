"""Errors faceapp raises for bad input: each carries a one-line, user-facing reason.

The CLI prints ``str(error)`` on one line and exits 1; the GUI shows it in a message box.
Anything else escaping is a bug.
"""

from __future__ import annotations


class FaceappError(Exception):
    """Base of every error that is the input's fault, not faceapp's."""


class MeshLoadError(FaceappError):
    """A mesh or point-cloud file cannot be read (the message names the file and the reason)."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class UnknownFormatError(MeshLoadError):
    """The file's extension or content is no format faceapp reads."""


class EmptyMeshError(MeshLoadError):
    """The file holds no vertices (or no usable faces and no points)."""


class MeshTooLargeError(MeshLoadError):
    """The file would need more memory than this machine has."""


class MeshFileError(MeshLoadError):
    """The path is missing, a folder, or cannot be opened."""


class MeshFormatError(MeshLoadError):
    """The content is malformed for its format (syntax, wrong counts, bad encoding...)."""


class TruncatedMeshError(MeshFormatError):
    """The file ends before the data its header or structure announces."""


class FaceIndexError(MeshFormatError):
    """A face refers to a vertex that does not exist (the message names the face or line)."""


class NonFiniteCoordinatesError(MeshLoadError):
    """Vertex coordinates are NaN or infinite (the message says how many)."""


class MeshWriteError(FaceappError):
    """A mesh cannot be written (unsupported attribute for the format, unwritable folder...)."""


class LandmarkError(FaceappError):
    """A landmark file or set is unusable (malformed, unknown names, missing, wild positions)."""


class RegistrationError(FaceappError):
    """The template cannot be fitted to the target with the given input."""


class OutOfMemoryError(FaceappError):
    """A stage would need more memory than this machine has (checked before allocating)."""


class TemplateError(FaceappError):
    """The shipped template resources are missing or inconsistent."""


class ExportError(FaceappError):
    """An export failed (nothing partial is left behind)."""


class Cancelled(FaceappError):
    """The user cancelled a long job (a run, an export); nothing partial is left behind."""


class ExportCancelled(ExportError, Cancelled):
    """The user cancelled an export (nothing partial is left behind)."""


class JobSettingsError(FaceappError):
    """A job's settings are unusable (unknown export, method or units, frames below 1...)."""


class CurveError(FaceappError):
    """AU temporal curve parameters are unusable (onset after peak, amplitude out of range...)."""


class EmotionSetError(FaceappError):
    """An emotion set (file or data) is unusable (malformed, unknown version or AU keys, bad curve)."""


class ProjectError(FaceappError):
    """A project file is unusable (corrupt, newer schema, missing results sidecar...)."""


class ProjectTargetError(ProjectError):
    """A project's target file is missing (the message names where it was looked for)."""
