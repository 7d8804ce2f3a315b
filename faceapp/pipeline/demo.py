"""The headless demo: the whole job (:mod:`faceapp.pipeline.job`) on the bundled demo target.

The target is Demosthenes (CC BY 4.0, see ``resources/demo/README.md``) with its hand-checked
landmark file; its lips and lids are one fused scan surface, so they are cut open first. Every
export is written (shapes, glb, frames, video, curves of the six shipped emotion clips) with
``report.json`` (the job's report plus a ``demo`` section with the attribution).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import faceapp

REPORT_NAME = "report.json"
DEMO_EXPORTS = ("shapes", "glb", "frames", "video", "curves")
ATTRIBUTION = ('"Demosthenes" (Louvre Demosthenes photoscan) by ryanfb, CC BY 4.0 '
               "(https://creativecommons.org/licenses/by/4.0/); everything derived from it carries the same "
               "attribution")


def demo_target_path() -> Path:
    """The bundled demo target (Demosthenes, CC BY 4.0; see resources/demo/README.md)."""
    return faceapp.resources_dir() / "demo" / "demosthenes.obj"


def demo_landmarks_path() -> Path:
    """The demo target's 44 hand-checked landmarks."""
    return faceapp.resources_dir() / "demo" / "demosthenes_landmarks.json"


def demo_settings(out_dir, target_path=None, landmarks=None, **overrides):
    """The :class:`faceapp.pipeline.job.JobSettings` of the demo (``overrides`` replace fields).

    target_path : another target (default: the bundled one); its landmarks must then be given
                  (a file or "auto")
    """
    from faceapp.pipeline.job import JobSettings

    target = Path(target_path) if target_path is not None else demo_target_path()
    if landmarks is None:
        landmarks = demo_landmarks_path() if target_path is None else "auto"
    values = dict(target=target, out_dir=Path(out_dir), landmarks=landmarks, cut_openings=True,
                  exports=DEMO_EXPORTS, name="demosthenes" if target_path is None else "face")
    values.update(overrides)
    return JobSettings(**values)


def run_demo(out_dir, target_path=None, progress: Callable[[str], None] | None = None, cancel=None, **overrides):
    """Run the demo job into ``out_dir``; returns the :class:`faceapp.pipeline.job.JobResult`.

    ``result.report_path`` is the written ``report.json``. ``progress`` gets one line per stage.
    A stage's :class:`faceapp.errors.FaceappError` propagates and nothing is written.
    """
    from faceapp.pipeline.job import run_job

    settings = demo_settings(out_dir, target_path, **overrides)
    seen = set()

    def relay(event):
        if progress is not None and event.stage not in seen:
            seen.add(event.stage)
            progress(f"demo: {event.stage}")

    extras = {"demo": {"target": settings.target.name, "attribution": ATTRIBUTION}} if target_path is None else None
    return run_job(settings, progress=relay, cancel=cancel, report_extras=extras)
