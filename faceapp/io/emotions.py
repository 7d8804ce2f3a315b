"""Emotion sets on disk: named clips of AU curves (``resources/emotions.json`` and user files).

The file is JSON with a schema name and version::

    {"schema": "faceapp-emotions", "version": 1, "fps": 24, "frames": 30,
     "emotions": {"happiness": {"description": "...", "source": "...", "fps": 24, "frames": 30,
                                "aus": {"AU12": {"onset": 0.04, "peak": 0.42, "offset": 1.0,
                                                 "amplitude": 1.0, "acceleration": 0.6,
                                                 "deceleration": 0.3},
                                        "AU6": {"bumps": [{...}, {...}]}}}}}

``fps`` and ``frames`` per emotion are optional (the file's, else 24 and 30); ``amplitude``,
``acceleration`` and ``deceleration`` are optional (1, 0.5, 0.5). Any other top-level key (such
as ``about``) is kept free for comments. Every problem raises
:class:`faceapp.errors.EmotionSetError` naming the file, the emotion and the AU.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path

import faceapp
from faceapp.core.curves import CURVE_PARAMETERS, DEFAULT_FPS, DEFAULT_FRAMES, AUCurve, Clip, Curve, MultiCurve
from faceapp.errors import CurveError, EmotionSetError
from faceapp.io.atomic import atomic_write_text

EMOTIONS_SCHEMA = "faceapp-emotions"
EMOTIONS_VERSION = 1
BASIC_EMOTIONS = ("happiness", "surprise", "fear", "disgust", "anger", "sadness")
_REQUIRED = ("onset", "peak", "offset")
_CLIP_KEYS = {"description", "source", "fps", "frames", "aus"}


def default_emotions_path() -> Path:
    """The shipped emotion presets (``resources/emotions.json``)."""
    return faceapp.resources_dir() / "emotions.json"


def curve_to_dict(curve: Curve) -> dict:
    """JSON-ready parameters of a curve: six numbers, or ``{"bumps": [...]}`` for a sum."""
    if isinstance(curve, MultiCurve):
        return {"bumps": [b.to_dict() for b in curve.bumps]}
    return curve.to_dict()


def curve_from_dict(data, where: str = "curve") -> Curve:
    """A curve from :func:`curve_to_dict`'s form; :class:`EmotionSetError` naming ``where`` if bad."""
    if not isinstance(data, Mapping):
        raise EmotionSetError(f"{where}: a curve must be an object of parameters, got {type(data).__name__}")
    if "bumps" in data:
        extra = set(data) - {"bumps"}
        if extra:
            raise EmotionSetError(f"{where}: a multi-bump curve has only 'bumps', not {', '.join(sorted(extra))}")
        bumps = data["bumps"]
        if not isinstance(bumps, list) or not bumps:
            raise EmotionSetError(f"{where}: 'bumps' must be a non-empty list of curves")
        parts = [curve_from_dict(b, f"{where} bump {i + 1}") for i, b in enumerate(bumps)]
        try:
            return MultiCurve(tuple(parts))
        except CurveError as error:
            raise EmotionSetError(f"{where}: {error}") from None
    unknown = set(data) - set(CURVE_PARAMETERS)
    if unknown:
        raise EmotionSetError(f"{where}: unknown curve parameter(s) {', '.join(sorted(unknown))} "
                              f"(known: {', '.join(CURVE_PARAMETERS)})")
    missing = [name for name in _REQUIRED if name not in data]
    if missing:
        raise EmotionSetError(f"{where}: missing {', '.join(missing)}")
    for name, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise EmotionSetError(f"{where}: {name} must be a number, got {value!r}")
    try:
        return AUCurve(**data)
    except CurveError as error:
        raise EmotionSetError(f"{where}: {error}") from None


