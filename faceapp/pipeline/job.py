"""The whole job, headless: load, landmarks, register, transfer, export.

What ``faceapp run``, ``faceapp demo`` and the GUI's export all drive::

    settings = JobSettings(target="face.obj", landmarks="face.json", out_dir="out",
                           exports=("shapes", "glb"), emotions=("happiness", "anger"))
    result = run_job(settings, progress=print, cancel=stop_event.is_set)

Stages (:data:`STAGES`), each timed in ``report["stages"]``:

``load``       the template, the target file and the emotion clips (so a bad clip name fails
               before any fitting);
``landmarks``  a landmark file, ``"auto"`` (the automatic proposal, written to ``landmarks.json``)
               or a given :class:`faceapp.core.landmarks.LandmarkSet`;
``register``   the template fitted to the target (``registration/``: conformed template,
               errors and the registration's own report), cancellable between iterations;
``transfer``   optionally cut fused lips/lids open, then every source shape and AU transferred
               and mapped onto the target, with the quality checks;
``export``     ``shapes/<name>.ply`` and the emotion clips as glb, frames, video and curves.

Everything is built in a hidden staging folder inside ``out_dir`` and moved in only when every
stage succeeded, with ``report.json`` (:data:`REPORT_FORMAT`, one schema for the CLI, the demo
and the GUI) written last: a failure or a cancellation (:class:`faceapp.errors.Cancelled`,
checked between stages and inside the long ones) leaves ``out_dir`` exactly as it was.

A caller that already holds some results (the GUI: its loaded target, placed landmarks, fit
and transfer) passes them to :func:`run_job`; those stages are then reported as ``"given"``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import faceapp
from faceapp.core.steps import drain
from faceapp.errors import Cancelled, JobSettingsError

STAGES = ("load", "landmarks", "register", "transfer", "export")
EXPORTS = ("shapes", "glb", "frames", "video", "curves")
ANIMATION_EXPORTS = ("glb", "frames", "video", "curves")
MODES = ("indirect", "direct")
REPORT_NAME = "report.json"
REPORT_FORMAT = "faceapp-job-report"
REPORT_VERSION = 1
LANDMARKS_NAME = "landmarks.json"
REGISTRATION_FOLDER = "registration"
SHAPES_FOLDER = "shapes"
#: share of the overall progress of each stage (the registration dominates)
STAGE_WEIGHTS = {"load": 0.05, "landmarks": 0.05, "register": 0.5, "transfer": 0.15, "export": 0.25}


@dataclass(frozen=True)
class JobSettings:
    """What one job does (frozen; validated on creation: :class:`JobSettingsError`).

    target           : the target file (mesh or point cloud); None when :func:`run_job` is
                       given the loaded target
    out_dir          : the folder the outputs go to (created when missing)
    landmarks        : a landmark file, ``"auto"`` (automatic proposal), or a LandmarkSet
    method           : transfer method (:data:`faceapp.core.transfer.METHODS`; None: the default)
    cut_openings     : cut fused lips and lids open first (scans)
    unfold           : open the folds the transfer and the mapping add (docs/adr/0010); False keeps
                       the plain transfer (linear in the source shapes)
    expression_scale : ``"face"`` (default: expressions scale with the face; the only correct
                       choice when the target's units are unknown) or ``"absolute"`` (the source's
                       physical expression size, converted to ``units``)
    units            : the target's length unit: "mm", "cm", "m", "in" or the length of one unit
                       in metres (needed by "absolute", recorded otherwise)
    emotions         : clip names to export, or "all"
    emotions_file    : an emotion set file (default: the shipped presets)
    clips            : explicit clips {name: Clip} (the GUI's edited ones); overrides the two above
    exports          : subset of :data:`EXPORTS`
    fps, frames      : override every clip's frame rate / frame count
    mode             : "indirect" (blend transferred AUs) or "direct" (transfer every frame)
    registration_options : faceapp.core.nonrigid.RegistrationOptions, or None (defaults)
    name             : the glb's file stem and scene name
    video_size       : (width, height) of the videos in pixels
    """

    target: object = None
    out_dir: object = "faceapp-out"
    landmarks: object = "auto"
    method: str | None = None
    cut_openings: bool = False
    unfold: bool = True
    expression_scale: str = "face"
    units: object = None
    emotions: object = "all"
    emotions_file: object = None
    clips: Mapping | None = None
    exports: tuple[str, ...] = ("shapes",)
    fps: float | None = None
    frames: int | None = None
    mode: str = "indirect"
    registration_options: object = None
    name: str = "face"
    video_size: tuple[int, int] = (720, 720)

    def __post_init__(self):
        from faceapp.core.transfer_settings import DEFAULT_METHOD, METHODS
        from faceapp.pipeline.transfer import EXPRESSION_SCALES, unit_length

        exports = self.exports.split(",") if isinstance(self.exports, str) else list(self.exports)
        exports = list(dict.fromkeys(str(e).strip().lower() for e in exports if str(e).strip()))
        unknown = [e for e in exports if e not in EXPORTS]
        if unknown or not exports:
            raise JobSettingsError(f"exports must be among {', '.join(EXPORTS)}, got {', '.join(unknown) or 'none'}")
        object.__setattr__(self, "exports", tuple(exports))
        method = self.method or DEFAULT_METHOD
        if method not in METHODS:
            raise JobSettingsError(f"unknown transfer method {method!r}: choose one of {', '.join(METHODS)}")
        object.__setattr__(self, "method", method)
        if self.mode not in MODES:
            raise JobSettingsError(f"animation mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.expression_scale not in EXPRESSION_SCALES:
            raise JobSettingsError(f"expression scale must be one of {', '.join(EXPRESSION_SCALES)}, "
                                   f"got {self.expression_scale!r}")
        if self.units is not None:
            unit_length(self.units)
        elif self.expression_scale == "absolute":
            raise JobSettingsError("the absolute expression scale needs the target's units "
                                   "(mm, cm, m, in or the length of one unit in metres)")
        if self.fps is not None and not (float(self.fps) > 0 and float(self.fps) < float("inf")):
            raise JobSettingsError(f"fps must be a positive number, got {self.fps}")
        if self.frames is not None and (int(self.frames) != self.frames or int(self.frames) < 1):
            raise JobSettingsError(f"frames must be a whole number of at least 1, got {self.frames}")
        emotions = self.emotions
        if emotions is None or (isinstance(emotions, str) and emotions.strip().lower() in ("", "all")):
            emotions = "all"
        elif isinstance(emotions, str):
            emotions = tuple(n.strip() for n in emotions.split(",") if n.strip())
        else:
            emotions = tuple(str(n) for n in emotions)
        object.__setattr__(self, "emotions", emotions)
        if isinstance(self.landmarks, (str, os.PathLike)) and str(self.landmarks).strip() == "":
            raise JobSettingsError("landmarks: give a landmark file or 'auto'")
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if self.target is not None:
            object.__setattr__(self, "target", Path(self.target))

    @property
    def animated(self) -> tuple[str, ...]:
        """The exports that need the emotion clips."""
        return tuple(e for e in self.exports if e in ANIMATION_EXPORTS)

    def to_json(self) -> dict:
        """The settings as report.json records them."""
        from faceapp.core.landmarks import LandmarkSet

        landmarks = "given" if isinstance(self.landmarks, LandmarkSet) else str(self.landmarks)
        return {"target": None if self.target is None else str(self.target), "landmarks": landmarks,
                "method": self.method, "cut_openings": self.cut_openings, "unfold": self.unfold,
                "expression_scale": self.expression_scale, "units": self.units,
                "emotions": self.emotions if self.emotions == "all" else list(self.emotions),
                "emotions_file": None if self.emotions_file is None else str(self.emotions_file),
                "clips": None if self.clips is None else list(self.clips),
                "exports": list(self.exports), "fps": self.fps, "frames": self.frames, "mode": self.mode,
                "name": self.name}


@dataclass(frozen=True)
class JobProgress:
    """One progress event: ``fraction`` of the whole job in [0, 1], the running stage, a message;
    ``step`` is the registration iteration (a RegistrationStep) during ``register``."""

    stage: str
    fraction: float
    message: str
    step: object = None


@dataclass(eq=False)
class JobResult:
    """A finished job.

    report       : what report.json holds
    target       : the animated target (the cut mesh when openings were cut)
    landmarks    : the LandmarkSet used
    registration : the TargetRegistration (None when none was run or given)
    transfer     : the TargetTransfer
    clips        : {name: Clip} exported (with the fps/frames overrides applied)
    files        : {export: [paths inside out_dir]}
    """

    settings: JobSettings
    out_dir: Path
    report: dict
    target: object = None
    landmarks: object = None
    registration: object = None
    transfer: object = None
    clips: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)

    @property
    def report_path(self) -> Path:
        return self.out_dir / REPORT_NAME


JobProgressCallback = Callable[[JobProgress], None]


class _Job:
    """The state of one run: settings, staging folder, report, results, progress and cancel."""

    def __init__(self, settings: JobSettings, staging: Path, progress, cancel):
        self.settings = settings
        self.staging = staging
        self.progress_callback = progress
        self.cancel = cancel
        self.report: dict = {}
        self.timings: dict = {}
        self.stage = STAGES[0]
        self.done = 0.0

    def check(self) -> None:
        if self.cancel is not None and self.cancel():
            raise Cancelled(f"cancelled during {self.stage}")

    def progress(self, within: float, message: str, step=None) -> None:
        if self.progress_callback is None:
            return
        fraction = self.done + STAGE_WEIGHTS[self.stage] * min(max(within, 0.0), 1.0)
        self.progress_callback(JobProgress(self.stage, min(fraction, 1.0), message, step))

    def relative(self, path: Path) -> str:
        return Path(path).relative_to(self.staging).as_posix()


def run_job(settings: JobSettings, progress: JobProgressCallback | None = None, cancel: Callable[[], bool] | None = None,
            *, template=None, target=None, landmarks=None, registration=None, transfer=None,
            report_extras: Mapping | None = None) -> JobResult:
    """Run the job of ``settings`` into ``settings.out_dir``; see the module docstring.

    progress : called with a :class:`JobProgress` as the job advances
    cancel   : ``cancel() -> bool`` polled between stages and inside the long ones; when it
               says so, :class:`faceapp.errors.Cancelled` is raised and ``out_dir`` is untouched
    template : faceapp.io.template.Template (default: the shipped one)
    target   : the loaded target (Mesh, LoadedMesh or pipeline Target) instead of reading
               ``settings.target``
    landmarks, registration, transfer : results the caller already has (a LandmarkSet, a
               TargetRegistration of this target, a TargetTransfer of ``target``; with cut
               openings ``target`` must then be the cut mesh); their stages are not run again
    report_extras : sections added to report.json (the demo's attribution)
    Raises a :class:`faceapp.errors.FaceappError` for bad input; nothing is written then.
    """
    if not isinstance(settings, JobSettings):
        raise TypeError("settings must be a JobSettings")
    if target is None and settings.target is None:
        raise JobSettingsError("no target: give a target file")
    started = time.perf_counter()
    out_dir = settings.out_dir
    result = JobResult(settings=settings, out_dir=out_dir, report={})
    with _staging(out_dir) as staging:
        job = _Job(settings, staging, progress, cancel)
        job.report.update({"format": REPORT_FORMAT, "version": REPORT_VERSION, "faceapp": faceapp.__version__,
                           "settings": settings.to_json(), "stages": [], "outputs": {}})
        given = {"load": target is not None, "landmarks": landmarks is not None,
                 "register": registration is not None, "transfer": transfer is not None}
        state = {"template": template, "target": target, "landmarks": landmarks, "registration": registration,
                 "transfer": transfer}
        for stage in STAGES:
            job.check()
            job.stage = stage
            job.progress(0.0, f"{stage}: starting")
            t0 = time.perf_counter()
            status = _STAGE_FUNCTIONS[stage](job, state, given.get(stage, False))
            seconds = time.perf_counter() - t0
            job.report["stages"].append({"name": stage, "seconds": round(seconds, 4), "status": status})
            job.done += STAGE_WEIGHTS[stage]
            job.progress(0.0, f"{stage}: {status}")
        job.check()
        timings = dict(job.timings)
        timings["total"] = time.perf_counter() - started
        job.report["timings_s"] = timings
        if report_extras:
            job.report.update(dict(report_extras))
        from faceapp.io.atomic import atomic_write_text

        atomic_write_text(staging / REPORT_NAME, json.dumps(job.report, indent=2, default=_json_default) + "\n")
        job.report["outputs"]["report"] = REPORT_NAME
    result.report = job.report
    result.target = state["animated"]
    result.landmarks = state["landmarks"]
    result.registration = state["registration"]
    result.transfer = state["transfer"]
    result.clips = state.get("clips_timed", {})
    result.files = {name: [out_dir / p for p in ([paths] if isinstance(paths, str) else paths)]
                    for name, paths in job.report["outputs"].items()}
    return result


def _json_default(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


@contextlib.contextmanager
def _staging(out_dir: Path):
    """:func:`faceapp.io.export_support.staging_folder`, removing ``out_dir`` again on failure
    when this job created it (so a failed or cancelled job leaves no trace)."""
    from faceapp.io.export_support import staging_folder

    created = not out_dir.exists()
    try:
        with staging_folder(out_dir) as staging:
            yield staging
    except BaseException:
        if created and out_dir.is_dir() and not any(out_dir.iterdir()):
            shutil.rmtree(out_dir, ignore_errors=True)
        raise


# ---------------------------------------------------------------------------------------------
# the stages: each returns its status ("done", "given" or "skipped")


def _load_stage(job: _Job, state: dict, given: bool) -> str:
    from faceapp.pipeline.target import Target

    if state["template"] is None:
        from faceapp.io.template import load_template

        state["template"] = load_template()
    template = state["template"]
    t0 = time.perf_counter()
    if given:
        loaded = state["target"]
        target = loaded if isinstance(loaded, Target) else _as_target(loaded, job.settings.target)
    else:
        from faceapp.pipeline.target import load_target

        job.progress(0.1, f"reading {job.settings.target.name}")
        target = load_target(job.settings.target)
    state["target"] = target
    state["animated"] = target.mesh
    job.timings["load"] = time.perf_counter() - t0
    job.report["target"] = _target_summary(target)
    job.report["template"] = {"coarse_vertices": template.coarse.n_vertices,
                              "dense_vertices": template.dense.n_vertices,
                              "landmarks": len(template.landmark_names), "aus": len(template.aus),
                              "shapes": len(template.dense.shape_names), "units": template.units}
    if job.settings.animated:
        state["clips"] = _clips(job.settings, template)
    return "given" if given else "done"


def _as_target(loaded, path):
    """A pipeline Target of a Mesh or LoadedMesh."""
    from faceapp.core.mesh import Mesh
    from faceapp.pipeline.target import Target

    if isinstance(loaded, Mesh):
        return Target(path=Path(path) if path is not None else Path("target"), mesh=loaded)
    return Target(path=Path(getattr(loaded, "path", None) or path or "target"), mesh=loaded.mesh,
                  format=getattr(loaded, "format", None), warnings=tuple(getattr(loaded, "warnings", ()) or ()))


def _target_summary(target) -> dict:
    from faceapp.pipeline.target import target_summary

    summary = target_summary(target)
    summary["path"] = str(target.path)
    return summary


def _clips(settings: JobSettings, template) -> dict:
    """{name: Clip} of the settings, in export order (EmotionSetError for unknown names/keys)."""
    from faceapp.io.emotions import load_emotions, select_clips

    if settings.clips is not None:
        clips = dict(settings.clips)
    else:
        known = set(template.dense.shape_names) | {entry.key for entry in template.aus}
        clips = load_emotions(settings.emotions_file, known_keys=known)
    return select_clips(clips, None if settings.emotions == "all" else list(settings.emotions))


def _landmarks_stage(job: _Job, state: dict, given: bool) -> str:
    from faceapp.core.landmarks import LandmarkSet

    template = state["template"]
    spec = job.settings.landmarks
    if given or isinstance(spec, LandmarkSet):
        landmarks = state["landmarks"] if given else spec
        state["landmarks"] = landmarks
        job.report["landmarks"] = {"source": "given", "path": None, "count": len(landmarks)}
        return "given"
    from faceapp.pipeline.propose import proposal_surface

    surface = state["surface"] = proposal_surface(state["target"], spec)   # serves the registration too
    landmarks, info = resolve_job_landmarks(state["target"], spec, template, surface=surface)
    state["landmarks"] = landmarks
    job.report["landmarks"] = info
    if info["source"] == "auto":
        from faceapp.io.landmarks import write_landmarks

        write_landmarks(job.staging / LANDMARKS_NAME, landmarks)
        job.report["outputs"]["landmarks"] = LANDMARKS_NAME
    return "done"


def auto_landmarks_available() -> bool:
    """True when ``faceapp.pipeline.propose.resolve_landmarks`` (the automatic proposal) exists."""
    from faceapp.pipeline import propose

    return callable(getattr(propose, "resolve_landmarks", None))


def resolve_job_landmarks(target, spec, template, surface=None):
    """(LandmarkSet, report section) of a landmark spec: a file, or "auto".

    ``"auto"`` goes through :func:`faceapp.pipeline.propose.resolve_landmarks` (the automatic
    proposal); were that missing, "auto" is refused with a LandmarkError saying so. The report
    section gets the proposal's per-landmark provenance (``landmark_report``) when available.
    surface : the target's SurfaceIndex for the proposal (built by it when None)
    """
    from faceapp.errors import LandmarkError
    from faceapp.io.landmarks import read_landmarks
    from faceapp.pipeline.propose import is_auto

    start = time.perf_counter()
    if is_auto(spec):
        if not auto_landmarks_available():
            raise LandmarkError("automatic landmarks ('auto') are not available in this version: "
                                "give the target's landmark file (faceapp landmarks TARGET proposes one)")
        from faceapp.pipeline.propose import resolve_landmarks

        landmarks = resolve_landmarks(target, "auto", template=template, surface=surface)
        info = {"source": "auto", "path": LANDMARKS_NAME, "count": len(landmarks)}
    else:
        landmarks = read_landmarks(spec, known_names=template.landmark_names)
        info = {"source": "file", "path": str(spec), "count": len(landmarks)}
    info["seconds"] = time.perf_counter() - start
    try:
        from faceapp.pipeline.propose import landmark_report
    except ImportError:  # pragma: no cover - the proposal module always exists here
        landmark_report = None
    if landmark_report is not None:
        info["provenance"] = landmark_report(landmarks)
    return landmarks, info


def _register_stage(job: _Job, state: dict, given: bool) -> str:
    from faceapp.pipeline.register import register_target, write_registration

    template = state["template"]
    if given:
        registration = state["registration"]
    else:
        options = job.settings.registration_options
        expected = 1 + sum(step["max_iterations"] for step in _schedule(options))
        generator = register_target(state["target"], state["landmarks"], options, template,
                                    load_seconds=job.timings.get("load", 0.0),
                                    landmarks_path=job.report["landmarks"].get("path"),
                                    surface=state.pop("surface", None))     # released after the fit
        count = 0

        def on_step(step):
            nonlocal count
            job.check()
            count += 1
            job.progress(min(0.95, count / expected), f"{step.stage} {step.level} iteration {step.iteration}",
                         step)

        registration = drain(generator, on_step)
        state["registration"] = registration
    job.check()
    write_registration(job.staging / REGISTRATION_FOLDER, registration, template)
    job.report["registration"] = registration.report["registration"]
    job.report["outputs"]["registration"] = f"{REGISTRATION_FOLDER}/"
    for key, value in registration.report.get("timings_s", {}).items():
        if key not in ("load", "total"):
            job.timings[key] = float(value)
    return "given" if given else "done"


def _schedule(options):
    from dataclasses import asdict

    from faceapp.core.nonrigid import RegistrationOptions

    data = asdict(options or RegistrationOptions())
    return list(data["coarse_schedule"]) + list(data["dense_schedule"] if data.get("dense", True) else [])


def _transfer_stage(job: _Job, state: dict, given: bool) -> str:
    from faceapp.pipeline.transfer import transfer_to_opened_target

    template = state["template"]
    settings = job.settings
    target = state["target"].mesh
    if given:
        transfer = state["transfer"]
        cut = None
    else:
        registration = state["registration"]
        if registration is None:
            raise JobSettingsError("the transfer needs a registration")
        result = registration.result
        cutting = "cutting fused lips and lids open, then " if settings.cut_openings else ""
        job.progress(0.05, f"{cutting}transferring every shape and AU ({settings.method})")
        transfer, opened = transfer_to_opened_target(
            target, result.dense, template, face_size=result.face_size, cut_openings=settings.cut_openings,
            method=settings.method, unfold=settings.unfold, expression_scale=settings.expression_scale,
            units=settings.units, cancel=job.cancel, rest=result.rest_expression)
        target = opened.mesh
        cut = opened.info if settings.cut_openings else None
    if transfer.target_deltas.shape[1] != target.n_vertices:
        raise JobSettingsError(f"the given transfer is for {transfer.target_deltas.shape[1]} target vertices, "
                               f"the target has {target.n_vertices}")
    state["transfer"] = transfer
    state["animated"] = target
    job.report["transfer"] = transfer.report()
    if cut is not None:
        job.report["transfer"]["cut_openings"] = cut
    job.report["quality"] = transfer.quality
    for key in ("transfer", "unfold", "mapping", "quality"):
        if key in transfer.timings_s:
            job.timings[key] = float(transfer.timings_s[key])
    return "given" if given else "done"


def _export_stage(job: _Job, state: dict, given: bool) -> str:
    from faceapp.pipeline.transfer import write_shapes

    settings = job.settings
    target = state["animated"]
    transfer = state["transfer"]
    t0 = time.perf_counter()
    details: dict = {"formats": list(settings.exports)}
    outputs = job.report["outputs"]
    animated = settings.animated
    share = 0.2 if animated else 1.0
    if "shapes" in settings.exports:
        def shapes_progress(done, total, message):
            job.progress(share * done / max(total, 1), message)

        job.check()
        written = write_shapes(job.staging, target, transfer, progress=shapes_progress, cancel=job.cancel)
        outputs["shapes"] = f"{SHAPES_FOLDER}/"
        details["shapes"] = {"files": len(written), "format": "ply"}
    if animated:
        clips = state["clips"]
        timed = {name: clip.with_timing(settings.fps, settings.frames) if (settings.fps or settings.frames)
                 else clip for name, clip in clips.items()}
        state["clips_timed"] = timed
        files, seconds, extra = _export_animation(job, state, timed, share)
        outputs.update(files)
        details.update({"clips": {name: {"frames": clip.frames, "fps": clip.fps} for name, clip in timed.items()},
                        "mode": settings.mode, "seconds": seconds, **extra})
    job.timings["export"] = time.perf_counter() - t0
    job.report["export"] = details
    return "done"


def _export_animation(job: _Job, state: dict, clips: dict, done_share: float):
    """Animate ``clips`` on the target into the staging folder: (outputs, seconds, details)."""
    import numpy as np

    from faceapp.pipeline.export import export_animation
    from faceapp.pipeline.transfer import LEVEL, source_deviations

    settings = job.settings
    transfer = state["transfer"]
    source_deltas = frame_transfer = None
    if settings.mode == "direct":
        _, _, source = source_deviations(state["template"], LEVEL)
        source_deltas = np.asarray(source, dtype=np.float32)
        frame_transfer = transfer.frame_transfer(state["template"], state["animated"])

    def progress(fraction, message):
        job.progress(done_share + (1.0 - done_share) * fraction, message)

    result = export_animation(state["animated"], transfer.names, transfer.target_deltas, clips, job.staging,
                              formats=settings.animated, mode=settings.mode, source_deltas=source_deltas,
                              frame_transfer=frame_transfer, progress=progress, cancel=job.cancel,
                              video_size=settings.video_size, name=settings.name)
    files = {fmt: [job.relative(p) for p in paths] for fmt, paths in result.files.items()}
    return files, {k: float(v) for k, v in result.seconds.items()}, dict(result.details)


_STAGE_FUNCTIONS = {"load": _load_stage, "landmarks": _landmarks_stage, "register": _register_stage,
                    "transfer": _transfer_stage, "export": _export_stage}
