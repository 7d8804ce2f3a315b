"""Pipeline stage: fit the template to a target face (what ``faceapp register`` and the GUI drive).

:func:`register_target` validates the input, then runs :func:`faceapp.core.nonrigid.register_iter`
and measures the result. It is a generator: every iteration yields a
:class:`faceapp.core.nonrigid.RegistrationStep` (cheap; ``vertices`` is a fresh copy), and the
generator returns a :class:`TargetRegistration` (``StopIteration.value``); abandoning it between
yields (``close()``) cancels. :func:`run_registration` drains it; :func:`write_registration`
writes the conformed template, the template's own neutral (same vertex order, both PLY), the
per-vertex errors and ``report.json``.

Bad input never gives a silent garbage fit:

- :class:`faceapp.errors.RegistrationError` for fewer than the 44 template landmarks (naming
  the missing ones), coincident or collinear landmarks, landmarks far off the target surface
  (naming them), a target far smaller than its landmarks span, an empty target;
- a warning in the report for milder problems (a few landmarks somewhat off the surface,
  landmarks that fit the template's layout badly, low coverage);
- ``"status": "failed"`` when the fit error is far beyond a normal fit's, when little of the
  template found the surface, or when the template had to deform far beyond any face to fit
  (a smooth non-face such as a sphere can be fitted closely: its fit error alone says nothing),
  with the reason in ``"failure"``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from faceapp.errors import RegistrationError
from faceapp.io.project import options_to_json

REPORT_NAME = "report.json"
REPORT_FORMAT = "faceapp-registration-report"
REPORT_VERSION = 1
CONFORMED_NAME = "conformed.ply"
CONFORMED_COARSE_NAME = "conformed_coarse.ply"
TEMPLATE_NAME = "template_neutral.ply"
ERRORS_NAME = "fit_error.npy"

#: two landmarks closer than this fraction of the face size are coincident
COINCIDENT = 1e-3
#: the landmarks' second principal spread below this fraction of the first: collinear
COLLINEAR = 0.02
#: a landmark farther than this fraction of the face size from the target surface is an error
OFF_SURFACE_ERROR = 0.08
#: ... and farther than this a warning
OFF_SURFACE_WARNING = 0.02
#: the target's bounding-box diagonal below this fraction of the face size: far too small
TARGET_TOO_SMALL = 0.5
#: a landmark-only affine fit leaving an RMS residual above this fraction of the face size:
#: the landmarks do not have the template's layout (mislabelled, mirrored, not a face)
LAYOUT_WARNING = 0.08
#: fit-error thresholds (fractions of face size) past which a registration is "failed";
#: normal fits measure a mean of 0.02-0.3% and a p95 below 1%
FAILED_MEAN = 0.01
FAILED_P95 = 0.04
#: fewer template vertices than this fraction matched on the target: "failed"
FAILED_COVERAGE = 0.3
#: non-affine deformation (p95 of |conformed - affinely placed template|, fraction of face size)
#: past which a warning / "failed" is reported. Measured: 2.4-3.3% on ground-truth faces
#: (including strongly different and stretched ones), 15% onto a plane, 46% onto a sphere with
#: face landmarks; stylised faces (cartoon heads) sit in between, hence the wide margin. Past the
#: warning level together with a bad landmark layout (:data:`LAYOUT_WARNING`) it is "failed" too.
DEFORMATION_WARNING = 0.10
FAILED_DEFORMATION = 0.30


@dataclass(frozen=True, eq=False)
class TargetRegistration:
    """A finished registration of one target, with its measurements.

    result           : the core :class:`faceapp.core.nonrigid.RegistrationResult`
    template_errors  : (n_dense,) float  distance of every conformed dense vertex to the target
                       (target units; for a point cloud, to the plane of its nearest point)
    covered          : (n_dense,) bool   the vertex's closest target point is not on the target's boundary
    report           : the JSON-ready report (what report.json holds)
    target_errors    : (N,) float  distance of every target vertex to the conformed template, or
                       None for a point cloud (:func:`faceapp.core.metrics.target_to_template_errors`)
    target_covered   : (N,) bool   the target vertex is part of the fitted face (or None)
    """

    result: object
    template_errors: np.ndarray
    covered: np.ndarray
    report: dict = field(default_factory=dict)
    target_errors: np.ndarray | None = None
    target_covered: np.ndarray | None = None

    @property
    def status(self) -> str:
        return self.report["registration"]["status"]


# ---------------------------------------------------------------------- validation
def landmark_positions_for(landmarks, template) -> np.ndarray:
    """(44, 3) float: the landmark positions in template order; RegistrationError names any missing."""
    names = tuple(template.landmark_names)
    missing = landmarks.missing(names)
    if missing:
        shown = ", ".join(missing[:12]) + (f" and {len(missing) - 12} more" if len(missing) > 12 else "")
        raise RegistrationError(f"{len(missing)} of the {len(names)} landmarks are missing: {shown}")
    return landmarks.as_array(names)


def check_landmark_layout(positions: np.ndarray, names) -> None:
    """RegistrationError for coincident or collinear landmarks."""
    from scipy.spatial.distance import pdist, squareform

    size = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))
    if size <= 0:
        raise RegistrationError("all landmarks are at one point")
    distance = squareform(pdist(positions))
    np.fill_diagonal(distance, np.inf)
    i, j = np.nonzero(np.triu(distance < COINCIDENT * size))
    if len(i):
        pairs = ", ".join(f"{names[a]} = {names[b]}" for a, b in list(zip(i, j))[:6])
        raise RegistrationError(f"{len(i)} pair(s) of landmarks are at the same place: {pairs}")
    spread = np.linalg.svd(positions - positions.mean(axis=0), compute_uv=False)
    if spread[1] < COLLINEAR * spread[0]:
        raise RegistrationError("the landmarks lie on one line: they cannot orient the template")


def check_target(mesh, positions: np.ndarray, names, index) -> list[str]:
    """RegistrationError for a target far too small or landmarks far off its surface; returns warnings."""
    size = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))
    if mesh.n_vertices < 3:
        raise RegistrationError(f"the target has only {mesh.n_vertices} vertices")
    if mesh.diagonal < TARGET_TOO_SMALL * size:
        raise RegistrationError(
            f"the target (bounding-box diagonal {mesh.diagonal:.4g}) is far smaller than its landmarks span "
            f"({size:.4g}): wrong units or a landmark file of another mesh?")
    distance = index.distances(positions) / size
    far = np.flatnonzero(distance > OFF_SURFACE_ERROR)
    if len(far):
        listed = ", ".join(f"{names[k]} ({100 * distance[k]:.0f}%)" for k in far[:8])
        raise RegistrationError(f"{len(far)} landmark(s) are far off the target surface (distance as % of "
                                f"face size): {listed}")
    warnings = []
    off = np.flatnonzero(distance > OFF_SURFACE_WARNING)
    if len(off):
        warnings.append(f"{len(off)} landmark(s) are {100 * OFF_SURFACE_WARNING:.0f}-{100 * OFF_SURFACE_ERROR:.0f}% "
                        f"of the face size off the surface: " + ", ".join(names[k] for k in off[:8]))
    return warnings


def layout_warning(template, positions: np.ndarray) -> str | None:
    """A warning when the landmarks fit the template's landmark layout badly even affinely."""
    from faceapp.core.rigid import affine_from_points

    source = template.coarse.landmark_positions()
    affine = affine_from_points(source, positions, regularization=0.05)
    size = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))
    rms = float(np.sqrt(np.mean(np.sum((affine.apply(source) - positions) ** 2, axis=1))) / size)
    if rms > LAYOUT_WARNING:
        return (f"the landmarks fit the template's layout badly (RMS {100 * rms:.1f}% of face size after an "
                "affine fit): mislabelled or left/right swapped?")
    return None


