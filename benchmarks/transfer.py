"""Benchmark of expression transfer and movement mapping on ground-truth ICT faces.

Ground truth (``benchmarks/ground_truth.py``): new faces made from the ICT identity modes,
re-meshed, sampled as noisy point clouds, moved to other units and orientations, stretched and
sheared. The ICT expressions add to any identity, so the true deviation of every shape on a
case is the source deviation carried by the case's linear map (``A delta``: a stretched face's
expressions are the same stretch of the source's).

For every method and case, over the 55 source shapes:

- ``rel``   mean over shapes of mean |error| / mean |true displacement| (a face left unmoved
            scores 1.0), on the conformed template (``tpl``) and on the target's face vertices
            after the movement mapping (``map``);
- ``p95``/``p99`` of |error| divided by the shape's largest true displacement (mapped);
- ``folds`` ``tpl``: triangles of the conformed template the 55 shapes turn over beyond what
            each source shape turns itself (summed over shapes); ``tgt``: the target's own
            triangles they turn over beyond the template shape's under them; each as transferred
            and (after ">") after the pipeline's unfolding (``faceapp.pipeline.transfer.
            unfold_shapes`` and ``unfold_target``); ``rel unf`` is ``rel map`` after both
            unfoldings (what the pipeline delivers, but for the lid closure);
- ``blink`` the lid gap left by eyeBlink_L/R as a fraction of the neutral gap (conformed
            template; mean of both eyes), as transferred and (``closed``) after the pipeline's
            lid-closure correction;
- times: per shape after the factorisation, and the movement map's construction (whole
  target; ``benchmarks/transfer.py --timing`` measures 55 shapes onto a 50k target).

Expression scale: every method scales the expressions with the face by default
(``expression_scale="face"``). ``*-abs`` variants use ``"absolute"`` with the case's units
given (the case's unit factor: expressions keep the source's physical size). For this ground
truth "absolute" is the ground truth's own assumption (ICT-FaceKit adds the same expression,
in cm, to every identity), so it is exact where the default is off by the face's size
difference (faces C and E): it is not the default's accuracy, and it needs the units, which a
user's scan rarely states.

Head frame: every method first moves the source into the target's frame with the similarity
of the two neutrals. The ground truth adds ICT's expressions in ICT's own head frame, and an
identity's shape tilts that fit by degrees (the last table: the angle between the similarity's
rotation and the case's true one, and their scale ratio). ``oracle-frame`` is not a method: the
source deviations carried by the case's true linear map, which no input gives; what is left of
its error is correspondence and mapping.

Correspondence is perfect (the true conformed template) unless ``--registration`` runs the real
registration first (slower; what a user gets). Usage::

    python benchmarks/transfer.py [--quick] [--registration] [--methods copy,paper,...] [--cases a,b]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ground_truth as gt  # noqa: E402

from faceapp.core import quality  # noqa: E402
from faceapp.core.expression_rest import estimate_rest_expression, rest_template  # noqa: E402
from faceapp.core.folds import area_ratio_lookup, unfold_deviations  # noqa: E402
from faceapp.core.transfer import TransferOptions, prepare_transfer  # noqa: E402
from faceapp.io.template import load_template  # noqa: E402
from faceapp.pipeline.transfer import (NEAR_FOLDS, lid_closure, template_movement_map, unfold_shapes,  # noqa: E402
                                      unfold_target)

#: method label -> (transfer method, options); a "-abs" suffix adds the absolute expression scale
METHOD_VARIANTS = {
    "copy": ("copy", TransferOptions()),
    "paper": ("paper", TransferOptions()),
    "sumner": ("sumner", TransferOptions()),
    "localmap": ("localmap", TransferOptions()),
    "localmap-int": ("localmap", TransferOptions(localmap_integrate=True)),
    "localmap-l0.1": ("localmap", TransferOptions(localmap_regularization=0.1)),
    "localmap-l1": ("localmap", TransferOptions(localmap_regularization=1.0)),
    "localmap-l100": ("localmap", TransferOptions(localmap_regularization=100.0)),
}
METHOD_VARIANTS.update({f"{label}-abs": value for label, value in list(METHOD_VARIANTS.items())})
#: not a method: the source deviations carried by the case's *true* linear map (its rotation, unit
#: scale and stretch), which no input gives; what copying would score if the target's head frame
#: and expression size were known exactly (the rest is correspondence and mapping error)
ORACLE = "oracle-frame"
DEFAULT_METHODS = ("copy", "paper", "sumner", "localmap", "localmap-int", "copy-abs", "localmap-abs", ORACLE)


def expression_scale_of(label: str, case_name: str):
    """None ("face") or, for a "-abs" label, the case's source-to-target unit factor."""
    return float(gt.ALL_CASES[case_name][3]) if label.endswith("-abs") else None