def parse_emotions(data, known_keys: Iterable[str] | None = None, origin: str = "emotions") -> dict[str, Clip]:
    """Clips from an emotion-set document (the parsed JSON).

    known_keys : the AU keys the caller can animate (the template's); any other key is reported.
    origin     : how to name the document in messages (a file name).
    returns    : {name: Clip} in file order
    """
    if not isinstance(data, Mapping):
        raise EmotionSetError(f"{origin}: an emotion set must be a JSON object")
    if data.get("schema") != EMOTIONS_SCHEMA:
        raise EmotionSetError(f"{origin}: not a faceapp emotion set (schema {data.get('schema')!r}, "
                              f"expected {EMOTIONS_SCHEMA!r})")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise EmotionSetError(f"{origin}: the version must be an integer, got {version!r}")
    if version > EMOTIONS_VERSION:
        raise EmotionSetError(f"{origin}: version {version} is newer than this faceapp reads ({EMOTIONS_VERSION})")
    if version < 1:
        raise EmotionSetError(f"{origin}: unknown version {version}")
    emotions = data.get("emotions")
    if not isinstance(emotions, Mapping) or not emotions:
        raise EmotionSetError(f"{origin}: 'emotions' must be a non-empty object of named clips")
    known = None if known_keys is None else tuple(known_keys)
    file_fps = data.get("fps", DEFAULT_FPS)
    file_frames = data.get("frames", DEFAULT_FRAMES)
    clips = {}
    for name, entry in emotions.items():
        where = f"{origin}: {name}"
        if not isinstance(entry, Mapping):
            raise EmotionSetError(f"{where}: an emotion must be an object with 'aus'")
        unknown = set(entry) - _CLIP_KEYS
        if unknown:
            raise EmotionSetError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}")
        aus = entry.get("aus")
        if not isinstance(aus, Mapping) or not aus:
            raise EmotionSetError(f"{where}: 'aus' must be a non-empty object of AU curves")
        if known is not None:
            strangers = [key for key in aus if key not in known]
            if strangers:
                raise EmotionSetError(f"{where}: unknown AU key(s) {', '.join(strangers)} "
                                      f"(known: {', '.join(known)})")
        curves = {key: curve_from_dict(curve, f"{where} {key}") for key, curve in aus.items()}
        for field_name in ("description", "source"):
            if not isinstance(entry.get(field_name, ""), str):
                raise EmotionSetError(f"{where}: {field_name} must be text")
        fps, frames = entry.get("fps", file_fps), entry.get("frames", file_frames)
        if isinstance(frames, float) and frames.is_integer():
            frames = int(frames)
        try:
            clips[name] = Clip(name, curves, fps, frames, entry.get("description", ""), entry.get("source", ""))
        except CurveError as error:
            raise EmotionSetError(f"{where}: {error}") from None
    return clips


def format_emotions(clips, about: str | None = None) -> dict:
    """The emotion-set document (JSON-ready) of ``clips`` ({name: Clip} or Clips)."""
    clip_list = list(clips.values()) if isinstance(clips, Mapping) else list(clips)
    names = [clip.name for clip in clip_list]
    if len(set(names)) != len(names):
        raise EmotionSetError("two clips have the same name: " + ", ".join(sorted({n for n in names if names.count(n) > 1})))
    document = {"schema": EMOTIONS_SCHEMA, "version": EMOTIONS_VERSION}
    if about:
        document["about"] = about
    emotions = {}
    for clip in clip_list:
        entry = {}
        if clip.description:
            entry["description"] = clip.description
        if clip.source:
            entry["source"] = clip.source
        entry["fps"] = int(clip.fps) if float(clip.fps).is_integer() else clip.fps
        entry["frames"] = clip.frames
        entry["aus"] = {key: curve_to_dict(curve) for key, curve in clip.curves.items()}
        emotions[clip.name] = entry
    document["emotions"] = emotions
    return document


def load_emotions(path=None, known_keys: Iterable[str] | None = None) -> dict[str, Clip]:
    """Read an emotion set (default: the shipped presets); :class:`EmotionSetError` if unusable."""
    path = default_emotions_path() if path is None else Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise EmotionSetError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise EmotionSetError(f"{path}: cannot read ({error})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise EmotionSetError(f"{path}: not valid JSON (line {error.lineno}, column {error.colno}: {error.msg})") from None
    return parse_emotions(data, known_keys, origin=path.name)


def save_emotions(path, clips, about: str | None = None) -> Path:
    """Write ``clips`` as an emotion set to ``path`` atomically; returns the path."""
    text = json.dumps(format_emotions(clips, about), indent=2) + "\n"
    return atomic_write_text(path, text)


def select_clips(clips: Mapping[str, Clip], names) -> dict[str, Clip]:
    """The clips named in ``names`` ("all", a comma-separated string or a list), in that order."""
    if names is None or names == "all" or names == ["all"]:
        return dict(clips)
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    missing = [n for n in names if n not in clips]
    if missing:
        raise EmotionSetError(f"unknown emotion(s) {', '.join(missing)} (available: {', '.join(clips)})")
    return {n: clips[n] for n in names}
