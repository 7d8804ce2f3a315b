"""Propose the 44 landmarks of a target automatically (issue 7): detection, fit, fallback, re-fit.

:func:`propose_landmarks` is what the CLI (``faceapp landmarks``, ``--landmarks auto``) and the
GUI call. Three paths, each landmark saying in ``sources`` which one placed it:

1. **detector**: render the target off-screen from candidate views, run MediaPipe's face
   detector and Face Mesh on each rendering, keep the most frontal confident view, refine it
   once along the face normal, back-project the 468 points onto the surface and read the 44
   landmarks off them through ``resources/detector/landmark_map.json``
   (:mod:`faceapp.core.landmark_detection`; rendering and inference are injected through
   ``observer`` so other renderers/detectors can be plugged in);
2. **check by a fit** (default): the template fitted to the target, pulled by the detected
   landmarks with weight ``confidence**2``; the landmarks are read off the fit and their
   confidence says how well detector and fit agree ("detector+fit" where the detector was
   confident, "fit" where the fit placed an unsure one) (:mod:`faceapp.core.landmark_fit`);
   then the nose tip moves to the nose's most protruding part ("geometry": the detector, on
   renderings of stylised noses, and the fit both place it a few % of the face size off);
3. **geometric fallback**, when no view gives a confident face (stylised or non-human faces,
   partial point clouds) or the detector is switched off: the pose from the symmetry plane,
   nose and up, the size from the head's width, a landmark-free template fit ("fit"). It is
   also tried when the fit to the detection scores badly (:data:`DOUBTFUL_SCORE`), and replaces
   the detection when it fits far better (a detector fooled by a poor rendering, e.g. of a
   sparse point cloud).

:func:`refine_proposal` re-fits after the user moved a few landmarks (the rest follow);
:func:`resolve_landmarks` turns a ``--landmarks`` argument ("auto" or a file) into a
LandmarkSet; :func:`landmark_report` is the per-landmark provenance a job report records.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from faceapp.core.landmark_detection import (DetectionResult, NoFaceFoundError, Observation, OrthoView,
                                             map_landmarks, search_views)
from faceapp.core.landmark_fit import SOURCE_DETECTOR, SOURCE_FIT, LandmarkFit
from faceapp.core.landmarks import SOURCE_USER
from faceapp.core.mesh import Mesh

#: the landmark the proposal moves onto the geometry after the fit (the nose's most protruding part)
NOSE_TIP = "nose_tip"
CHECK_BELOW = 0.5
DEFAULT_SIZE = 320
SEARCH_SIZE = 224
#: spec of :func:`resolve_landmarks` that asks for the automatic proposal
AUTO = "auto"
#: a geometric fallback fit scoring worse than this is refused (NoFaceFoundError): measured
#: 0.004-0.011 on human faces, 0.015-0.031 on cartoons, a sphere, a torus and wrong starts
FAILED_SCORE = 0.05
#: a fit to the detection scoring worse than this has the geometric fit tried too (measured:
#: 0.004-0.012 on human faces, 0.015-0.032 on the stylised ones and a partial side scan, 0.027-0.049
#: where the detector read the renderings of a point cloud wrong), which replaces the detection
#: when it scores at most GEOMETRY_BETTER times as much (those clouds, nefertiti's and brucewick's
#: vertices: 0.16 and 0.53; the stylised faces and the side scan: 0.82-1.36, where the geometric
#: fit's landmarks are far worse)
DOUBTFUL_SCORE = 0.012
GEOMETRY_BETTER = 0.7
#: refine_proposal: a landmark the user fixed pulls this many times a fully confident
#: proposed one; the others pull with REFINE_OTHERS x confidence**2, so the corrected ones
#: carry their neighbourhood along
FIXED_WEIGHT = 10.0
REFINE_OTHERS = 0.25

__all__ = ["AUTO", "LandmarkProposal", "NoFaceFoundError", "detector_observer", "landmark_map_for_template",
           "landmark_report", "propose_landmarks", "refine_proposal", "resolve_landmarks"]


@dataclass(frozen=True, eq=False)
class LandmarkProposal:
    """Proposed landmarks of one target.

    names      : (44,) landmark names, in the template's order
    positions  : (44, 3) float  on the target surface, in the target's own units and frame
    confidence : (44,) float in [0, 1]; below 0.5 means "check this one"
    sources    : (44,) which path placed each one ("detector", "detector+fit", "fit", "geometry")
    detection  : the view search result (468 detector points on the surface, the view...),
                 None when no view found a face or the detector was off
    seconds    : wall time of the proposal
    report     : human-readable lines (views tried, scores, refinement, fit)
    fit        : the template fit the landmarks were read off or checked by, or None
    detector_positions : (44, 3) float the detector's own landmarks (None without a detection)
    detection_rejected : a face was detected, but the template fitted it so badly that the
                 geometric fit's landmarks replaced it (``detection`` is then None)
    """

    names: tuple[str, ...]
    positions: np.ndarray
    confidence: np.ndarray
    sources: tuple[str, ...]
    detection: DetectionResult | None
    seconds: float
    report: tuple[str, ...] = field(default=())
    fit: LandmarkFit | None = None
    detector_positions: np.ndarray | None = None
    detection_rejected: bool = False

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

    @property
    def method(self) -> str:
        """"mediapipe-face-mesh-views" (detector only), "...+template-fit" (checked by a fit) or
        "template-fit" (geometric fallback)."""
        if self.detection is None:
            return "template-fit"
        return "mediapipe-face-mesh-views" + ("+template-fit" if self.fit is not None else "")

    def extras(self) -> dict:
        """Provenance for the landmark file's ``extras`` (JSON-ready)."""
        out = {"method": self.method, "seconds": round(float(self.seconds), 3),
               "flagged": list(self.flagged), "log": list(self.report)}
        if self.detection is not None:
            view = self.detection.estimate.observation.view
            out.update({
                "views_rendered": int(self.detection.views),
                "refined_view": bool(self.detection.refined),
                "face_score": round(float(self.detection.estimate.observation.score), 4),
                "frontality": round(float(self.detection.estimate.frontality), 4),
                "view_forward": [round(float(x), 6) for x in view.forward],
                "view_up": [round(float(x), 6) for x in view.up],
            })
        if self.fit is not None:
            out["fit"] = {"start": self.fit.label, "score": round(float(self.fit.score), 6)}
        if self.detection_rejected:
            out["detection_rejected"] = True
        return out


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


