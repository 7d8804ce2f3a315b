"""Benchmark of the automatic landmark proposal (issue 7): error, confidence, time per target.

    python benchmarks/landmarks.py            # ICT ground-truth cases (+ held-out) + every shared target
    python benchmarks/landmarks.py --quick    # the quick ground-truth subset only
    python benchmarks/landmarks.py --cases remesh20k_B points_A --no-targets
    python benchmarks/landmarks.py --fit      # + registration with the proposal vs the truth
    python benchmarks/landmarks.py --path detector   # the detector alone (no fit check)
    python benchmarks/landmarks.py --path geometry   # the geometric fallback alone (no detector)

Ground truth: the registration benchmark's ICT identity cases (``benchmarks/ground_truth.py``:
re-meshed heads, noisy point clouds with outliers, other units, orientations, stretches),
whose true 44 landmarks are the identity's vertices at the template's ICT landmark vertices;
plus two partial clouds made here (the front half of a face only, and a face seen from one
side); then (unless ``--no-heldout`` or ``--quick``) the 12 held-out identities' cases, on which no
default was chosen, summed up as their own group; and every shared target with a hand-checked
landmark file ``tests/data/landmarks/<folder>.json``.

Errors are distances to the true landmark as a fraction of the face size (the diagonal of
the true 44 landmarks' bounding box). "flag-miss" counts landmarks worse than 10% of the face
size whose confidence is not below 0.5 (the goal is zero). "path" counts the landmarks' sources
(d: detector, d+f: detector+fit, f: fit); "fit score" is the template fit's
:func:`faceapp.core.landmark_fit.fit_score` (x100; lower is a closer, less deformed fit). Times are the whole proposal (rendering, detection,
back-projection, the template fit; the target loaded, its closest-point index built inside),
measured after one warm-up proposal so the one-off EGL/model start-up (reported separately)
is not in them.

``--fit`` registers the template (``faceapp.pipeline.register.register_target``, default
options) with the proposed landmarks and with the true / hand-placed ones: on ground truth the
correspondence error (dense template vertex to its true position), on the shared targets the
fit error (mean distance of the conformed template to the target), both as fractions of the
*true* face size so the two runs compare; goal: auto within 10% of true.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from faceapp import shared_data_dir  # noqa: E402

TARGETS = {  # folder -> file, kind ("human" or "stylised": the goals differ)
    "old-man-max": ("decimated-max.obj", "human"),
    "demosthenes": ("demosthenes-low-res.obj", "human"),
    "nefertiti": ("nefertiti.obj", "human"),
    "male-head": ("face.obj", "human"),
    "walt-head": ("WaltHead.obj", "human"),
    "brucewick": ("brucewick.obj", "stylised"),
    "suzanne": ("suzanne.obj", "stylised"),
    "mediapipe-canonical": ("canonical_face_model.obj", "human"),
}
FLAG = 0.5
BAD = 0.10
PATHS = {"auto": {}, "detector": {"check": False}, "geometry": {"detector": False}}


def _true_landmarks_from_file(path: Path, names) -> np.ndarray | None:
    from faceapp.io.landmarks import read_landmarks

    landmark_set = read_landmarks(path)
    if landmark_set.missing(names):
        return None
    return landmark_set.as_array(names)


def partial_cloud_cases(template):
    """Two partial point clouds of ground-truth faces: the front half (everything behind the
    ears cut away) of face B, and face D seen from 50 degrees to its right (points whose normal
    faces that way), 20k points each with 0.2% noise."""
    import ground_truth

    from faceapp.core.geometry import vertex_normals
    from faceapp.core.mesh import Mesh

    out = []
    for name, face_name, keep in (("partial_front_B", "B", "front"), ("partial_side_D", "D", "side")):
        identity = ground_truth.face(face_name)
        head = ground_truth._head_mesh(identity.vertices)
        truth = identity.vertices[np.asarray(template.landmark_ict_vertices)]
        size = float(np.linalg.norm(truth.max(axis=0) - truth.min(axis=0)))
        rng = np.random.default_rng(len(name))
        tris = head.vertices[head.triangles]
        area = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
        which = rng.choice(len(tris), 80_000, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(len(which))), rng.random(len(which))
        bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
        points = np.einsum("mk,mkd->md", bary, tris[which])
        normals = vertex_normals(head.vertices, head.triangles)[head.triangles[which]]
        normal = np.einsum("mk,mkd->md", bary, normals)
        if keep == "front":
            chosen = points[:, 2] > truth[:, 2].min() - 0.15 * size
        else:
            view = np.array([-np.sin(np.radians(50)), 0.0, np.cos(np.radians(50))])
            chosen = normal @ view > 0.2
        points = points[chosen][:20_000] + rng.normal(0, 0.002 * size, (min(20_000, int(chosen.sum())), 3))
        out.append(SimpleNamespace(name=name, kind="points", mesh=Mesh.points(points), true_landmarks=truth,
                                   face_size=size, description=f"partial cloud ({keep}), {len(points)} points",
                                   true_positions=None))
    return out


def _row(name, kind, errors, proposal):
    confidence = proposal.confidence
    counts = {}
    for source in proposal.sources:
        counts[source] = counts.get(source, 0) + 1
    path = " ".join(f"{ {'detector': 'd', 'detector+fit': 'd+f', 'fit': 'f'}.get(k, k)}:{v}"
                    for k, v in sorted(counts.items()))
    views = proposal.detection.views if proposal.detection is not None else 0
    flagged = int(np.count_nonzero(confidence < FLAG))
    head = f"{name:22s} {kind:8s} "
    score = f"{100 * proposal.fit.score:5.2f}" if proposal.fit is not None else f"{'-':>5s}"
    tail = f"{flagged:5d} {np.median(confidence):5.2f} {proposal.seconds:5.2f} {views:5d} {score}  {path}"
    if errors is None:
        return head + f"{'-':>6s} {'-':>6s} {'-':>6s} {'-':>5s} " + tail
    miss = int(np.count_nonzero((errors > BAD) & (confidence >= FLAG)))
    return head + (f"{100 * np.median(errors):5.2f}% {100 * np.percentile(errors, 95):5.2f}% "
                   f"{100 * errors.max():5.2f}% {miss:5d} ") + tail


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick ground-truth subset")
    parser.add_argument("--cases", nargs="*", help="ground-truth case names (and partial_front_B, partial_side_D)")
    parser.add_argument("--targets", nargs="*", help="shared target folders (default: all)")
    parser.add_argument("--no-targets", action="store_true", help="skip the shared targets")
    parser.add_argument("--no-cases", action="store_true", help="skip the ground-truth cases")
    parser.add_argument("--no-heldout", action="store_true", help="skip the held-out identities' cases")
    parser.add_argument("--path", choices=tuple(PATHS), default="auto",
                        help="auto (detector + fit check + fallback, the default), detector (no fit), "
                             "geometry (the fallback alone)")
    parser.add_argument("--per-landmark", action="store_true", help="print the worst landmarks of each case")
    parser.add_argument("--fit", action="store_true",
                        help="also register with the proposed and with the true landmarks and compare")
    args = parser.parse_args(argv)

    from faceapp.io.meshes import load_mesh
    from faceapp.io.template import load_template
    from faceapp.pipeline.propose import propose_landmarks

    template = load_template()
    names = tuple(template.landmark_names)
    options = PATHS[args.path]
    start = time.perf_counter()
    warm = load_mesh(shared_data_dir() / "targets" / "mediapipe-canonical" / "canonical_face_model.obj").mesh
    propose_landmarks(warm, template=template)
    print(f"start-up (models + first off-screen context + a first proposal): {time.perf_counter() - start:.2f} s")
    print(f"path: {args.path}")
    print(f"{'target':22s} {'kind':8s} {'median':>6s} {'p95':>6s} {'max':>6s} {'flag-':>5s} {'flag-':>5s} "
          f"{'conf':>5s} {'time':>5s} {'views':>5s} {'fit':>5s}  path")
    print(f"{'':22s} {'':8s} {'':>6s} {'':>6s} {'':>6s} {'miss':>5s} {'ged':>5s} {'med':>5s} {'s':>5s} {'':>5s} {'score':>5s}")
    worst_lines, fit_lines = [], []
    summary: dict[str, list] = {"human": [], "held-out": [], "stylised": []}
    times = []
    misses = 0

    def record(name, kind, group, mesh, truth, size):
        nonlocal misses
        try:
            proposal = propose_landmarks(mesh, template=template, **options)
        except Exception as error:  # noqa: BLE001 - a benchmark reports every failure
            print(f"{name:22s} {kind:8s} FAILED {type(error).__name__}: {error}")
            return None
        times.append(proposal.seconds)
        if truth is None:
            print(_row(name, kind, None, proposal) + "  (no hand-checked file)")
            return None
        errors = np.linalg.norm(proposal.positions - truth, axis=1) / size
        summary[group].append(errors)
        misses += int(np.count_nonzero((errors > BAD) & (proposal.confidence >= FLAG)))
        print(_row(name, kind, errors, proposal), flush=True)
        worst = np.argsort(-errors)[:3]
        worst_lines.append(f"{name}: " + ", ".join(
            f"{names[i]} {100 * errors[i]:.1f}% (conf {proposal.confidence[i]:.2f}, {proposal.sources[i]})"
            for i in worst))
        return proposal

    if not args.no_cases:
        import ground_truth

        wanted = args.cases
        everything = ground_truth.case_names(args.quick, heldout=not (args.quick or args.no_heldout))
        gt_names = [n for n in (wanted or everything) if n in ground_truth.ALL_CASES]
        for case in ground_truth.cases(template=template, names=gt_names):
            group = "held-out" if ground_truth.is_heldout(case.name) else "human"
            proposal = record(case.name, case.kind, group, case.mesh, case.true_landmarks, case.face_size)
            if proposal is not None and args.fit:
                line, ratios = _correspondence_line(case, template, proposal)
                prefix = "heldout_" if group == "held-out" else ""
                fit_lines.append((line, {prefix + key: value for key, value in ratios.items()}))
        if not args.quick:
            for case in partial_cloud_cases(template):
                if wanted and case.name not in wanted:
                    continue
                record(case.name, case.kind, "human", case.mesh, case.true_landmarks, case.face_size)

    if not args.no_targets:
        for folder, (file_name, kind) in TARGETS.items():
            if args.targets and folder not in args.targets:
                continue
            path = shared_data_dir() / "targets" / folder / file_name
            if not path.exists():
                continue
            mesh = load_mesh(path).mesh
            truth_path = ROOT / "tests" / "data" / "landmarks" / f"{folder}.json"
            truth = _true_landmarks_from_file(truth_path, names) if truth_path.exists() else None
            size = None if truth is None else float(np.linalg.norm(truth.max(axis=0) - truth.min(axis=0)))
            proposal = record(folder, kind, kind, mesh, truth, size)
            if proposal is not None and args.fit:
                fit_lines.append(_fit_error_line(folder, mesh, template, proposal, truth_path, size))

    print()
    for kind, goal in (("human", 0.02), ("held-out", 0.02), ("stylised", 0.05)):
        if summary[kind]:
            medians = [float(np.median(e)) for e in summary[kind]]
            print(f"{kind}: median of medians {100 * np.median(medians):.2f}% (goal <= {100 * goal:.0f}%), "
                  f"worst median {100 * max(medians):.2f}%, worst max {100 * max(e.max() for e in summary[kind]):.2f}%")
    print(f"landmarks worse than {100 * BAD:.0f}% and not flagged: {misses} (goal 0)")
    if times:
        print(f"time per target: median {np.median(times):.2f} s, max {max(times):.2f} s (goal <= 5 s)")
    if args.per_landmark:
        print("\nworst landmarks:")
        print("\n".join(worst_lines))
    if fit_lines:
        print("\nregistration (register_target, default options) with the proposal vs the true/hand-placed "
              "landmarks, % of the true face size; goal: auto within 10% of true (ratio <= 1.10)")
        print("\n".join(line for line, _ in fit_lines))
        for label, key in (("ground truth, correspondence", "correspondence"), ("ground truth, fit error", "gt_fit"),
                           ("held-out, correspondence", "heldout_correspondence"),
                           ("held-out, fit error", "heldout_gt_fit"), ("shared targets, fit error", "fit")):
            ratios = [r[key] for _, r in fit_lines if key in r]
            if ratios:
                print(f"ratio auto/true, {label}: median {np.median(ratios):.2f}, max {max(ratios):.2f}, "
                      f"{sum(r <= 1.10 for r in ratios)} of {len(ratios)} within 1.10")
    return 0


def _registration(target, landmarks, template):
    from faceapp.pipeline.register import run_registration

    return run_registration(target, landmarks, template=template)


def _fit_error(registration, true_size: float) -> tuple[float, float]:
    """(mean, p95) surface fit error of a registration as fractions of the true face size."""
    reg = registration.report["registration"]
    scale = reg["face_size"] / true_size
    return reg["fit_error"]["mean"] * scale, reg["fit_error"]["p95"] * scale


def _correspondence_line(case, template, proposal) -> tuple[str, dict]:
    """Ground truth: the correspondence error (dense vertex to its true position) and the surface
    fit error with both landmark sets; (table line, {"correspondence", "gt_fit"}: ratios auto / true)."""
    from faceapp.core import metrics
    from faceapp.core.landmarks import LandmarkSet

    corr, fit = {}, {}
    for label, landmarks in (("auto", proposal.landmark_set()),
                             ("true", LandmarkSet(names=proposal.names, positions=case.true_landmarks))):
        registration = _registration(case.mesh, landmarks, template)
        corr[label] = metrics.error_summary(
            metrics.correspondence_errors(registration.result.dense, case.true_positions["dense"]), case.face_size)
        fit[label] = _fit_error(registration, case.face_size)
    ratios = {"correspondence": corr["auto"]["mean"] / corr["true"]["mean"], "gt_fit": fit["auto"][0] / fit["true"][0]}
    return (f"{case.name:22s} correspondence auto {100 * corr['auto']['mean']:.2f} / p95 "
            f"{100 * corr['auto']['p95']:.2f}   true {100 * corr['true']['mean']:.2f} / p95 "
            f"{100 * corr['true']['p95']:.2f}   ratio {ratios['correspondence']:.2f}   fit error auto "
            f"{100 * fit['auto'][0]:.3f} true {100 * fit['true'][0]:.3f} ratio {ratios['gt_fit']:.2f}"), ratios


def _fit_error_line(folder, mesh, template, proposal, truth_path, size) -> tuple[str, dict]:
    """Shared target: the fit error (conformed template to the target) with both landmark sets;
    (table line, {"fit": ratio auto / hand})."""
    from faceapp.io.landmarks import read_landmarks

    out = {}
    for label, landmarks in (("auto", proposal.landmark_set()), ("hand", read_landmarks(truth_path))):
        registration = _registration(mesh, landmarks, template)
        reg = registration.report["registration"]
        out[label] = (*_fit_error(registration, size), reg["flipped_triangles"], reg["status"])
    ratio = out["auto"][0] / out["hand"][0]
    return (f"{folder:22s} fit error auto {100 * out['auto'][0]:.3f} / p95 {100 * out['auto'][1]:.2f} "
            f"({out['auto'][2]} flips, {out['auto'][3]})   hand {100 * out['hand'][0]:.3f} / p95 "
            f"{100 * out['hand'][1]:.2f} ({out['hand'][2]} flips, {out['hand'][3]})   ratio {ratio:.2f}"), {"fit": ratio}


if __name__ == "__main__":
    raise SystemExit(main())