GROUPS = {"ict": "ICT GT meshes", "points": "noisy point clouds", "stretched": "stretched faces",
          "posed": "faces not neutral"}
NARROW_TRIANGLES = 13120    # the ICT narrow face (the template's coverage) in the fan triangulation
FACE_MATCH = 0.01           # a target point within this fraction of the face size of the ICT face


def group_of(name: str) -> str:
    if gt.is_posed(name):
        return "posed"
    if name.startswith("stretch"):
        return "stretched"
    if name.startswith("points"):
        return "points"
    return "ict"


def relative_errors(predicted, truth):
    """Per shape (s,): relative error, p95 and p99 of |error| / largest true displacement."""
    error = np.linalg.norm(predicted - truth, axis=-1)
    size = np.linalg.norm(truth, axis=-1)
    largest = np.maximum(size.max(axis=-1), 1e-300)
    rel = error.mean(axis=-1) / np.maximum(size.mean(axis=-1), 1e-300)
    return rel, np.percentile(error, 95, axis=-1) / largest, np.percentile(error, 99, axis=-1) / largest


class Truth:
    """True deviations of a case on the template and on the target's face points."""

    def __init__(self, case, template, source_deviations, ict_deviations):
        from faceapp.core.correspondence import SurfaceIndex

        linear = case.transform[:3, :3]
        self.linear = linear
        self.template = source_deviations @ linear.T                        # (s, n, 3)
        face_name = gt.ALL_CASES[case.name][0]
        identity = gt.face(face_name).vertices
        tris = ict_head_triangles()
        points = (case.mesh.vertices - case.transform[:3, 3]) @ np.linalg.inv(linear).T
        index = SurfaceIndex(identity[:gt.ICT_HEAD_VERTICES], tris)
        match = index.closest(points)
        size_ict = case.face_size / float(np.cbrt(abs(np.linalg.det(linear))))
        self.face = np.flatnonzero((match.triangles < NARROW_TRIANGLES) & (match.distances < FACE_MATCH * size_ict))
        corners = tris[match.triangles[self.face]]
        self.target = np.einsum("mk,smkd->smd", match.barycentric[self.face], ict_deviations[:, corners]) @ linear.T


def ict_head_triangles() -> np.ndarray:
    """(t, 3) int: fan triangulation of the ICT face + head-and-neck polygons (the ground truth's
    head part; its first rows are the narrow face the template covers)."""
    from faceapp.core.mesh import Mesh

    neutral, _ = gt.ict_model()
    offsets = neutral.face_offsets[:gt.ICT_HEAD_FACES + 1]
    head = Mesh(neutral.vertices[:gt.ICT_HEAD_VERTICES], neutral.face_vertices[:offsets[-1]], offsets)
    return head.triangles


