"""Propose the 44 landmarks of a target automatically (issue 7): the detection path.

Render the target off-screen from candidate views, run MediaPipe's face detector and Face
Mesh on each rendering, keep the most frontal confident view, refine it once along the face
normal, back-project the 468 points onto the surface and read the 44 landmarks off them
through ``resources/detector/landmark_map.json``.

:func:`propose_landmarks` is what the CLI (``faceapp landmarks``) and the GUI call. The
geometry lives in :mod:`faceapp.core.landmark_detection`; rendering and inference are
injected through ``observer`` so other renderers/detectors can be plugged in.

When no view gives a confident face the result is a :class:`NoFaceFoundError`: the
geometric fallback (pose from symmetry/PCA and a landmark-free template fit, issue 7 item 3)
will plug in at :func:`propose_landmarks`'s ``fallback`` seam once registration exists.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from faceapp.core.landmark_detection import (DetectionResult, NoFaceFoundError, Observation, OrthoView,
                                             map_landmarks, search_views)
from faceapp.core.mesh import Mesh

SOURCE_DETECTOR = "detector"
CHECK_BELOW = 0.5
DEFAULT_SIZE = 320
SEARCH_SIZE = 224

__all__ = ["LandmarkProposal", "NoFaceFoundError", "detector_observer", "landmark_map_for_template",
           "propose_landmarks"]


@dataclass(frozen=True, eq=False)
class LandmarkProposal:
    """Proposed landmarks of one target.

    names      : (44,) landmark names, in the template's order
    positions  : (44, 3) float  on the target surface, in the target's own units and frame
    confidence : (44,) float in [0, 1]; below 0.5 means "check this one"
    sources    : (44,) where each landmark came from ("detector")
    detection  : the view search result (468 detector points on the surface, the view...)
    seconds    : wall time of the proposal
    report     : human-readable lines (views tried, scores, refinement)
    """

    names: tuple[str, ...]
    positions: np.ndarray
    confidence: np.ndarray
    sources: tuple[str, ...]
    detection: DetectionResult
    seconds: float
    report: tuple[str, ...] = field(default=())

    def landmark_set(self):
        """The proposal as a :class:`faceapp.core.landmarks.LandmarkSet` (what the landmark file stores)."""
        from faceapp.core.landmarks import LandmarkSet

        return LandmarkSet(names=self.names, positions=self.positions,
                           confidence=np.round(self.confidence, 4), sources=self.sources,
                           extras={"proposal": self.extras()})

    @property
    def flagged(self) -> tuple[str, ...]:
        """Names of the landmarks to check (confidence below 0.5)."""
        return tuple(n for n, c in zip(self.names, self.confidence) if c < CHECK_BELOW)

    def extras(self) -> dict:
        """Provenance for the landmark file's ``extras`` (JSON-ready)."""
        view = self.detection.estimate.observation.view
        return {
            "method": "mediapipe-face-mesh-views",
            "views_rendered": int(self.detection.views),
            "refined_view": bool(self.detection.refined),
            "face_score": round(float(self.detection.estimate.observation.score), 4),
            "frontality": round(float(self.detection.estimate.frontality), 4),
            "view_forward": [round(float(x), 6) for x in view.forward],
            "view_up": [round(float(x), 6) for x in view.up],
            "seconds": round(float(self.seconds), 3),
            "log": list(self.report),
        }


def detector_observer(renderer, landmarker) -> Callable[[OrthoView], Observation | None]:
    """An observer: render a view with ``renderer`` (ViewRenderer) and run ``landmarker``
    (FaceLandmarker) on the image."""

    def observe(view: OrthoView) -> Observation | None:
        image, depth = renderer.render(view)
        found = landmarker(image)
        if found is None:
            return None
        return Observation(view=view, points=found.points, score=found.score, depth=depth)

    return observe


def landmark_map_for_template(model_dir=None):
    """The detector's landmark map in the template's landmark order and names.

    Uses the template resources when they are present (matched by ICT vertex); otherwise the
    map's own order and provisional names.
    """
    from faceapp.io.detector import load_landmark_map

    landmark_map = load_landmark_map(model_dir)
    try:
        from faceapp.io.template import load_template
    except ImportError:
        return landmark_map
    from faceapp.errors import TemplateError

    try:
        template = load_template()
    except TemplateError:
        return landmark_map
    return landmark_map.ordered_like(template.landmark_ict_vertices, template.landmark_names)


def propose_landmarks(mesh: Mesh, *, size: int = DEFAULT_SIZE, observer=None, surface=None,
                      model_dir=None, fallback=None) -> LandmarkProposal:
    """All 44 landmarks of ``mesh`` (any units and orientation), each with a confidence.

    mesh     : the target (triangle/polygon mesh or point cloud)
    size     : rendering size in pixels
    observer : view -> Observation or None; default: off-screen pyvista + MediaPipe on LiteRT
    surface  : a prebuilt SurfaceIndex of ``mesh`` (built here when None)
    fallback : called as ``fallback(mesh, error)`` when no view gives a confident face; it
               must return a LandmarkProposal. None (the default, until the landmark-free
               template fit exists) re-raises :class:`NoFaceFoundError`.
    """
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.io.detector import load_canonical_face

    start = time.perf_counter()
    if mesh.n_vertices < 3:
        raise NoFaceFoundError(f"the target has {mesh.n_vertices} vertices: nothing to detect a face on")
    landmark_map = landmark_map_for_template(model_dir)
    canonical = load_canonical_face(model_dir).vertices
    if surface is None:
        surface = SurfaceIndex.from_mesh(mesh)
    renderer = None
    try:
        if observer is None:
            from faceapp.io.detector import load_face_landmarker
            from faceapp.io.render_views import ViewRenderer

            renderer = ViewRenderer(mesh, size=size)
            observer = detector_observer(renderer, load_face_landmarker(model_dir))
        try:
            detection = search_views(observer, mesh.vertices, surface, canonical, size=size,
                                     search_size=min(size, SEARCH_SIZE))
        except NoFaceFoundError as error:
            if fallback is None:
                raise
            return fallback(mesh, error)
    finally:
        if renderer is not None:
            renderer.close()
    raw = map_landmarks(detection.positions, landmark_map.indices, landmark_map.weights)
    positions = surface.closest(raw).points
    # a landmark is as trustworthy as the least trusted detector point it is made of
    confidence = np.min(np.where(landmark_map.weights > 0, detection.confidence[landmark_map.indices], 1.0), axis=1)
    seconds = time.perf_counter() - start
    return LandmarkProposal(names=landmark_map.names, positions=positions, confidence=confidence,
                            sources=(SOURCE_DETECTOR,) * len(landmark_map.names), detection=detection,
                            seconds=seconds, report=detection.log)
