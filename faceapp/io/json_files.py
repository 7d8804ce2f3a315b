"""Reading the JSON documents faceapp writes (landmark files, projects): every way a file can be
unreadable becomes one specific, one-line reason."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable


def read_json_document(path, kind: str, fail: Callable[[Path, str], Exception]):
    """The parsed JSON of the file at ``path`` (any JSON value; NaN/Infinity read as floats).

    kind    : what the file should be, for the messages ("landmark file", "project file")
    fail    : fail(path, reason) -> the exception to raise (e.g. a LandmarkError factory)
    A file that is not JSON reads "corrupt <kind> (invalid JSON at line 3, column 7: ...)".
    """
    path = Path(path)
    corrupt = f"corrupt {kind}"
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise fail(path, "no such file") from None
    except IsADirectoryError:
        raise fail(path, f"is a folder, not a {kind}") from None
    except OSError as error:
        raise fail(path, f"cannot read: {error.strerror or error}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise fail(path, f"{corrupt} (not UTF-8 text at byte {error.start})") from None
    try:
        return json.loads(text, parse_constant=float)
    except json.JSONDecodeError as error:
        raise fail(path, f"{corrupt} (invalid JSON at line {error.lineno}, column {error.colno}: {error.msg})") from None
    except RecursionError:
        raise fail(path, f"{corrupt} (JSON nested too deeply)") from None