def ict_shape_deviations(shape_names) -> np.ndarray:
    """(s, 26719, 3) float: the ICT shapes minus the neutral, in the template's shape order."""
    folder = gt.shared_data_dir() / "ict-facekit" / "FaceXModel"
    neutral, _ = gt.ict_model()

    def positions(name):
        with open(folder / f"{name}.obj", "rb") as handle:
            lines = [line[2:] for line in handle if line.startswith(b"v ")]
        return np.array(b" ".join(lines).split(), dtype=np.float64).reshape(-1, 3)

    return np.stack([positions(n) - neutral.vertices for n in shape_names])


def blink_remaining(conformed, deviations, level, shape_names) -> float:
    """Mean over both eyes of the lid gap left by the blink, as a fraction of the neutral gap."""
    from faceapp.core.mapping import opening_regions

    regions = opening_regions(np.asarray(level.neutral), level.triangles, level.opening_sides, 0.5)
    out = []
    for eye, shape in (("eye_L", "eyeBlink_L"), ("eye_R", "eyeBlink_R")):
        upper, lower = regions[f"{eye}_upper"], regions[f"{eye}_lower"]
        side = np.asarray(level.opening_sides[f"{eye}_upper"])
        corners = [side[0], side[-1]]
        before = quality.opening_gap(conformed, level.triangles, upper, lower, corners)
        after = quality.opening_gap(conformed + deviations[shape_names.index(shape)], level.triangles, upper, lower,
                                    corners, reference=conformed)
        out.append(after / before)
    return float(np.mean(out))


def frame_error(source_neutral, conformed, linear) -> tuple[float, float]:
    """(degrees, ratio): angle between the rotation of the similarity ``source_neutral -> conformed``
    and the rotation of the case's true linear map (3, 3), and the ratio of their scales."""
    from faceapp.core.rigid import similarity_from_points

    similarity = similarity_from_points(source_neutral, conformed)
    u, singular, vt = np.linalg.svd(linear)
    cosine = (np.trace(np.asarray(similarity.rotation) @ (u @ vt).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))), similarity.scale / float(np.cbrt(np.prod(singular)))


def conformed_of(case, template, registration: bool) -> tuple[np.ndarray, float, object]:
    """(conformed dense template, registration seconds, the target's own expression the template
    was posed with: the registration's, or with the true positions what it would read off the
    landmarks)."""
    if not registration:
        return case.true_positions["dense"], 0.0, estimate_rest_expression(template.coarse, case.landmarks)
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.pipeline.register import run_registration

    landmarks = LandmarkSet(tuple(template.landmark_names), case.landmarks)
    started = time.perf_counter()
    result = run_registration(case.mesh, landmarks, None, template).result
    return result.dense, time.perf_counter() - started, result.rest_expression


