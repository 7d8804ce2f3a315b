"""Benchmark of the automatic landmark proposal (issue 7): error, confidence, time per target.

    python benchmarks/landmarks.py            # ICT ground-truth cases + every shared target
    python benchmarks/landmarks.py --quick    # the quick ground-truth subset only
    python benchmarks/landmarks.py --cases remesh20k_B points_A --no-targets

Ground truth: the registration benchmark's ICT identity cases (``benchmarks/ground_truth.py``:
re-meshed heads, noisy point clouds with outliers, other units, orientations, stretches),
whose true 44 landmarks are the identity's vertices at the template's ICT landmark vertices;
and every shared target with a hand-checked landmark file ``tests/data/landmarks/<folder>.json``
(targets without one are listed with their time and confidence only).

Errors are distances to the true landmark as a fraction of the face size (the diagonal of
the true 44 landmarks' bounding box). "flag-miss" counts landmarks worse than 10% of the face
size whose confidence is not below 0.5 (the goal is zero). Times are the proposal alone
(rendering, detection, back-projection; the target already loaded), measured after one
warm-up proposal so the one-off EGL/model start-up (reported separately) is not in them.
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


def _template_like():
    """The template when its resources exist, else a stand-in with the detector map's landmarks."""
    from faceapp.errors import TemplateError

    try:
        from faceapp.io.template import load_template

        return load_template()
    except (ImportError, TemplateError):
        from faceapp.io.detector import load_landmark_map

        landmark_map = load_landmark_map()
        empty = SimpleNamespace(name="coarse", ict_triangles=np.zeros(0, np.int64), ict_barycentric=np.zeros((0, 3)))
        dense = SimpleNamespace(name="dense", ict_triangles=np.zeros(0, np.int64), ict_barycentric=np.zeros((0, 3)))
        return SimpleNamespace(landmark_ict_vertices=landmark_map.ict_vertices, landmark_names=landmark_map.names,
                               coarse=empty, dense=dense)


def _true_landmarks_from_file(path: Path, names) -> np.ndarray | None:
    try:
        from faceapp.io.landmarks import read_landmarks
    except ImportError:
        return None
    landmark_set = read_landmarks(path)
    lookup = {n: i for i, n in enumerate(landmark_set.names)}
    if not all(n in lookup for n in names):
        return None
    return np.asarray(landmark_set.positions)[[lookup[n] for n in names]]


