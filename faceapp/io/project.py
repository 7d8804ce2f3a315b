"""Project files: the whole job on disk, a JSON document with its numeric results beside it.

    <name>.faceapp        JSON, schema "faceapp-project" version 1 (below)
    <name>.faceapp.npz    the numeric results (conformed template, per-vertex fitting errors)

The JSON document::

    {"format": "faceapp-project", "version": 1, "saved": "2026-12-14T21:00:00+00:00",
     "target": {"path": "../scans/bust.obj", "absolute": "/abs/scans/bust.obj",
                "size": 123456, "sha256": "..."},
     "landmarks": {... a faceapp landmark file (faceapp.io.landmarks) ...},
     "current_landmark": "nose_tip",
     "registration": {"options": {... RegistrationOptions, schedules as [stiffness, weight, iterations] ...}},
     "transfer": {"method": "localmap", "unfold": true, "cut_openings": false},
     "results": {"sidecar": "bust.faceapp.npz", "token": "hex", "arrays": ["conformed", ...],
                 "info": {"face_size": 12.3, ...}},
     "clips": {... an emotion set (faceapp.io.emotions) ...},
     "selection": {"shape": "AU12", "clip": "happiness", "frame": 0, "preview": {"AU12": 0.5}},
     "extras": {...}}

The target is referenced, never copied: by its path relative to the project file (so a
project folder can move with its target), its absolute path as a fallback, and its size and
SHA-256 to notice a changed file. Both files are written atomically (:mod:`faceapp.io.atomic`),
the sidecar first; a token shared by the two tells a sidecar of another save apart (its results
are then dropped with a warning: the landmarks, the precious part, still load).

Every problem raises :class:`faceapp.errors.ProjectError` with a one-line reason naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
import zipfile
from dataclasses import asdict, dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from faceapp.core.landmarks import LandmarkSet
from faceapp.core.transfer_settings import TransferSettings
from faceapp.errors import EmotionSetError, LandmarkError, ProjectError
from faceapp.io.json_files import read_json_document

PROJECT_FORMAT = "faceapp-project"
PROJECT_VERSION = 1
PROJECT_SUFFIX = ".faceapp"
SIDECAR_SUFFIX = ".npz"
_SCHEDULES = ("coarse_schedule", "dense_schedule")


@dataclass(frozen=True)
class TargetReference:
    """Where a project's target is and how it looked when the project was saved.

    path   : the file (absolute), found relative to the project first, then by absolute path
    size   : bytes, or None when unknown
    sha256 : hex digest of the content, or None when unknown
    stored : the path as written in the project (relative when possible)
    """

    path: Path
    size: int | None = None
    sha256: str | None = None
    stored: str = ""

    @property
    def exists(self) -> bool:
        return self.path.is_file()

    def changed(self) -> bool:
        """Whether the file differs from the saved size/hash (False when it cannot be told)."""
        if not self.exists:
            return False
        if self.size is not None and self.path.stat().st_size != self.size:
            return True
        return self.sha256 is not None and file_sha256(self.path) != self.sha256


@dataclass(frozen=True, eq=False)
class ProjectData:
    """Everything a project file holds, as faceapp types (what the session document converts).

    target           : TargetReference or None (no target opened)
    landmarks        : LandmarkSet (placed ones only; confidence of proposed ones)
    current_landmark : the landmark to place next, or None
    options          : faceapp.core.nonrigid.RegistrationOptions
    transfer         : faceapp.core.transfer_settings.TransferSettings (the defaults in files without one)
    results          : {name: array} numeric results ({} when none)
    results_info     : JSON-ready facts about the results (face size, report...)
    clips            : {name: faceapp.core.curves.Clip} the clips being edited ({} for the presets)
    selection        : JSON-ready view state (selected shape/AU, clip, frame, preview weights)
    extras           : any other JSON-ready facts (e.g. which project a recovery file stands for)
    warnings         : what reading noticed (a results sidecar of another save...), one line each
    """

    target: TargetReference | None
    landmarks: LandmarkSet
    current_landmark: str | None
    options: object
    results: dict = field(default_factory=dict)
    results_info: dict = field(default_factory=dict)
    clips: dict = field(default_factory=dict)
    selection: dict = field(default_factory=dict)
    extras: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    transfer: object = None


def file_sha256(path) -> str:
    """Hex SHA-256 of a file's content (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def target_reference(target_path) -> TargetReference:
    """The reference to ``target_path`` as it is now (absolute path, size, hash)."""
    path = Path(target_path).resolve()
    return TargetReference(path=path, size=path.stat().st_size, sha256=file_sha256(path), stored=str(path))