def _detect(mesh, surface, size, observer, model_dir) -> tuple[DetectionResult, np.ndarray, np.ndarray, tuple]:
    """(detection, landmark positions (44, 3), confidence (44,), names) from the view search."""
    from faceapp.io.detector import load_canonical_face

    landmark_map = landmark_map_for_template(model_dir)
    canonical = load_canonical_face(model_dir).vertices
    renderer = None
    try:
        if observer is None:
            from faceapp.io.detector import load_face_landmarker
            from faceapp.io.render_views import ViewRenderer

            renderer = ViewRenderer(mesh, size=size)
            observer = detector_observer(renderer, load_face_landmarker(model_dir))
        detection = search_views(observer, mesh.vertices, surface, canonical, size=size,
                                 search_size=min(size, SEARCH_SIZE))
    finally:
        if renderer is not None:
            renderer.close()
    raw = map_landmarks(detection.positions, landmark_map.indices, landmark_map.weights)
    positions = surface.closest(raw).points
    # a landmark is as trustworthy as the least trusted detector point it is made of
    confidence = np.min(np.where(landmark_map.weights > 0, detection.confidence[landmark_map.indices], 1.0), axis=1)
    return detection, positions, confidence, tuple(landmark_map.names)


def _fit_line(fit: LandmarkFit, seconds: float) -> str:
    return (f"template fit ({fit.label}): score {fit.score:.4f}, median local residual "
            f"{100 * np.median(fit.residual):.2f}% of face size, {seconds:.2f} s")