def _row(name, kind, errors, confidence, seconds, views, note=""):
    if errors is None:
        return (f"{name:28s} {kind:9s} {'-':>6s} {'-':>6s} {'-':>6s} {'-':>5s} "
                f"{int(np.count_nonzero(confidence < FLAG)):5d} {np.median(confidence):6.2f} {seconds:6.2f} {views:5d}  {note}")
    miss = int(np.count_nonzero((errors > BAD) & (confidence >= FLAG)))
    flagged = int(np.count_nonzero(confidence < FLAG))
    return (f"{name:28s} {kind:9s} {100 * np.median(errors):5.2f}% {100 * np.percentile(errors, 95):5.2f}% "
            f"{100 * errors.max():5.2f}% {miss:5d} {flagged:5d} {np.median(confidence):6.2f} {seconds:6.2f} {views:5d}  {note}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick ground-truth subset")
    parser.add_argument("--cases", nargs="*", help="ground-truth case names")
    parser.add_argument("--no-targets", action="store_true", help="skip the shared targets")
    parser.add_argument("--no-cases", action="store_true", help="skip the ground-truth cases")
    parser.add_argument("--per-landmark", action="store_true", help="print the worst landmarks of each case")
    parser.add_argument("--fit", action="store_true",
                        help="also register the template with the proposed and with the true landmarks and "
                             "compare the correspondence error (ICT cases; slower)")
    args = parser.parse_args(argv)

    from faceapp.io.detector import load_face_landmarker
    from faceapp.io.meshes import load_mesh
    from faceapp.pipeline.propose import propose_landmarks

    template = _template_like()
    names = tuple(template.landmark_names)
    start = time.perf_counter()
    load_face_landmarker()
    warm = load_mesh(shared_data_dir() / "targets" / "mediapipe-canonical" / "canonical_face_model.obj").mesh
    propose_landmarks(warm)
    print(f"start-up (models + first off-screen context): {time.perf_counter() - start:.2f} s")
    header = (f"{'target':28s} {'kind':9s} {'median':>6s} {'p95':>6s} {'max':>6s} {'flag-':>5s} {'flag-':>5s} "
              f"{'conf':>6s} {'time':>6s} {'views':>5s}")
    print(header + "\n" + f"{'':28s} {'':9s} {'':>6s} {'':>6s} {'':>6s} {'miss':>5s} {'ged':>5s} {'median':>6s} {'s':>6s}")
    worst_lines = []
    fit_lines = []
    summary: dict[str, list] = {"human": [], "stylised": []}
    times = []

    if not args.no_cases:
        import ground_truth

        for case in ground_truth.cases(quick=args.quick, template=template, names=args.cases):
            try:
                proposal = propose_landmarks(case.mesh)
            except Exception as error:  # noqa: BLE001 - a benchmark reports every failure
                print(f"{case.name:28s} FAILED {type(error).__name__}: {error}")
                continue
            errors = np.linalg.norm(proposal.positions - case.true_landmarks, axis=1) / case.face_size
            times.append(proposal.seconds)
            summary["human"].append(errors)
            print(_row(case.name, case.kind, errors, proposal.confidence, proposal.seconds,
                       proposal.detection.views, case.description))
            worst = np.argsort(-errors)[:3]
            worst_lines.append(f"{case.name}: " + ", ".join(
                f"{names[i]} {100 * errors[i]:.1f}% (conf {proposal.confidence[i]:.2f})" for i in worst))
            if args.fit:
                fit_lines.append(_fit_comparison(case, template, proposal.positions))

    if not args.no_targets:
        for folder, (file_name, kind) in TARGETS.items():
            path = shared_data_dir() / "targets" / folder / file_name
            if not path.exists():
                continue
            mesh = load_mesh(path).mesh
            truth_path = ROOT / "tests" / "data" / "landmarks" / f"{folder}.json"
            truth = _true_landmarks_from_file(truth_path, names) if truth_path.exists() else None
            try:
                proposal = propose_landmarks(mesh)
            except Exception as error:  # noqa: BLE001
                print(f"{folder:28s} {kind:9s} FAILED {type(error).__name__}: {error}")
                continue
            times.append(proposal.seconds)
            if truth is None:
                print(_row(folder, kind, None, proposal.confidence, proposal.seconds, proposal.detection.views,
                           "no hand-checked landmark file"))
                continue
            size = float(np.linalg.norm(truth.max(axis=0) - truth.min(axis=0)))
            errors = np.linalg.norm(proposal.positions - truth, axis=1) / size
            summary[kind].append(errors)
            print(_row(folder, kind, errors, proposal.confidence, proposal.seconds, proposal.detection.views))
            worst = np.argsort(-errors)[:3]
            worst_lines.append(f"{folder}: " + ", ".join(
                f"{names[i]} {100 * errors[i]:.1f}% (conf {proposal.confidence[i]:.2f})" for i in worst))

    print()
    for kind, goal in (("human", 0.02), ("stylised", 0.05)):
        if summary[kind]:
            medians = [float(np.median(e)) for e in summary[kind]]
            print(f"{kind}: median of medians {100 * np.median(medians):.2f}% (goal <= {100 * goal:.0f}%), "
                  f"worst median {100 * max(medians):.2f}%")
    if times:
        print(f"time per target: median {np.median(times):.2f} s, max {max(times):.2f} s (goal <= 5 s)")
    if args.per_landmark:
        print("\nworst landmarks:")
        print("\n".join(worst_lines))
    if fit_lines:
        print("\nregistration with proposed vs true landmarks: correspondence error (dense template vertex "
              "to its true position), mean / p95, % of face size; goal: auto within 10% of true")
        print("\n".join(fit_lines))
    return 0


def _fit_comparison(case, template, proposed) -> str:
    """One line: the registration's correspondence error with the proposed and the true landmarks."""
    from faceapp.core import metrics
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.core.nonrigid import register

    index = SurfaceIndex.from_mesh(case.mesh)
    out = {}
    for label, landmarks in (("auto", proposed), ("true", case.true_landmarks)):
        result = register(index, landmarks, template)
        out[label] = metrics.error_summary(metrics.correspondence_errors(result.dense, case.true_positions["dense"]),
                                           case.face_size)
    ratio = out["auto"]["mean"] / out["true"]["mean"]
    return (f"{case.name:28s} auto {100 * out['auto']['mean']:.2f} / {100 * out['auto']['p95']:.2f}   "
            f"true {100 * out['true']['mean']:.2f} / {100 * out['true']['p95']:.2f}   auto/true mean {ratio:.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