def sidecar_path(path) -> Path:
    """The results file beside a project file: ``bust.faceapp`` -> ``bust.faceapp.npz``."""
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


# ------------------------------------------------------------------------------ options
def options_to_json(options) -> dict:
    """JSON-ready registration options (schedules as [stiffness, landmark weight, iterations])."""
    out = {}
    for f in fields(options):
        value = getattr(options, f.name)
        if f.name in _SCHEDULES:
            value = [[float(s.stiffness), float(s.landmark_weight), int(s.max_iterations)] for s in value]
        out[f.name] = value
    return out


def options_from_json(data, where: str = "options"):
    """RegistrationOptions from :func:`options_to_json`'s form; unknown keys are returned as warnings.

    returns : (RegistrationOptions, [warning lines])
    """
    from faceapp.core.nonrigid import RegistrationOptions, ScheduleStep

    if not isinstance(data, dict):
        raise ProjectError(f"{where}: registration options must be an object")
    known = {f.name: f for f in fields(RegistrationOptions)}
    unknown = sorted(set(data) - set(known))
    values = {}
    for name, value in data.items():
        if name not in known:
            continue
        if name in _SCHEDULES:
            if not isinstance(value, list) or not all(isinstance(s, list) and len(s) == 3 for s in value):
                raise ProjectError(f"{where}: {name} must be a list of [stiffness, landmark weight, iterations]")
            try:
                value = tuple(ScheduleStep(float(s[0]), float(s[1]), int(s[2])) for s in value)
            except (TypeError, ValueError):
                raise ProjectError(f"{where}: {name} holds a non-number") from None
        values[name] = value
    try:
        options = RegistrationOptions(**values)
    except (TypeError, ValueError) as error:
        raise ProjectError(f"{where}: {error}") from None
    warnings = [f"{where}: ignored unknown option(s) {', '.join(unknown)}"] if unknown else []
    return options, warnings


# ------------------------------------------------------------------------------ writing
def _stored_target_path(target: Path, folder: Path) -> str:
    try:
        return Path(os.path.relpath(target, folder)).as_posix()
    except ValueError:  # another drive (Windows)
        return str(target)