def propose_landmarks(mesh: Mesh, *, size: int = DEFAULT_SIZE, observer=None, surface=None,
                      model_dir=None, fallback="fit", check: bool = True, detector: bool = True,
                      template=None) -> LandmarkProposal:
    """All 44 landmarks of ``mesh`` (any units and orientation), each with a confidence and source.

    mesh     : the target (triangle/polygon mesh or point cloud)
    size     : rendering size in pixels
    observer : view -> Observation or None; default: off-screen pyvista + MediaPipe on LiteRT
    surface  : a prebuilt SurfaceIndex of ``mesh`` (built here when None)
    fallback : when no view gives a confident face: "fit" (default) fits the template from the
               target's geometry alone; None re-raises :class:`NoFaceFoundError`; a callable
               ``fallback(mesh, error)`` must return a LandmarkProposal
    check    : fit the template to the detected landmarks, read them off the fit and rate them
               by agreement (default); False keeps the detector's own landmarks
    detector : False skips the detector (the geometric path only)
    template : faceapp.io.template.Template (default: load_template())
    """
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.core.landmark_fit import combine_landmarks, landmark_fit
    from faceapp.pipeline.register import skin_surface

    start = time.perf_counter()
    if mesh.n_vertices < 3:
        raise NoFaceFoundError(f"the target has {mesh.n_vertices} vertices: nothing to detect a face on")
    mesh = mesh.welded()[0]     # the landmarks are positions: a texture seam's repeated vertices do not count
    if fallback not in (None, "fit") and not callable(fallback):
        raise ValueError(f"fallback must be 'fit', None or a callable, got {fallback!r}")
    if surface is None:
        surface = SurfaceIndex.from_mesh(mesh)
    if template is None and (check or fallback == "fit" or not detector):
        from faceapp.io.template import load_template

        template = load_template()
    error = None
    if detector:
        try:
            detection, detected, detected_confidence, names = _detect(mesh, surface, size, observer, model_dir)
        except NoFaceFoundError as failure:
            if fallback is None:
                raise
            if callable(fallback):
                return fallback(mesh, failure)
            error = failure
    else:
        error = NoFaceFoundError("the detector was switched off")
    if error is not None:
        t0 = time.perf_counter()
        try:
            fit = _geometric_fit(mesh, surface, template)
        except ValueError as failure:   # too few points, no symmetry plane or surface near it
            raise NoFaceFoundError(f"{error}; and no face pose from the geometry: {failure}") from None
        if fit.score > FAILED_SCORE:
            raise NoFaceFoundError(f"{error}; and the template does not fit the geometry (fit score "
                                   f"{fit.score:.3f} > {FAILED_SCORE}): not a face?")
        log = (f"no detection: {error}", _fit_line(fit, time.perf_counter() - t0))
        return _geometric_proposal(template, fit, start, log)
    log = tuple(detection.log)
    if not check:
        return LandmarkProposal(names=names, positions=detected, confidence=detected_confidence,
                                sources=(SOURCE_DETECTOR,) * len(names), detection=detection,
                                seconds=time.perf_counter() - start, report=log, detector_positions=detected)
    if names != tuple(template.landmark_names):
        raise ValueError("the detector's landmark map does not match the template's landmarks")
    t0 = time.perf_counter()
    fit = landmark_fit(surface, template, detected, detected_confidence ** 2)
    log += (_fit_line(fit, time.perf_counter() - t0),)
    skin = skin_surface(mesh, fit.vertices, template, fit.face_size, template.coarse)
    if skin is not None:        # lashes, eyeballs, teeth: the landmarks are read off the skin
        t0 = time.perf_counter()
        surface = SurfaceIndex.from_mesh(skin.mesh)
        fit = landmark_fit(surface, template, detected, detected_confidence ** 2)
        log += (f"fitted again to the skin ({skin.parts} separate parts left out): "
                + _fit_line(fit, time.perf_counter() - t0),)
    if fit.score > DOUBTFUL_SCORE:
        t0 = time.perf_counter()
        try:
            geometric = _geometric_fit(mesh, surface, template)
        except ValueError as failure:
            log += (f"geometric fit not possible ({failure}): the detection stays",)
        else:
            log += (_fit_line(geometric, time.perf_counter() - t0),)
            if geometric.score <= GEOMETRY_BETTER * fit.score:
                log += (f"the geometric fit scores {geometric.score / fit.score:.2f} times the detection's: "
                        "its landmarks replace the detection's",)
                return _geometric_proposal(template, geometric, start, log, rejected=True)
    positions, confidence, sources = combine_landmarks(detected, detected_confidence, fit)
    positions, sources = _nose_tip_on_geometry(mesh, surface, positions, sources, template)
    return LandmarkProposal(names=names, positions=positions, confidence=confidence, sources=sources,
                            detection=detection, seconds=time.perf_counter() - start, report=log, fit=fit,
                            detector_positions=detected)


