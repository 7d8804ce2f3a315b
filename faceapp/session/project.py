"""The project document: one target, its landmarks, the fit, the clips being edited (no Qt).

A :class:`Project` holds what the user works on and saves:

- the target *reference* (:class:`faceapp.io.project.TargetReference`: path, size, hash); the
  mesh itself is loaded by the caller (the GUI through :mod:`faceapp.pipeline.target`);
- the landmarks, a :class:`faceapp.session.landmarking.LandmarkEditor` (its own undo history);
- the registration options (:class:`faceapp.core.nonrigid.RegistrationOptions`);
- the transfer settings (:class:`faceapp.core.transfer_settings.TransferSettings`: method, unfolding,
  cutting fused lips and lids open);
- the fit results (:class:`FitResults`, saved in the ``.npz`` sidecar);
- the emotion clips with their AU curves (editable, undoable: :meth:`Project.set_curve`);
- the view state worth restoring: selected shape/AU, current clip and frame, preview weights.

The transferred expressions (:attr:`Project.expression_names`, :attr:`Project.expression_deltas`)
are kept at run time only: they are recomputed from the saved fit in seconds and would take
tens of megabytes on disk.

Every change emits ``changed(aspect)`` with ``aspect`` one of :data:`ASPECTS`; edits bump a
revision counter, so :attr:`Project.dirty` (unsaved changes) and the autosave
(:meth:`Project.needs_autosave`) are comparisons of two integers. Files go through
:mod:`faceapp.io.project` (atomic writes, schema version).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from psygnal import Signal

from faceapp.core.curves import Clip, Curve
from faceapp.core.transfer_settings import TransferSettings
from faceapp.errors import LandmarkError, ProjectError, ProjectTargetError
from faceapp.session.history import History
from faceapp.session.landmarking import LandmarkEditor

ASPECTS = ("target", "landmarks", "options", "transfer", "results", "expressions", "clips", "selection", "path")
#: the arrays of FitResults that go into the sidecar
_RESULT_ARRAYS = ("conformed", "conformed_coarse", "template_errors", "covered", "target_errors", "target_covered")


@dataclass(frozen=True, eq=False)
class FitResults:
    """A finished fit of the template to the target (what the colour maps and the transfer read).

    conformed        : (n, 3) float  conformed dense template, target frame and units
    conformed_coarse : (c, 3) float  conformed coarse template
    template_errors  : (n,) float    distance of each conformed vertex to the target (target units)
    covered          : (n,) bool     the vertex's closest target point is not on the target's boundary
    target_errors    : (N,) float    distance of each target vertex to the conformed template, or None
    target_covered   : (N,) bool     the target vertex projects inside the conformed template, or None
    face_size        : float         the target's face size (landmark bounding-box diagonal)
    report           : the registration report (JSON-ready)
    """

    conformed: np.ndarray
    conformed_coarse: np.ndarray
    template_errors: np.ndarray
    covered: np.ndarray
    face_size: float
    target_errors: np.ndarray | None = None
    target_covered: np.ndarray | None = None
    report: dict = field(default_factory=dict)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(getattr(self, name)) for name in _RESULT_ARRAYS if getattr(self, name) is not None}

    @classmethod
    def from_arrays(cls, arrays: dict, info: dict) -> "FitResults":
        missing = [n for n in ("conformed", "conformed_coarse", "template_errors", "covered") if n not in arrays]
        if missing or "face_size" not in info:
            raise ProjectError(f"the saved fit lacks {', '.join(missing or ['face_size'])}")
        return cls(conformed=np.asarray(arrays["conformed"], np.float64),
                   conformed_coarse=np.asarray(arrays["conformed_coarse"], np.float64),
                   template_errors=np.asarray(arrays["template_errors"], np.float64),
                   covered=np.asarray(arrays["covered"], bool), face_size=float(info["face_size"]),
                   target_errors=None if "target_errors" not in arrays else np.asarray(arrays["target_errors"]),
                   target_covered=None if "target_covered" not in arrays else np.asarray(arrays["target_covered"], bool),
                   report=dict(info.get("report") or {}))


class Project:
    """The document of one job (see the module docstring).

    landmark_names : the template's landmark names (what the editor places)
    clips          : the starting clips ({name: Clip}, e.g. the shipped emotion presets)
    """

    changed = Signal(str)

    def __init__(self, landmark_names, clips=None, history_limit: int = 500):
        from faceapp.core.nonrigid import RegistrationOptions

        self.landmarks = LandmarkEditor(landmark_names, history_limit)
        self.path: Path | None = None
        self.target = None  # faceapp.io.project.TargetReference
        self.options = RegistrationOptions()
        self.transfer_settings = TransferSettings()
        self.results: FitResults | None = None
        self.clips: dict[str, Clip] = dict(clips or {})
        self.current_clip: str | None = next(iter(self.clips), None)
        self.selected: str | None = None
        self.frame = 0
        self.preview: dict[str, float] = {}
        self.expression_names: tuple[str, ...] = ()
        self.expression_deltas: np.ndarray | None = None
        self.warnings: tuple[str, ...] = ()
        self._clip_history: History[dict] = History(history_limit)
        self._revision = 0
        self._saved_revision = 0
        self._autosaved_revision = 0
        self.landmarks.changed.connect(self._on_landmarks_changed)

    # ------------------------------------------------------------------ state
    @property
    def revision(self) -> int:
        """Counts the edits (each undoable change or replaced result adds one)."""
        return self._revision

    @property
    def dirty(self) -> bool:
        """Unsaved changes since the last save or load."""
        return self._revision != self._saved_revision

    def needs_autosave(self) -> bool:
        """Changes since the last save or autosave."""
        return self.dirty and self._revision != self._autosaved_revision

    def _touch(self, aspect: str) -> None:
        self._revision += 1
        self.changed.emit(aspect)

    def _on_landmarks_changed(self) -> None:
        self._touch("landmarks")

    def mark_saved(self) -> None:
        self._saved_revision = self._autosaved_revision = self._revision
        self.landmarks.mark_saved()

    @property
    def name(self) -> str:
        """What to call the project in a title bar."""
        if self.path is not None:
            return self.path.stem
        return self.target.path.name if self.target is not None else "untitled"

    # ------------------------------------------------------------------ target
    def set_target(self, reference, keep_landmarks: bool = False) -> None:
        """Use the file of ``reference`` (TargetReference) as the target.

        A different file than before clears the landmarks (one undo step), the fit and the
        expressions, which belonged to the old one; ``keep_landmarks`` keeps the landmarks
        (the same face re-exported, say).
        """
        same = self.target is not None and Path(self.target.path) == Path(reference.path)
        self.target = reference
        if not same:
            if not keep_landmarks and self.landmarks.placed():
                self.landmarks.clear()
            self.set_results(None)
        # opening a file is not work to lose: only the edits that follow make the project dirty
        self.changed.emit("target")

    # ------------------------------------------------------------------ options and results
    def set_options(self, options) -> None:
        """Replace the registration options (a RegistrationOptions)."""
        if options == self.options:
            return
        self.options = options
        self._touch("options")

    def set_transfer_settings(self, settings) -> None:
        """Replace the transfer settings (a TransferSettings); the expressions made with the old
        ones are dropped (the caller transfers again)."""
        if settings == self.transfer_settings:
            return
        self.transfer_settings = settings
        self.set_expressions((), None)
        self._touch("transfer")

    def set_results(self, results: FitResults | None) -> None:
        """Store a finished fit (or None to drop it); the expressions of an older fit are dropped."""
        if results is None and self.results is None:
            return
        self.results = results
        self.set_expressions((), None)
        self._touch("results")

    def set_expressions(self, names, deltas) -> None:
        """The transferred shapes and AUs: names (k,) and target deltas (k, N, 3) float32 (run time only)."""
        names = tuple(names)
        if deltas is not None:
            deltas = np.asarray(deltas)
            if deltas.ndim != 3 or deltas.shape[0] != len(names) or deltas.shape[2] != 3:
                raise ValueError(f"deltas must have shape ({len(names)}, N, 3), got {deltas.shape}")
        if not names and self.expression_deltas is None:
            return
        self.expression_names, self.expression_deltas = names, deltas
        self.changed.emit("expressions")

    # ------------------------------------------------------------------ clips and curves
    def clips_snapshot(self) -> dict[str, Clip]:
        return dict(self.clips)

    def set_clips(self, clips, label: str = "replace clips") -> None:
        """Replace every clip (one undo step)."""
        self._clip_history.record(self.clips_snapshot(), label)
        self.clips = dict(clips)
        if self.current_clip not in self.clips:
            self.current_clip = next(iter(self.clips), None)
        self._touch("clips")

    def set_curve(self, clip_name: str, key: str, curve: Curve | None) -> None:
        """Replace (or with None remove) the curve of AU ``key`` in clip ``clip_name`` (one undo step)."""
        clip = self.clips.get(clip_name)
        if clip is None:
            raise KeyError(f"no clip named {clip_name!r}")
        curves = dict(clip.curves)
        if curve is None:
            curves.pop(key, None)
        else:
            curves[key] = curve
        if curves == dict(clip.curves):
            return
        self._clip_history.record(self.clips_snapshot(), f"edit {key} in {clip_name}")
        self.clips[clip_name] = replace(clip, curves=curves)
        self._touch("clips")

    @property
    def can_undo_clips(self) -> bool:
        return self._clip_history.can_undo

    @property
    def can_redo_clips(self) -> bool:
        return self._clip_history.can_redo

    def undo_clips(self) -> None:
        if self._clip_history.can_undo:
            self.clips = self._clip_history.undo(self.clips_snapshot())
            self._touch("clips")

    def redo_clips(self) -> None:
        if self._clip_history.can_redo:
            self.clips = self._clip_history.redo(self.clips_snapshot())
            self._touch("clips")

    # ------------------------------------------------------------------ selection (view state)
    def select(self, key: str | None) -> None:
        """The shape or AU whose deviation the colour maps show (None: none)."""
        if key != self.selected:
            self.selected = key
            self.changed.emit("selection")

    def set_current_clip(self, name: str | None) -> None:
        if name is not None and name not in self.clips:
            raise KeyError(f"no clip named {name!r}")
        if name != self.current_clip:
            self.current_clip = name
            self.changed.emit("selection")

    def set_preview(self, key: str, weight: float) -> None:
        """The live preview weight of one shape or AU (0 removes it)."""
        weight = float(weight)
        if weight == 0.0:
            if self.preview.pop(key, None) is None:
                return
        elif self.preview.get(key) == weight:
            return
        else:
            self.preview[key] = weight
        self.changed.emit("selection")

    def clear_preview(self) -> None:
        if self.preview:
            self.preview.clear()
            self.changed.emit("selection")

    # ------------------------------------------------------------------ files
    def landmark_set(self):
        """The placed landmarks as a :class:`faceapp.core.landmarks.LandmarkSet` (what landmark
        files and the registration take); proposed ones keep their confidence, source "detector"."""
        from faceapp.core.landmark_fit import SOURCE_DETECTOR
        from faceapp.core.landmarks import SOURCE_USER, LandmarkSet

        editor = self.landmarks
        placed = editor.placed()
        confidence = [editor.confidence(n) for n in placed]
        has_confidence = any(c is not None for c in confidence)
        return LandmarkSet(names=tuple(placed), positions=np.array([editor.position(n) for n in placed]).reshape(-1, 3),
                           confidence=[1.0 if c is None else c for c in confidence] if has_confidence else None,
                           sources=tuple(SOURCE_USER if c is None else SOURCE_DETECTOR for c in confidence)
                           if has_confidence else None)

    def to_data(self, extras: dict | None = None):
        """The project as :class:`faceapp.io.project.ProjectData` (what the file holds)."""
        from faceapp.io.project import ProjectData

        editor = self.landmarks
        landmarks = self.landmark_set()
        info = {}
        if self.results is not None:
            info = {"face_size": self.results.face_size, "report": self.results.report}
        selection = {"shape": self.selected, "clip": self.current_clip, "frame": int(self.frame),
                     "preview": dict(self.preview)}
        return ProjectData(target=self.target, landmarks=landmarks, current_landmark=editor.current,
                           options=self.options, transfer=self.transfer_settings,
                           results={} if self.results is None else self.results.arrays(),
                           results_info=info, clips=self.clips_snapshot(), selection=selection,
                           extras=dict(extras or {}))

    def save(self, path=None) -> Path:
        """Save to ``path`` (default: where it was saved or loaded from); the project becomes clean."""
        from faceapp.io.project import PROJECT_SUFFIX, write_project

        if path is None:
            if self.path is None:
                raise ProjectError("the project has no file yet: choose where to save it")
            path = self.path
        path = Path(path)
        if path.suffix != PROJECT_SUFFIX:
            path = path.with_name(path.name + PROJECT_SUFFIX)
        write_project(path, self.to_data())
        self.mark_saved()
        if self.path != path:
            self.path = path
            self.changed.emit("path")
        return path

    def write_recovery(self, folder) -> Path:
        """Autosave to this process's recovery file in ``folder`` (the project stays dirty)."""
        from faceapp.io.project import recovery_path, write_project

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        extras = {"recovery_of": None if self.path is None else str(self.path),
                  "autosaved": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        path = write_project(recovery_path(folder), self.to_data(extras))
        self._autosaved_revision = self._revision
        return path

    def apply_data(self, data) -> None:
        """Replace the whole document by ``data`` (ProjectData); LandmarkError-free or ProjectError."""
        unknown = [n for n in data.landmarks.names if n not in self.landmarks.names]
        if unknown:
            raise ProjectError(f"the project has landmarks this template does not know: {', '.join(unknown)}")
        try:
            self.landmarks.set_all(data.landmarks.as_dict(), data.landmarks.proposed_confidence(), record=False)
            if data.current_landmark in self.landmarks.names:
                self.landmarks.select(data.current_landmark)
        except LandmarkError as error:
            raise ProjectError(str(error)) from None
        self.landmarks.clear_history()
        self.target = data.target
        self.options = data.options
        self.transfer_settings = data.transfer if data.transfer is not None else TransferSettings()
        self.results = FitResults.from_arrays(data.results, data.results_info) if data.results else None
        self.expression_names, self.expression_deltas = (), None
        if data.clips:
            self.clips = dict(data.clips)
        self._clip_history.clear()
        selection = data.selection
        self.current_clip = selection.get("clip") if selection.get("clip") in self.clips else next(iter(self.clips), None)
        self.selected = selection.get("shape") if isinstance(selection.get("shape"), str) else None
        self.frame = int(selection.get("frame") or 0)
        preview = selection.get("preview") or {}
        self.preview = {str(k): float(v) for k, v in preview.items()
                        if isinstance(v, (int, float)) and not isinstance(v, bool)}
        self.warnings = tuple(data.warnings)
        for aspect in ASPECTS:
            self.changed.emit(aspect)

    def adopt(self, data, path) -> None:
        """Become the project read from ``path`` (ProjectData): clean, unless it is an autosave,
        which stands for unsaved work on its original project (or an untitled one)."""
        self.apply_data(data)
        if data.extras.get("recovery_of") is not None or "autosaved" in data.extras:
            original = data.extras.get("recovery_of")
            self.path = Path(original) if original else None
            self._revision = self._saved_revision + 1
            self._autosaved_revision = self._revision
        else:
            self.path = Path(path)
            self.mark_saved()
        self.changed.emit("path")


def read_project_data(path, target_path=None):
    """Read and check a project file (:class:`faceapp.io.project.ProjectData`, warnings included).

    target_path : where the target is now, when the user located a moved target
    Raises ProjectError (corrupt, newer schema...) and ProjectTargetError when the target file
    is not found; a changed target file keeps the landmarks, drops the fit and warns.
    """
    from faceapp.io.project import read_project, target_reference

    path = Path(path)
    data = read_project(path)
    warnings = list(data.warnings)
    if target_path is not None:
        reference = target_reference(target_path)
        if data.target is not None and data.target.sha256 not in (None, reference.sha256):
            warnings.append(f"{reference.path.name} is not the file the project was saved with: "
                            "check the landmarks; the fit was dropped")
            data = replace(data, results={}, results_info={})
        data = replace(data, target=reference)
    elif data.target is not None:
        if not data.target.exists:
            raise ProjectTargetError(f"{path}: the target {Path(data.target.stored).name} is missing "
                                     f"(looked for {data.target.stored} beside the project and at {data.target.path})")
        if data.target.changed():
            warnings.append(f"the target {data.target.path.name} changed since the project was saved: "
                            "check the landmarks; the fit was dropped")
            data = replace(data, results={}, results_info={})
    return replace(data, warnings=tuple(warnings))


def load_project(path, landmark_names, clips=None, target_path=None) -> Project:
    """Open a project file as a new :class:`Project` (see :func:`read_project_data` for the errors).

    landmark_names : the template's landmark names
    clips          : clips to start from when the file has none (the presets)
    """
    project = Project(landmark_names, clips)
    project.adopt(read_project_data(path, target_path), path)
    return project


def recovery_candidates(folder) -> list[tuple[Path, dict]]:
    """Autosaves in ``folder`` left by faceapp processes that ended without saving, newest first:
    (file, {"recovery_of": project path or None, "autosaved": ISO time, "target": file name})."""
    import json

    from faceapp.io.project import orphaned_recovery_files

    found = []
    for file in orphaned_recovery_files(folder):
        try:
            document = json.loads(file.read_text(encoding="utf-8"))
            extras = document.get("extras") or {}
            target = (document.get("target") or {}).get("path")
        except (OSError, ValueError, AttributeError):
            continue
        found.append((file, {"recovery_of": extras.get("recovery_of"), "autosaved": extras.get("autosaved"),
                             "target": None if not target else Path(target).name}))
    return found


def discard_recovery(folder) -> None:
    """Remove this process's autosave (after a save, or a clean exit)."""
    from faceapp.io.project import recovery_path, remove_project_files

    remove_project_files(recovery_path(folder))