def format_project(data: ProjectData, path, token: str | None = None) -> dict:
    """The JSON document of ``data`` saved as ``path`` (target path relative to its folder)."""
    from faceapp.io.emotions import format_emotions
    from faceapp.io.landmarks import landmarks_document

    folder = Path(path).resolve().parent
    document: dict = {"format": PROJECT_FORMAT, "version": PROJECT_VERSION,
                      "saved": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    if data.target is not None:
        target = Path(data.target.path).resolve()
        document["target"] = {"path": _stored_target_path(target, folder), "absolute": str(target),
                              "size": data.target.size, "sha256": data.target.sha256}
    else:
        document["target"] = None
    document["landmarks"] = landmarks_document(data.landmarks)
    document["current_landmark"] = data.current_landmark
    document["registration"] = {"options": options_to_json(data.options)}
    if data.transfer is not None:
        document["transfer"] = asdict(data.transfer)
    if data.results:
        document["results"] = {"sidecar": sidecar_path(path).name, "token": token,
                               "arrays": sorted(data.results), "info": data.results_info}
    else:
        document["results"] = None
    document["clips"] = format_emotions(data.clips) if data.clips else None
    document["selection"] = data.selection
    document["extras"] = data.extras
    return document


def write_project(path, data: ProjectData) -> Path:
    """Write ``data`` as the project file ``path`` (and its results sidecar), atomically; returns the path.

    Without results, a stale sidecar of an earlier save is removed.
    """
    from faceapp.io.atomic import atomic_output, atomic_write_text

    path = Path(path)
    if not path.parent.is_dir():
        raise ProjectError(f"{path}: the folder {path.parent} does not exist")
    token = uuid.uuid4().hex if data.results else None
    try:
        text = json.dumps(format_project(data, path, token), indent=1, allow_nan=False) + "\n"
    except (TypeError, ValueError) as error:
        raise ProjectError(f"{path}: the project holds something that cannot be saved ({error})") from None
    sidecar = sidecar_path(path)
    try:
        if data.results:
            arrays = {name: np.asarray(value) for name, value in data.results.items()}
            arrays["_token"] = np.array(token)
            with atomic_output(sidecar) as temp:
                with open(temp, "wb") as stream:
                    np.savez(stream, **arrays)
        atomic_write_text(path, text)
        if not data.results and sidecar.exists():
            sidecar.unlink()
    except OSError as error:
        raise ProjectError(f"{path}: cannot write ({error.strerror or error})") from None
    return path


# ------------------------------------------------------------------------------ reading
def _fail(path, reason: str) -> ProjectError:
    return ProjectError(f"{path}: {reason}")


def _read_target(entry, path: Path) -> TargetReference | None:
    if entry is None:
        return None
    if not isinstance(entry, dict) or not isinstance(entry.get("path"), str) or not entry["path"]:
        raise _fail(path, "'target' must be an object with a 'path'")
    stored = entry["path"]
    candidates = [path.resolve().parent / stored]
    if isinstance(entry.get("absolute"), str) and entry["absolute"]:
        candidates.append(Path(entry["absolute"]))
    found = next((c for c in candidates if c.is_file()), candidates[0])
    size, sha = entry.get("size"), entry.get("sha256")
    if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 0):
        raise _fail(path, "target 'size' must be a non-negative integer")
    if sha is not None and not isinstance(sha, str):
        raise _fail(path, "target 'sha256' must be text")
    return TargetReference(path=found.resolve() if found.exists() else found, size=size, sha256=sha, stored=stored)