def _geometric_fit(mesh: Mesh, surface, template) -> LandmarkFit:
    """The landmark-free template fit from the geometry's pose (ValueError when there is none)."""
    from faceapp.core.landmark_fit import geometric_landmark_fit

    return geometric_landmark_fit(surface, mesh.vertices, None if mesh.is_points else mesh.triangles, template)


def _geometric_proposal(template, fit: LandmarkFit, start: float, log, rejected: bool = False) -> "LandmarkProposal":
    """The landmarks read off a geometric fit (source "fit"); ``rejected``: it replaced a detection."""
    return LandmarkProposal(names=tuple(template.landmark_names), positions=fit.positions,
                            confidence=fit.confidence, sources=(SOURCE_FIT,) * len(fit.positions),
                            detection=None, seconds=time.perf_counter() - start, report=tuple(log), fit=fit,
                            detection_rejected=rejected)


def _nose_tip_on_geometry(mesh: Mesh, surface, positions, sources, template):
    """The proposal's nose tip moved to the nose's most protruding part, snapped onto the surface
    (:func:`faceapp.core.landmark_fit.nose_tip_on_geometry`): (positions (44, 3), sources)."""
    from faceapp.core.landmark_fit import SOURCE_GEOMETRY, nose_tip_on_geometry

    nose = template.landmark_names.index(NOSE_TIP)
    tip = nose_tip_on_geometry(mesh.vertices, positions, template.dense.landmark_positions(),
                               template.dense.neutral, nose)
    if tip is None:
        return positions, sources
    positions = positions.copy()
    positions[nose] = surface.closest(tip[None]).points[0]
    return positions, tuple(SOURCE_GEOMETRY if i == nose else s for i, s in enumerate(sources))