# ---------------------------------------------------------------------- the stage
def _mesh_of(target):
    """(Mesh, path or None, format or None, warnings) of a LoadedMesh, pipeline Target or Mesh."""
    from faceapp.core.mesh import Mesh

    if isinstance(target, Mesh):
        return target, None, None, ()
    return target.mesh, getattr(target, "path", None), getattr(target, "format", None), tuple(
        getattr(target, "warnings", ()) or ())


def template_to_target(vertices: np.ndarray, index) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex distance of the conformed template to the target and whether it is covered
    (:func:`faceapp.core.metrics.template_to_target_errors`)."""
    from faceapp.core.metrics import template_to_target_errors

    return template_to_target_errors(vertices, index)


def fit_weights(landmarks, names, options):
    """(44,) float: each landmark's weight in the fit from its confidence (None: all placed ones
    weigh 1; :func:`faceapp.core.nonrigid.landmark_confidence_weights`)."""
    from faceapp.core.landmarks import SOURCE_USER
    from faceapp.core.nonrigid import landmark_confidence_weights

    if landmarks.confidence is None:
        return None
    lookup = dict(zip(landmarks.names, landmarks.confidence))
    by_user = set() if landmarks.sources is None else {
        n for n, source in zip(landmarks.names, landmarks.sources) if source == SOURCE_USER}
    return landmark_confidence_weights([lookup[n] for n in names], options.confidence_floor,
                                       options.proposed_landmark_weight, [n in by_user for n in names])


def expected_rest_expression(landmarks, template, options=None):
    """The expression the fit would read off these landmarks and start from
    (:func:`faceapp.core.expression_rest.estimate_rest_expression`), or None when the option is
    off or a landmark is missing; cheap (landmarks only), for saying so before the fit."""
    from faceapp.core.expression_rest import estimate_rest_expression
    from faceapp.core.nonrigid import RegistrationOptions

    options = options or RegistrationOptions()
    names = tuple(template.landmark_names)
    if not options.expression_rest or landmarks.missing(names):
        return None
    return estimate_rest_expression(template.coarse, landmarks.as_array(names), fit_weights(landmarks, names, options))


def register_target(target, landmarks, options=None, template=None, *, load_seconds: float = 0.0,
                    landmarks_path=None, use_confidence: bool = True, surface=None):
    """Validate, register and measure; a generator of RegistrationSteps returning a TargetRegistration.

    target    : faceapp.io.meshes.LoadedMesh, faceapp.pipeline.target.Target or faceapp.core.mesh.Mesh
    landmarks : faceapp.core.landmarks.LandmarkSet with (at least) the 44 template landmarks
    options   : faceapp.core.nonrigid.RegistrationOptions (defaults if None)
    template  : faceapp.io.template.Template (default: load_template())
    use_confidence : when ``landmarks.confidence`` is set, weight each landmark's term by it
                (:func:`faceapp.core.nonrigid.landmark_confidence_weights`: confidence squared times
                ``options.proposed_landmark_weight``, at least ``options.confidence_floor``), so
                proposed landmarks pull less than placed ones (source "user": weight 1), and
                uncertain ones least
    surface   : the target's :class:`faceapp.core.correspondence.SurfaceIndex` when the caller has
                built it already (the landmark proposal, the GUI's snapping; 10 s on a 3M-vertex
                scan); built here when None
    """
    from faceapp.core import metrics
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.core.expression_rest import applied_weights, posed_neutral
    from faceapp.core.nonrigid import RegistrationOptions, register_iter
    from faceapp.core.steps import restepped

    started = time.perf_counter()
    if template is None:
        from faceapp.io.template import load_template

        template = load_template()
    options = options or RegistrationOptions()
    mesh, path, fmt, load_warnings = _mesh_of(target)
    names = tuple(template.landmark_names)
    positions = landmark_positions_for(landmarks, template)
    check_landmark_layout(positions, names)
    t0 = time.perf_counter()
    if mesh.n_vertices == 0:
        raise RegistrationError("the target has no vertices")
    index = SurfaceIndex.from_mesh(mesh) if surface is None else surface
    index_seconds = time.perf_counter() - t0
    warnings = list(check_target(mesh, positions, names, index))
    layout = layout_warning(template, positions)
    if layout:
        warnings.append(layout)
    weights = fit_weights(landmarks, names, options) if use_confidence else None
    result = yield from register_iter(index, positions, template, options, landmark_weights=weights)
    first_pass = None
    skin = None if mesh.is_points else skin_surface(mesh, result.dense, template, result.face_size)
    if skin is not None:        # fit again to the skin alone: lashes, eyeballs, teeth left out
        t0 = time.perf_counter()
        first_pass = dict(result.timings_s)
        index = SurfaceIndex.from_mesh(skin.mesh)
        index_seconds += time.perf_counter() - t0
        steps = register_iter(index, positions, template, options, landmark_weights=weights)
        result = yield from restepped(steps, lambda step: step if step.fit else replace(step, fit=SKIN_FIT))

    t0 = time.perf_counter()
    size = result.face_size
    errors, covered = template_to_target(result.dense, index)
    coverage = float(covered.mean())
    fit = metrics.error_summary(errors[covered] if covered.any() else errors, size)
    reverse = back = back_covered = None
    if not mesh.is_points:
        back, back_covered = metrics.target_to_template_errors(mesh.vertices, result.dense, template.dense.triangles,
                                                               reach=options.max_distance * size)
        if back_covered.any():
            reverse = metrics.error_summary(back[back_covered], size)
    # folds and deformation against the rest the fit started from (the template posed like the
    # target's own expression, when it has one: the expression's own shape is not the fit's)
    rest_neutral = posed_neutral(template.dense, applied_weights(result.rest_expression))
    flipped = metrics.flipped_triangles(rest_neutral, result.dense, template.dense.triangles)
    rest = result.affine.apply(rest_neutral)
    moved = np.linalg.norm(result.dense - rest, axis=1) / size
    deformation = {"median": float(np.median(moved)), "p95": float(np.percentile(moved, 95))}
    metrics_seconds = time.perf_counter() - t0
    if result.flipped_normals:
        warnings.append("the target's normals point inward; they were reversed for matching")
    if coverage < 0.8:
        warnings.append(f"only {100 * coverage:.0f}% of the template lies over the target's surface "
                        "(the rest hangs over its boundary)")
    if DEFORMATION_WARNING < deformation["p95"] <= FAILED_DEFORMATION:
        warnings.append(f"the template had to deform a lot beyond an affine map (p95 {100 * deformation['p95']:.0f}% "
                        "of face size): a strongly stylised face, or landmarks placed wrongly?")
    failure = None
    if coverage < FAILED_COVERAGE:
        failure = f"only {100 * coverage:.0f}% of the template found the target's surface"
    elif fit["mean"] > FAILED_MEAN or fit["p95"] > FAILED_P95:
        failure = (f"fit error far beyond normal (mean {100 * fit['mean']:.2f}%, p95 {100 * fit['p95']:.2f}% "
                   f"of face size; normal fits stay below {100 * FAILED_MEAN:.0f}% / {100 * FAILED_P95:.0f}%): "
                   "not a face, or landmarks placed wrongly")
    elif deformation["p95"] > FAILED_DEFORMATION or (deformation["p95"] > DEFORMATION_WARNING and layout):
        failure = (f"the template had to deform far beyond any face (p95 {100 * deformation['p95']:.0f}% of face "
                   f"size away from its affine placement; faces measure a few %): not a face, or landmarks "
                   "placed wrongly")
    residuals = result.landmark_residuals
    worst = int(np.argmax(residuals))
    timings = {"load": float(load_seconds), "index": index_seconds,
               "rigid": result.timings_s["rigid"] + result.timings_s["affine"],
               "nonrigid_coarse": result.timings_s["nonrigid_coarse"],
               "nonrigid_dense": result.timings_s["nonrigid_dense"], "metrics": metrics_seconds}
    if first_pass is not None:
        timings["first_pass"] = float(sum(first_pass.values()))
    timings["total"] = float(load_seconds) + time.perf_counter() - started
    report = {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "target": {"path": None if path is None else str(path), "format": fmt, "kind": mesh.kind,
                   "vertices": mesh.n_vertices, "faces": mesh.n_faces, "warnings": list(load_warnings)},
        "landmarks": {"path": None if landmarks_path is None else str(landmarks_path), "count": len(names),
                      "weights": None if weights is None else {
                          "min": float(weights.min()), "mean": float(weights.mean()),
                          "below_one": int(np.count_nonzero(weights < 1.0))}},
        "registration": {
            "coarse_vertices": template.coarse.n_vertices,
            "dense_vertices": template.dense.n_vertices,
            "head_vertices": template.head.n_vertices if result.head_fitted else 0,
            "head_coverage": float(result.head_coverage),
            "head_choice": None if result.head_choice is None else dict(result.head_choice),
            "matched_openings": list(result.matched_openings),
            "parts_left_out": None if skin is None else {"parts": skin.parts, "vertices": skin.vertices,
                                                         "about": SKIN_ABOUT},
            "rest_expression": None if result.rest_expression is None else result.rest_expression.as_json(),
            "iterations": dict(result.iterations),
            "face_size": size,
            "fit_error": fit,
            "fit_error_target_to_template": reverse,
            "coverage": coverage,
            "deformation": deformation,
            "landmark_residuals": {"mean": float(residuals.mean()), "max": float(residuals.max()),
                                   "worst": names[worst]},
            "flipped_triangles": flipped,
            "status": "failed" if failure else "ok",
            "failure": failure,
            "warnings": warnings,
            "similarity_scale": result.similarity.scale,
            "affine_stretches": [float(s) / result.similarity.scale for s in result.affine.singular_values],
            "rest_affine_fraction": float(result.rest_fraction),
            "options": options_to_json(options),
        },
        "timings_s": timings,
    }
    return TargetRegistration(result=result, template_errors=errors, covered=covered, report=report,
                              target_errors=back, target_covered=back_covered)


def shape_weights_text(weights: dict) -> str:
    """"jawOpen 0.23, mouthFunnel 0.49" of {shape: weight}."""
    return ", ".join(f"{name} {weight:.2f}" for name, weight in weights.items())


def rest_expression_text(registration_report: dict) -> str | None:
    """One line on the target's own expression the fit started from (``report["registration"]``),
    or None for a face fitted from the neutral template."""
    rest = registration_report.get("rest_expression")
    if not rest or not rest.get("applied"):
        return None
    shapes = shape_weights_text(rest["weights"])
    return (f"the face is not neutral: fitted from the template posed like it ({shapes}; it explains "
            f"{100 * (1 - rest['residual_ratio']):.0f}% of the landmarks' departure from the neutral template)")


#: RegistrationStep.fit of the second fit's steps: (number, count, what it fits)
SKIN_FIT = (1, 2, "skin")
SKIN_ABOUT = ("separate parts that are not the face's skin (eyeballs, teeth, lashes, shells over the eyes: "
              "faceapp.core.mapping.accessory_parts), left out of a second fit")


@dataclass(frozen=True)
class SkinSurface:
    """A target's surface without its accessory parts (:func:`skin_surface`).

    mesh     : the welded target with only the skin's polygons (all vertices kept)
    parts    : how many parts were left out
    vertices : how many vertices they have
    """

    mesh: object
    parts: int
    vertices: int


def skin_surface(mesh, fitted, template, face_size: float, level=None) -> SkinSurface | None:
    """The target without the separate parts that are not its skin, when some lie where the
    fitted template ``fitted`` (n, 3) of ``level`` (default the dense one) is: they can pull
    it (lashes and the shells over the eyes drew the lids, measured on ICT's whole head with its
    56 parts: correspondence p95 0.79 / 0.93 / 0.92% of face size, 0.56 / 0.70 / 0.77 fitted
    to the skin, as with the head alone); None when there are none (a single-part scan, or
    parts far from the face)."""
    from faceapp.core.mapping import accessory_parts

    welded = mesh.welded()[0]
    if welded.n_components == 1:
        return None
    fitted = np.asarray(fitted, dtype=np.float64)
    left_out = accessory_parts(welded, fitted, template.dense if level is None else level, face_size)
    low, high = fitted.min(axis=0) - 0.05 * face_size, fitted.max(axis=0) + 0.05 * face_size
    if not np.any(left_out & np.all((welded.vertices >= low) & (welded.vertices <= high), axis=1)):
        return None
    skin = welded.with_faces(~left_out[welded.face_vertices[welded.face_offsets[:-1]]])   # a polygon is in one part
    return SkinSurface(skin, int(len(np.unique(welded.components[left_out]))), int(left_out.sum()))


def run_registration(target, landmarks, options=None, template=None, on_step=None, **kwargs) -> TargetRegistration:
    """Drain :func:`register_target` (calling ``on_step(step)`` per iteration) and return its result."""
    from faceapp.core.steps import drain

    return drain(register_target(target, landmarks, options, template, **kwargs), on_step)


def write_registration(out_dir, registration: TargetRegistration, template=None) -> dict:
    """Write the conformed template, the template neutral, errors and report.json into ``out_dir``.

    Every file is written atomically. Returns {name: path} of what was written (also put in the
    report under ``"outputs"``).
    """
    from faceapp.core.mesh import Mesh
    from faceapp.io.atomic import atomic_output, atomic_write_text
    from faceapp.io.meshes import save_mesh

    if template is None:
        from faceapp.io.template import load_template

        template = load_template()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = registration.result
    written = {}
    dense_tris = np.asarray(template.dense.triangles)
    save_mesh(Mesh.from_triangles(result.dense, dense_tris), out / CONFORMED_NAME)
    written["conformed"] = CONFORMED_NAME
    save_mesh(Mesh.from_triangles(result.coarse, np.asarray(template.coarse.triangles)), out / CONFORMED_COARSE_NAME)
    written["conformed_coarse"] = CONFORMED_COARSE_NAME
    save_mesh(Mesh.from_triangles(np.asarray(template.dense.neutral, dtype=np.float64), dense_tris),
              out / TEMPLATE_NAME)
    written["template_neutral"] = TEMPLATE_NAME
    with atomic_output(out / ERRORS_NAME) as temp:
        with open(temp, "wb") as stream:
            np.save(stream, registration.template_errors.astype(np.float64))
    written["fit_error"] = ERRORS_NAME
    report = dict(registration.report)
    report["outputs"] = dict(written, fit_error_units="target units, one value per conformed vertex")
    atomic_write_text(out / REPORT_NAME, json.dumps(report, indent=2) + "\n")
    written["report"] = REPORT_NAME
    return {k: out / v for k, v in written.items()}
