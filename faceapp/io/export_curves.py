"""The sampled AU curves of each clip as CSV and JSON.

* ``<clip>.csv``: one row per frame, columns ``time`` (seconds, ``(frame - 1) / fps``),
  ``frame`` (1-based, as the frame files are numbered) and one column per AU key with the
  weight at that frame.
* ``curves.json``: ``{"schema": "faceapp-curves", "version": 1, "emotion_set": {...},
  "samples": {clip: {"fps", "times", "frames", "weights": {key: [...]}}}}`` where
  ``emotion_set`` is the clips' parameters as an emotion-set document
  (:func:`faceapp.io.emotions.format_emotions`, loadable with
  :func:`faceapp.io.emotions.parse_emotions`) and ``samples`` the sampled values.

Numbers are written with Python's ``repr`` (the shortest text that reads back exactly).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path

from faceapp.core.curves import Clip
from faceapp.errors import ExportError
from faceapp.io.emotions import format_emotions
from faceapp.io.export_support import Cancel, Progress, atomic_folder, check_cancelled, report, safe_file_stem

CURVES_SCHEMA = "faceapp-curves"
CURVES_VERSION = 1
CURVE_FORMATS = ("csv", "json")
JSON_NAME = "curves.json"


def format_curves_csv(clip: Clip) -> str:
    """CSV text of one clip's sampled curves (header ``time,frame,<AU keys>``)."""
    times, weights = clip.sample()
    for key in clip.keys:
        if any(c in key for c in ',"\n\r'):
            raise ExportError(f"AU key {key!r} cannot be a CSV column name")
    lines = [",".join(("time", "frame") + clip.keys)]
    for index, (time, row) in enumerate(zip(times.tolist(), weights.tolist())):
        lines.append(",".join([repr(time), str(index + 1)] + [repr(w) for w in row]))
    return "\n".join(lines) + "\n"


def curves_document(clips: Mapping[str, Clip]) -> dict:
    """The ``curves.json`` document: parameters (an emotion set) and samples of every clip."""
    samples = {}
    for name, clip in clips.items():
        times, weights = clip.sample()
        samples[name] = {"fps": clip.fps, "times": times.tolist(), "frames": list(range(1, clip.frames + 1)),
                         "weights": {key: weights[:, j].tolist() for j, key in enumerate(clip.keys)}}
    return {"schema": CURVES_SCHEMA, "version": CURVES_VERSION,
            "emotion_set": format_emotions(clips), "samples": samples}


def write_curves(folder, clips: Mapping[str, Clip], formats: Iterable[str] = CURVE_FORMATS, *,
                 progress: Progress | None = None, cancel: Cancel | None = None) -> list[Path]:
    """Write ``<clip>.csv`` per clip and/or ``curves.json`` into ``folder`` (replaced as a whole)."""
    formats = tuple(dict.fromkeys(f.lower() for f in formats))
    unknown = [f for f in formats if f not in CURVE_FORMATS]
    if unknown or not formats:
        raise ExportError(f"curve formats must be among {', '.join(CURVE_FORMATS)}, got {', '.join(unknown) or 'none'}")
    if not clips:
        raise ExportError("no clips to export")
    stems = {name: safe_file_stem(name) for name in clips}
    if len(set(stems.values())) != len(stems):
        raise ExportError("two clip names map to the same file name: " + ", ".join(clips))
    folder = Path(folder)
    written = []
    total = len(clips) * ("csv" in formats) + ("json" in formats)
    with atomic_folder(folder) as temp:
        done = 0
        if "csv" in formats:
            for name, clip in clips.items():
                check_cancelled(cancel)
                (temp / f"{stems[name]}.csv").write_text(format_curves_csv(clip), encoding="utf-8")
                written.append(folder / f"{stems[name]}.csv")
                done += 1
                report(progress, done, total, f"curves of {name}")
        if "json" in formats:
            check_cancelled(cancel)
            (temp / JSON_NAME).write_text(json.dumps(curves_document(clips), indent=1) + "\n", encoding="utf-8")
            written.append(folder / JSON_NAME)
            report(progress, total, total, "curves.json")
    return written