def timing(template, methods, case_name: str = "remesh50k_C", repeats: int = 3) -> int:
    """Wall and CPU seconds of everything after registration, 55 shapes onto a 50k target."""
    level = template.dense
    case = gt.make_case(case_name, template)
    mesh = case.mesh
    mesh.vertex_normal_estimate, mesh.components, mesh.edges                 # the target's own, once
    conformed = case.true_positions["dense"]
    source = np.asarray(level.deviations, dtype=np.float64)
    names = tuple(level.shape_names)
    print(f"{case_name}: {mesh.n_vertices} target vertices, {len(source)} shapes; best of {repeats}; unfold: "
          "the template's and the target's (faceapp.pipeline.transfer.unfold_shapes, unfold_target)")
    print(f"{'method':14s} {'transfer s':>10s} {'unfold s':>9s} {'mapping s':>10s} {'total s':>8s} {'cpu s':>7s} "
          f"{'map s/Mv':>9s}")
    for label in (m for m in methods if m != ORACLE):                       # the oracle is no method to time
        method, options = METHOD_VARIANTS[label]
        best = None
        for _ in range(repeats):
            c0, w0 = time.process_time(), time.perf_counter()
            deltas = prepare_transfer(method, level.neutral, conformed, level.triangles, level.rim, options).apply(source)
            wu = time.perf_counter()
            deltas, _ = unfold_shapes(deltas, names, conformed, template, source)      # as the pipeline does
            w1 = time.perf_counter()
            movement = template_movement_map(mesh, conformed, template, face_size=case.face_size)
            mapped = movement.apply(deltas, dtype=np.float32)
            w2 = time.perf_counter()
            unfold_target(mesh, mapped, movement, conformed, deltas, level.triangles, names)
            w3, c3 = time.perf_counter(), time.process_time()
            run = (wu - w0, w1 - wu + w3 - w2, w2 - w1, w3 - w0, c3 - c0)
            best = run if best is None or run[3] < best[3] else best
        print(f"{label:14s} {best[0]:10.3f} {best[1]:9.3f} {best[2]:10.3f} {best[3]:8.3f} {best[4]:7.2f} "
              f"{best[2] / mesh.n_vertices * 1e6:9.1f}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick subset of cases")
    parser.add_argument("--registration", action="store_true", help="through the real registration")
    parser.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                        help=f"comma separated among {', '.join(METHOD_VARIANTS)}, {ORACLE}")
    parser.add_argument("--cases", default=None, help="comma separated case names (default all)")
    parser.add_argument("--timing", action="store_true",
                        help="only time 55 shapes transferred and mapped onto the 50k-vertex case (best of 3)")
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    template = load_template()
    if args.timing:
        return timing(template, methods)
    level = template.dense
    names = list(level.shape_names)
    source = np.asarray(level.deviations, dtype=np.float64)
    ict = ict_shape_deviations(names)
    source_ratios = area_ratio_lookup(level.neutral, source, level.triangles, NEAR_FOLDS)
    case_names = args.cases.split(",") if args.cases else gt.case_names(args.quick, posed=not args.quick)
    rows, frames = [], {}
    print(f"{'case':24s} {'method':14s} {'rel tpl':>8s} {'rel map':>8s} {'p95 map':>8s} {'p99 map':>8s} "
          f"{'rel unf':>8s} {'folds tpl':>9s} {'folds tgt':>9s} {'blink':>6s} {'closed':>6s} {'ms/shape':>9s} "
          f"{'map s':>7s} {'verts':>7s}",
          flush=True)
    for case_name in case_names:
        case = gt.make_case(case_name, template)
        truth = Truth(case, template, source, ict)
        conformed, reg_seconds, rest = conformed_of(case, template, args.registration)
        source_neutral = rest_template(template, rest).dense.neutral   # the pipeline's source (posed faces)
        started = time.perf_counter()
        movement = template_movement_map(case.mesh, conformed, template, face_size=case.face_size)
        map_seconds = time.perf_counter() - started
        frames[case_name] = frame_error(source_neutral, conformed, case.transform[:3, :3])
        for label in methods:
            t0 = time.perf_counter()
            if label == ORACLE:
                deviations = truth.template.copy()
            else:
                method, options = METHOD_VARIANTS[label]
                transfer = prepare_transfer(method, source_neutral, conformed, level.triangles, level.rim, options,
                                            expression_scale_of(label, case_name))
                t0 = time.perf_counter()
                deviations = transfer.apply(source)
            per_shape = (time.perf_counter() - t0) / len(names)
            rel_tpl = relative_errors(deviations, truth.template)[0]
            mapped = movement.apply(deviations)[:, truth.face]
            rel_map, p95, p99 = relative_errors(mapped, truth.target)
            unfolded, folds = unfold_deviations(conformed, deviations, level.triangles, source_ratios)
            mapped_unfolded = movement.apply(unfolded)
            target_folds = {"triangles": 0, "remaining": 0}
            if not case.mesh.is_points:
                mapped_unfolded, target_folds = unfold_target(case.mesh, mapped_unfolded, movement, conformed,
                                                              unfolded, level.triangles, names)
            rel_unf = relative_errors(mapped_unfolded[:, truth.face], truth.target)[0]
            blink = blink_remaining(conformed, deviations, level, names)
            closed = deviations.copy()
            lid_closure(closed, names, conformed, template, case.face_size)
            blink_closed = blink_remaining(conformed, closed, level, names)
            row = {"case": case_name, "group": group_of(case_name), "method": label, "rel_tpl": rel_tpl.mean(),
                   "rel_map": rel_map.mean(), "p95": p95.mean(), "p99": p99.mean(), "p99_max": p99.max(),
                   "rel_unf": rel_unf.mean(), "folds": int(folds["before"].sum()),
                   "folds_after": int(folds["after"].sum()), "target_folds": target_folds["triangles"],
                   "target_folds_after": target_folds["remaining"],
                   "blink": blink, "blink_closed": blink_closed, "per_shape": per_shape,
                   "map_s": map_seconds, "vertices": case.mesh.n_vertices, "registration_s": reg_seconds}
            rows.append(row)
            print(f"{case_name:24s} {label:14s} {row['rel_tpl']:8.4f} {row['rel_map']:8.4f} {row['p95']:8.4f} "
                  f"{row['p99']:8.4f} {row['rel_unf']:8.4f} {row['folds']:4d}>{row['folds_after']:<4d} "
                  f"{row['target_folds']:4d}>{row['target_folds_after']:<4d} "
                  f"{blink:6.3f} {blink_closed:6.3f} {1000 * per_shape:9.2f} {map_seconds:7.2f} "
                  f"{case.mesh.n_vertices:7d}", flush=True)
    print()
    print("summary (mean over the cases of each group; rel = relative error of the mapped target)")
    print(f"{'group':20s} {'method':14s} {'rel tpl':>8s} {'rel map':>8s} {'p99 map':>8s} {'p99 worst':>9s} "
          f"{'rel unf':>8s} {'folds tpl':>11s} {'folds tgt':>11s} {'blink':>6s} {'closed':>6s}")
    for group, title in GROUPS.items():
        for label in methods:
            sel = [r for r in rows if r["group"] == group and r["method"] == label]
            if not sel:
                continue
            mean = {k: float(np.mean([r[k] for r in sel]))
                    for k in ("rel_tpl", "rel_map", "p99", "rel_unf", "blink", "blink_closed")}
            worst = max(r["p99_max"] for r in sel)
            folds = f"{sum(r['folds'] for r in sel)}>{sum(r['folds_after'] for r in sel)}"
            target_folds = f"{sum(r['target_folds'] for r in sel)}>{sum(r['target_folds_after'] for r in sel)}"
            print(f"{title:20s} {label:14s} {mean['rel_tpl']:8.4f} {mean['rel_map']:8.4f} {mean['p99']:8.4f} "
                  f"{worst:9.4f} {mean['rel_unf']:8.4f} {folds:>11s} {target_folds:>11s} {mean['blink']:6.3f} "
                  f"{mean['blink_closed']:6.3f}")
    faces = sorted({gt.ALL_CASES[r["case"]][0] for r in rows})
    print()
    print("by identity (mean rel map over its cases; faces C and E are 10% smaller / 14% larger than the "
          "template,\nand the ground truth keeps ICT's expressions at their size in cm: '-abs' is that assumption)")
    print(f"{'method':14s} " + " ".join(f"{face:>7s}" for face in faces))
    for label in methods:
        cells = []
        for face in faces:
            sel = [r["rel_map"] for r in rows if r["method"] == label and gt.ALL_CASES[r["case"]][0] == face]
            cells.append(f"{np.mean(sel):7.4f}" if sel else f"{'-':>7s}")
        print(f"{label:14s} " + " ".join(cells))
    print()
    print("head frame: the transfer's similarity (source neutral -> conformed template) against the case's "
          "true rotation and size")
    for case_name, (degrees, scale) in frames.items():
        print(f"{case_name:24s} rotation off by {degrees:5.2f} deg, size ratio {scale:6.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