def _read_sidecar(path: Path, entry, warnings: list[str]) -> tuple[dict, dict]:
    if entry is None:
        return {}, {}
    if not isinstance(entry, dict) or not isinstance(entry.get("sidecar"), str):
        raise _fail(path, "'results' must be an object naming its sidecar file")
    info = entry.get("info") or {}
    if not isinstance(info, dict):
        raise _fail(path, "results 'info' must be an object")
    sidecar = path.parent / Path(entry["sidecar"]).name
    if not sidecar.is_file():
        warnings.append(f"the results file {sidecar.name} is missing: the fit must be run again")
        return {}, {}
    try:
        with np.load(sidecar, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        warnings.append(f"the results file {sidecar.name} is unreadable ({type(error).__name__}): "
                        "the fit must be run again")
        return {}, {}
    token = arrays.pop("_token", None)
    if token is None or str(token) != str(entry.get("token")):
        warnings.append(f"the results file {sidecar.name} belongs to another save: the fit must be run again")
        return {}, {}
    expected = entry.get("arrays")
    if isinstance(expected, list) and set(expected) - set(arrays):
        warnings.append(f"the results file {sidecar.name} lacks {', '.join(sorted(set(expected) - set(arrays)))}")
        return {}, {}
    return arrays, info


def parse_project(document, path) -> ProjectData:
    """ProjectData from a decoded project document (the sidecar is read beside ``path``)."""
    from faceapp.core.nonrigid import RegistrationOptions
    from faceapp.io.emotions import parse_emotions
    from faceapp.io.landmarks import parse_landmarks

    path = Path(path)
    if not isinstance(document, dict):
        raise _fail(path, "not a faceapp project (expected a JSON object)")
    if document.get("format") != PROJECT_FORMAT:
        raise _fail(path, f"not a faceapp project (format is {document.get('format')!r}, "
                          f"expected {PROJECT_FORMAT!r})")
    version = document.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise _fail(path, f"unknown project version {version!r}")
    if version > PROJECT_VERSION:
        raise _fail(path, f"the project was saved by a newer faceapp (schema version {version}; this one reads "
                          f"up to {PROJECT_VERSION}): update faceapp to open it")
    warnings: list[str] = []
    target = _read_target(document.get("target"), path)
    try:
        landmarks = parse_landmarks(document.get("landmarks"), f"{path} landmarks")
    except LandmarkError as error:
        raise _fail(path, str(error).split(": ", 1)[-1]) from None
    current = document.get("current_landmark")
    if current is not None and not isinstance(current, str):
        raise _fail(path, "'current_landmark' must be a name or null")
    registration = document.get("registration") or {}
    if not isinstance(registration, dict):
        raise _fail(path, "'registration' must be an object")
    if "options" in registration:
        options, option_warnings = options_from_json(registration["options"], f"{path} registration options")
        warnings += option_warnings
    else:
        options = RegistrationOptions()
    transfer = transfer_settings_from_json(document.get("transfer"), path, warnings)
    results, info = _read_sidecar(path, document.get("results"), warnings)
    clips_document = document.get("clips")
    try:
        clips = parse_emotions(clips_document, origin=f"{path} clips") if clips_document else {}
    except EmotionSetError as error:
        raise ProjectError(str(error)) from None
    selection = document.get("selection") or {}
    extras = document.get("extras") or {}
    if not isinstance(selection, dict) or not isinstance(extras, dict):
        raise _fail(path, "'selection' and 'extras' must be objects")
    return ProjectData(target=target, landmarks=landmarks, current_landmark=current, options=options,
                       results=results, results_info=info, clips=clips, selection=selection, extras=extras,
                       warnings=tuple(warnings), transfer=transfer)


def transfer_settings_from_json(data, path, warnings: list):
    """The project's TransferSettings (defaults when it has none); a bad or unknown entry is
    reported in ``warnings`` and left at its default (the landmarks and the fit still load)."""
    if data is None:
        return TransferSettings()
    if not isinstance(data, dict):
        raise _fail(path, "'transfer' must be an object")
    values = {}
    known = {f.name for f in fields(TransferSettings)}
    for key, value in data.items():
        if key not in known:
            warnings.append(f"{path}: unknown transfer setting {key!r} ignored")
            continue
        try:
            TransferSettings(**{key: value})
        except ValueError as error:
            warnings.append(f"{path}: transfer setting {key}: {error}; the default is used")
            continue
        values[key] = value
    return TransferSettings(**values)


def read_project(path) -> ProjectData:
    """Read a project file (and its results sidecar); ProjectError with the reason if unusable."""
    path = Path(path)
    document = read_json_document(path, "project file", _fail)
    return parse_project(document, path)


# ------------------------------------------------------------------------------ recovery files
RECOVERY_PREFIX = "autosave-"


def recovery_dir() -> Path:
    """Where autosaves go: ``FACEAPP_RECOVERY_DIR``, else ``$XDG_STATE_HOME/faceapp/recovery``
    (``~/.local/state/faceapp/recovery``)."""
    explicit = os.environ.get("FACEAPP_RECOVERY_DIR")
    if explicit:
        return Path(explicit)
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "faceapp" / "recovery"


def recovery_path(folder, pid: int | None = None) -> Path:
    """This process's autosave file in ``folder`` (one per running faceapp)."""
    return Path(folder) / f"{RECOVERY_PREFIX}{os.getpid() if pid is None else pid}{PROJECT_SUFFIX}"


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def orphaned_recovery_files(folder) -> list[Path]:
    """Autosave files in ``folder`` left by faceapp processes that are no longer running, newest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = []
    for path in folder.glob(f"{RECOVERY_PREFIX}*{PROJECT_SUFFIX}"):
        pid_text = path.name[len(RECOVERY_PREFIX):-len(PROJECT_SUFFIX)]
        if pid_text.isdigit() and not _process_alive(int(pid_text)):
            found.append(path)
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)


def remove_project_files(path) -> None:
    """Delete a project file and its sidecar (missing ones are fine)."""
    for file in (Path(path), sidecar_path(path)):
        try:
            file.unlink()
        except FileNotFoundError:
            pass
