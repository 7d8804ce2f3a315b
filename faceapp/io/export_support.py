"""What the exporters share: progress and cancellation hooks, and atomic folder output.

``progress(done, total, message)`` is called as work advances (the GUI's export dialog and the
CLI log drive a bar with it); ``cancel()`` is polled between steps and, when it returns True,
the export stops with :class:`faceapp.errors.ExportCancelled`, leaving nothing partial behind.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from faceapp.errors import ExportCancelled, ExportError

Progress = Callable[[int, int, str], None]
"""``progress(done, total, message)``."""
Cancel = Callable[[], bool]
"""``cancel() -> True`` to stop."""


def check_cancelled(cancel: Cancel | None) -> None:
    """Raise :class:`ExportCancelled` when ``cancel()`` says so."""
    if cancel is not None and cancel():
        raise ExportCancelled("export cancelled")


def report(progress: Progress | None, done: int, total: int, message: str) -> None:
    if progress is not None:
        progress(done, total, message)


@contextlib.contextmanager
def atomic_folder(path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``path``; on success it becomes ``path``.

    An existing ``path`` is moved aside first and deleted once the new folder is in place, so
    readers see the old complete folder or the new complete folder (never a half-written
    one). On any error, or on cancellation, the temporary folder is removed and ``path`` is
    left untouched.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ExportError(f"{path}: the folder {parent} does not exist")
    if path.exists() and not path.is_dir():
        raise ExportError(f"{path}: exists and is not a folder")
    try:
        temp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent))
    except OSError as error:
        raise ExportError(f"{path}: cannot create a folder in {parent} ({error.strerror or error})") from None
    try:
        yield temp
        os.chmod(temp, 0o777 & ~_UMASK)  # mkdtemp gives 0700; a plain mkdir would give this
        replace_path(temp, path)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise


def replace_path(source, destination) -> None:
    """Move the file or folder ``source`` to ``destination``, replacing what is there.

    An existing folder cannot be replaced in one ``os.replace``: it is moved aside first,
    put back if the move fails, and deleted after.
    """
    source, destination = Path(source), Path(destination)
    if not (destination.is_dir() and not destination.is_symlink()):
        os.replace(source, destination)
        return
    aside = Path(tempfile.mkdtemp(prefix=f".{destination.name}.", suffix=".old", dir=destination.parent))
    os.replace(destination, aside / destination.name)
    try:
        os.replace(source, destination)
    except BaseException:
        os.replace(aside / destination.name, destination)
        shutil.rmtree(aside, ignore_errors=True)
        raise
    shutil.rmtree(aside, ignore_errors=True)


@contextlib.contextmanager
def staging_folder(out_dir) -> Iterator[Path]:
    """Yield a hidden temporary folder inside ``out_dir`` (created if needed) to build outputs in.

    On success every top-level entry of it replaces the entry of the same name in ``out_dir``
    (see :func:`replace_path`); on any error or cancellation it is deleted and ``out_dir``
    keeps exactly what it had.
    """
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".faceapp-export.", suffix=".tmp", dir=out_dir))
    except OSError as error:
        raise ExportError(f"{out_dir}: cannot create the output folder ({error.strerror or error})") from None
    try:
        yield staging
        for entry in sorted(staging.iterdir()):
            if entry.is_dir():
                os.chmod(entry, 0o777 & ~_UMASK)
            replace_path(entry, out_dir / entry.name)
    except OSError as error:
        raise ExportError(f"{out_dir}: cannot write ({error.strerror or error})") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once at import: os.umask is process-wide, not thread-safe


def safe_file_stem(name: str) -> str:
    """A file-name-safe version of a clip or shape name (letters, digits, ``._-``; others become ``_``)."""
    import re

    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("._") or "clip"
    return stem[:100]