def refine_proposal(mesh: Mesh, landmarks, fixed_names, *, surface=None, template=None):
    """Re-fit after the user moved a few landmarks: the fixed ones stay, the rest follow.

    mesh        : the target
    landmarks   : faceapp.core.landmarks.LandmarkSet with all 44 template landmarks (e.g. a
                  proposal the user corrected)
    fixed_names : the landmarks the user placed or confirmed: kept exactly (confidence 1,
                  source "user") and pulling the fit with :data:`FIXED_WEIGHT`
    returns     : a LandmarkSet in template order; every other landmark is read off the template
                  fitted to the surface and the fixed landmarks (pulled weakly, REFINE_OTHERS x
                  confidence**2, by its own previous position), source "fit", its confidence
                  rating its agreement with its previous position
    """
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.core.landmark_fit import combine_landmarks, landmark_fit
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.errors import LandmarkError

    if template is None:
        from faceapp.io.template import load_template

        template = load_template()
    names = tuple(template.landmark_names)
    missing = landmarks.missing(names)
    if missing:
        raise LandmarkError(f"{len(missing)} landmark(s) missing: {', '.join(missing[:8])}")
    fixed_names = tuple(fixed_names)
    unknown = [n for n in fixed_names if n not in names]
    if unknown:
        raise LandmarkError(f"unknown landmark(s) to fix: {', '.join(unknown)}")
    if surface is None:
        surface = SurfaceIndex.from_mesh(mesh)
    positions = landmarks.as_array(names)
    if landmarks.confidence is None:
        previous = np.full(len(names), CHECK_BELOW)
    else:
        lookup = {n: float(c) for n, c in zip(landmarks.names, landmarks.confidence)}
        previous = np.array([lookup[n] for n in names])
    fixed = np.isin(np.array(names), np.array(fixed_names, dtype=object)) if fixed_names else np.zeros(len(names), bool)
    previous = np.where(fixed, 1.0, previous)
    weights = np.where(fixed, FIXED_WEIGHT, REFINE_OTHERS * previous ** 2)
    fit = landmark_fit(surface, template, positions, weights)
    refined, confidence, _ = combine_landmarks(positions, previous, fit)
    refined[fixed] = positions[fixed]
    confidence[fixed] = 1.0
    sources = tuple(SOURCE_USER if f else SOURCE_FIT for f in fixed)
    extras = dict(landmarks.extras)
    extras["refined"] = {"fixed": [n for n, f in zip(names, fixed) if f], "fit_score": round(float(fit.score), 6)}
    return LandmarkSet(names=names, positions=refined, confidence=np.round(confidence, 4), sources=sources,
                       extras=extras)


def _mesh_of(target) -> Mesh:
    return target if isinstance(target, Mesh) else target.mesh


def is_auto(spec) -> bool:
    """Whether a ``--landmarks`` argument asks for the automatic proposal."""
    return isinstance(spec, (str, Path)) and str(spec).strip().lower() == AUTO


def proposal_surface(target, spec):
    """The target's SurfaceIndex when ``spec`` asks for the proposal, else None: built once, it
    serves the proposal and then the registration (10 s each on a 3M-vertex scan)."""
    if not is_auto(spec):
        return None
    from faceapp.core.correspondence import SurfaceIndex

    return SurfaceIndex.from_mesh(_mesh_of(target))


def resolve_landmarks(target, spec, *, template=None, **propose_options):
    """The landmarks a job runs with: ``spec`` "auto" proposes them, anything else is a file.

    target : faceapp.pipeline.target.Target, faceapp.io.meshes.LoadedMesh or Mesh
    spec   : "auto" or the path of a faceapp landmark file (str or Path)
    returns: faceapp.core.landmarks.LandmarkSet (a proposal carries confidence, sources and
             ``extras["proposal"]``)
    """
    if template is None:
        from faceapp.io.template import load_template

        template = load_template()
    if is_auto(spec):
        return propose_landmarks(_mesh_of(target), template=template, **propose_options).landmark_set()
    from faceapp.io.landmarks import read_landmarks

    return read_landmarks(Path(spec), known_names=template.landmark_names)


def landmark_report(landmarks) -> dict:
    """Per-landmark provenance for a job report (JSON-ready).

    {"method": the proposal's method or "file", "sources": {name: source}, "confidence":
    {name: c}, "flagged": [names with confidence < 0.5]} (sources/confidence omitted when the
    set has none)
    """
    proposal = landmarks.extras.get("proposal") if isinstance(landmarks.extras, dict) else None
    out = {"method": proposal.get("method") if isinstance(proposal, dict) else "file"}
    if landmarks.sources is not None:
        out["sources"] = dict(zip(landmarks.names, landmarks.sources))
        counts = {}
        for source in landmarks.sources:
            counts[source] = counts.get(source, 0) + 1
        out["source_counts"] = counts
    if landmarks.confidence is not None:
        out["confidence"] = {n: round(float(c), 4) for n, c in zip(landmarks.names, landmarks.confidence)}
        out["flagged"] = [n for n, c in zip(landmarks.names, landmarks.confidence) if c < CHECK_BELOW]
    else:
        out["flagged"] = []
    return out
