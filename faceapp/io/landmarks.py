"""Landmark files: JSON in the shape other tools and scripts rely on.

    {"format": "faceapp-landmarks", "version": 1,
     "landmarks": [{"name": "eye_outer_L", "position": [x, y, z]}, ...]}

Positions are in the target's own coordinates. Each landmark may carry ``"confidence"``
(0..1) and ``"source"``; other keys (top level and per landmark) are kept in
``LandmarkSet.extras`` and written back. A file with fewer than the 44 template names is
valid (partial work); registration refuses it, naming the missing ones.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from faceapp.core.landmarks import LandmarkSet
from faceapp.errors import LandmarkError
from faceapp.io.json_files import read_json_document

FORMAT = "faceapp-landmarks"
VERSION = 1
_KNOWN_KEYS = {"name", "position", "confidence", "source"}


def _fail(path, reason: str) -> LandmarkError:
    return LandmarkError(f"{path}: {reason}")


def parse_landmarks(document, path="<landmarks>", known_names=None) -> LandmarkSet:
    """A LandmarkSet from a decoded JSON ``document``; LandmarkError for anything malformed."""
    if not isinstance(document, dict):
        raise _fail(path, "expected a JSON object with format, version and landmarks")
    if document.get("format") != FORMAT:
        raise _fail(path, f"not a faceapp landmark file (format is {document.get('format')!r}, "
                          f"expected {FORMAT!r})")
    version = document.get("version")
    if version != VERSION or isinstance(version, bool):
        raise _fail(path, f"unsupported landmark file version {version!r} (this faceapp reads version {VERSION})")
    entries = document.get("landmarks")
    if not isinstance(entries, list):
        raise _fail(path, "'landmarks' must be a list")
    names, positions, confidence, sources, per_landmark = [], [], [], [], {}
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise _fail(path, f"landmark {i} is not an object")
        name = entry.get("name")
        if not isinstance(name, str) or not name:
            raise _fail(path, f"landmark {i} has no name")
        position = entry.get("position")
        if (not isinstance(position, list) or len(position) != 3
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in position)):
            raise _fail(path, f"landmark {name!r}: position must be a list of 3 numbers")
        if not all(math.isfinite(x) for x in position):
            raise _fail(path, f"landmark {name!r}: position has NaN or infinite coordinates")
        value = entry.get("confidence")
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                  or not math.isfinite(value)):
            raise _fail(path, f"landmark {name!r}: confidence must be a number")
        source = entry.get("source")
        if source is not None and not isinstance(source, str):
            raise _fail(path, f"landmark {name!r}: source must be a string")
        names.append(name)
        positions.append([float(x) for x in position])
        confidence.append(value)
        sources.append(source)
        others = {k: v for k, v in entry.items() if k not in _KNOWN_KEYS}
        if others:
            per_landmark[name] = others
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise _fail(path, f"duplicated landmark name(s): {', '.join(duplicated)}")
    if known_names is not None:
        known = set(known_names)
        unknown = [n for n in names if n not in known]
        if unknown:
            raise _fail(path, f"unknown landmark name(s): {', '.join(unknown)}")
    has_confidence = any(c is not None for c in confidence)
    has_sources = any(s is not None for s in sources)
    extras = {k: v for k, v in document.items() if k not in ("format", "version", "landmarks")}
    if per_landmark:
        extras["per_landmark"] = per_landmark
    return LandmarkSet(
        names=tuple(names),
        positions=np.array(positions, dtype=np.float64).reshape(-1, 3),
        confidence=np.array([1.0 if c is None else float(c) for c in confidence]) if has_confidence else None,
        sources=tuple(s or "" for s in sources) if has_sources else None,
        extras=extras,
    )


def read_landmarks(path, known_names=None) -> LandmarkSet:
    """Read a landmark file; ``known_names`` (e.g. the template's 44) rejects unknown names."""
    path = Path(path)
    document = read_json_document(path, "landmark file", _fail)
    return parse_landmarks(document, path, known_names)


def landmarks_document(landmarks: LandmarkSet) -> dict:
    """The JSON-ready dict of ``landmarks`` (extras written back)."""
    extras = dict(landmarks.extras)
    per_landmark = extras.pop("per_landmark", {}) or {}
    entries = []
    for i, name in enumerate(landmarks.names):
        entry = dict(per_landmark.get(name, {}))
        entry["name"] = name
        entry["position"] = [float(x) for x in landmarks.positions[i]]
        if landmarks.confidence is not None:
            entry["confidence"] = float(landmarks.confidence[i])
        if landmarks.sources is not None and landmarks.sources[i]:
            entry["source"] = landmarks.sources[i]
        entries.append(entry)
    document = {"format": FORMAT, "version": VERSION}
    document.update({k: v for k, v in extras.items() if k not in ("format", "version", "landmarks")})
    document["landmarks"] = entries
    return document


def write_landmarks(path, landmarks: LandmarkSet) -> Path:
    """Write ``landmarks`` to ``path`` atomically as a faceapp landmark file."""
    from faceapp.io.atomic import atomic_write_text

    return atomic_write_text(path, format_landmarks(landmarks))


def format_landmarks(landmarks: LandmarkSet) -> str:
    """The file text: top-level keys one per line, one landmark per line."""
    document = landmarks_document(landmarks)
    entries = document.pop("landmarks")
    lines = [f"  {json.dumps(key)}: {json.dumps(value, allow_nan=False)}," for key, value in document.items()]
    body = ",\n".join(f"    {json.dumps(entry, allow_nan=False)}" for entry in entries)
    lines.append('  "landmarks": [' + ("\n" + body + "\n  ]" if entries else "]"))
    return "{\n" + "\n".join(lines) + "\n}\n"
