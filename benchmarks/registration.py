"""Registration benchmark: accuracy and speed on ground-truth faces, trimesh side by side, shared targets.

    python benchmarks/registration.py [--quick] [--cases a,b] [--no-trimesh] [--no-shared]
                                      [--no-heldout] [--no-posed] [--trimesh-cases a,b] [--repeat N]
                                      [--option key=value ...]

Prints one table. Rows:

- ``gt``: every ground-truth case of :mod:`ground_truth` (``--quick``: its quick subset), then
  (unless ``--no-heldout`` or ``--quick``) its 12 held-out identities, summed up as their own
  group: no default was chosen on them, so they show what a face not seen here gets; then
  (unless ``--no-posed`` or ``--quick``) 6 faces that are not neutral (``ground_truth.POSED_FACES``:
  parted lips, a jaw turned open, a smile, half-closed eyes), the "posed" group;
  correspondence error (conformed dense vertex vs its true position: mean, p95), surface fit
  error (template -> target: mean, p95, max), all as % of face size; flipped triangles (and
  those of the true positions: some ICT identities fold a triangle at a mouth corner);
  seconds for the surface index, rigid (+affine), coarse, dense and the total;
- ``amberg`` / ``sumner``: the same target, landmarks (barycentric on the dense template) and
  rigid start (faceapp's rigid stage: landmark similarity + scaled ICP) through
  ``trimesh.registration.nricp_amberg`` / ``nricp_sumner`` with their default schedules, face
  normals (``use_vertex_normals=False``: trimesh's interpolated normals turn NaN on slivers of the
  decimated targets and amberg's system becomes singular) and the distance threshold set to 10%
  of the face size; they take 5-60 s each, so only
  :data:`TRIMESH_CASES` (``--quick``: the first two) run, listed in the table. On these cases
  both faceapp and trimesh run ``--repeat`` times (default 5) and every time shown is the fastest
  run's: this machine's speed drifts by up to 50% within minutes, and the minimum is the
  usual estimate of what the code itself costs. The speed ratio is printed below the table;
- ``shared``: every shared target with a landmark file ``tests/data/landmarks/<folder>.json``
  (others are listed as skipped): fit error, flipped triangles, status and time.

``--option smoothness=membrane`` etc. override :class:`RegistrationOptions` fields (JSON values).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import ground_truth  # noqa: E402

from faceapp import shared_data_dir  # noqa: E402

TRIMESH_CASES = ("remesh5k_A", "stretch_y_A", "remesh20k_B", "points_A")
LANDMARK_FOLDER = ROOT / "tests" / "data" / "landmarks"


#: vertices at least this many edge rings from the template's outer rim make the "inner face"
#: (78% of the dense template): the rim's placement along the surface is what the p95 over every
#: vertex measures (ADR 0003, "What limits accuracy"), the inner p95 what the expressions feel
INNER_RINGS = 6


@functools.lru_cache(maxsize=2)
def _inner_vertices(level) -> np.ndarray:
    """(n,) bool: template vertices at least INNER_RINGS edge rings from the outer rim."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    tri = np.asarray(level.triangles)
    n = len(level.neutral)
    i = tri[:, [0, 1, 2]].ravel()
    j = tri[:, [1, 2, 0]].ravel()
    graph = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    rings = dijkstra(graph, directed=False, indices=np.asarray(level.rim), unweighted=True, min_only=True)
    return rings >= INNER_RINGS


def _correspondence(vertices, case, template) -> dict:
    """Correspondence summary (mean, p95, max, fractions of face size) plus "inner_p95"."""
    from faceapp.core import metrics

    errors = metrics.correspondence_errors(vertices, case.true_positions["dense"])
    summary = metrics.error_summary(errors, case.face_size)
    summary["inner_p95"] = float(np.percentile(errors[_inner_vertices(template.dense)], 95) / case.face_size)
    return summary


def _group(case) -> str:
    """The issue's goal group of a ground-truth case: "stretched", "clouds" or "meshes"."""
    if case.name.startswith("stretch"):
        return "stretched"
    if ground_truth.is_heldout(case.name):
        return "held-out"
    if ground_truth.is_posed(case.name):
        return "posed"
    return "clouds" if case.kind == "points" else "meshes"


def print_groups(rows) -> None:
    """Mean correspondence p95 (all vertices / inner face) of faceapp's rows per goal group."""
    goals = {"meshes": 1.0, "clouds": 2.0, "stretched": 2.0, "held-out": 1.0, "posed": 1.0}
    for group, goal in goals.items():
        corr = [r["corr"] for r in rows if r.get("group") == group and "corr" in r]
        if corr:
            p95 = [100 * c["p95"] for c in corr]
            inner = [100 * c["inner_p95"] for c in corr]
            goal_text = f"goal p95 <= {goal:.0f}" + (" (the meshes')" if group in ("held-out", "posed") else "")
            print(f"{group:9s} ({len(corr):2d} cases): corr p95 mean {np.mean(p95):.2f} ({min(p95):.2f}-{max(p95):.2f}), "
                  f"inner p95 mean {np.mean(inner):.2f} ({min(inner):.2f}-{max(inner):.2f}); {goal_text}")


def print_speed_ratios(rows) -> None:
    """trimesh's time over faceapp's on every case both ran (goal: 10x nricp_amberg)."""
    faceapp = {r["case"]: r for r in rows if r.get("method") == "faceapp" and r.get("kind") == "gt"}
    for method in ("amberg", "sumner"):
        parts = []
        for r in rows:
            mine = faceapp.get(r["case"])
            if r.get("method") == method and "corr" in r and mine is not None:
                better = mine["corr"]["p95"] <= r["corr"]["p95"] and mine["fit"]["mean"] <= r["fit"]["mean"]
                parts.append(f"{r['case']} {r['t_total'] / mine['t_total']:.1f}x"
                             + ("" if better else " (faceapp's error not lower)"))
        if parts:
            print(f"faster than nricp_{method}: " + ", ".join(parts) + (" (goal >= 10x)" if method == "amberg" else ""))


def _pct(x) -> str:
    return "-" if x is None or x != x else f"{100 * x:.2f}"


def run_faceapp(case, template, options, repeat: int = 1):
    """faceapp on one ground-truth case, timed ``repeat`` times: (row dict, RegistrationResult,
    SurfaceIndex) with the fastest run's times (the runs give the same result)."""
    from faceapp.core import metrics
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.core.nonrigid import register
    from faceapp.pipeline.register import template_to_target

    runs = []
    for _ in range(max(repeat, 1)):
        t0 = time.perf_counter()
        index = SurfaceIndex.from_mesh(case.mesh)
        t_index = time.perf_counter() - t0
        result = register(index, case.landmarks, template, options)
        runs.append((time.perf_counter() - t0, t_index, result.timings_s))
    total, t_index, t = min(runs, key=lambda run: run[0])
    corr = _correspondence(result.dense, case, template)
    errors, covered = template_to_target(result.dense, index)
    fit = metrics.error_summary(errors[covered], case.face_size)
    row = {"kind": "gt", "case": case.name, "method": "faceapp", "corr": corr, "fit": fit, "group": _group(case),
           "flipped": metrics.flipped_triangles(template.dense.neutral, result.dense, template.dense.triangles),
           "flipped_truth": metrics.flipped_triangles(template.dense.neutral, case.true_positions["dense"],
                                                      template.dense.triangles),
           "t_index": t_index, "t_rigid": t["rigid"] + t["affine"], "t_coarse": t["nonrigid_coarse"],
           "t_dense": t["nonrigid_dense"], "t_total": total}
    return row, result, index


def run_trimesh(case, template, result, index, method: str, repeat: int = 1):
    """trimesh's nricp_amberg / nricp_sumner from faceapp's rigid start (similarity), timed
    ``repeat`` times (the fastest run's time)."""
    import trimesh

    from faceapp.core import metrics
    from faceapp.pipeline.register import template_to_target

    level = template.dense
    start = result.similarity.apply(level.neutral)
    source = trimesh.Trimesh(start, level.triangles, process=False)
    target = case.mesh.vertices if case.mesh.is_points else case.mesh.to_trimesh()
    fn = trimesh.registration.nricp_amberg if method == "amberg" else trimesh.registration.nricp_sumner
    # point clouds: trimesh needs use_faces=False; meshes: its interpolated vertex normals turn
    # NaN on the decimated targets' slivers and make amberg's system singular, so face normals
    extra = {"use_faces": False} if case.mesh.is_points else {"use_vertex_normals": False}
    times = []
    for _ in range(max(repeat, 1)):
        t0 = time.perf_counter()
        try:
            vertices = fn(source, target, source_landmarks=(np.asarray(level.landmark_triangles),
                                                            np.asarray(level.landmark_barycentric)),
                          target_positions=case.landmarks, distance_threshold=0.1 * case.face_size, **extra)
        except Exception as error:  # noqa: BLE001 - a benchmark row records a competitor's failure
            return {"kind": method, "case": case.name, "method": method,
                    "error": f"{type(error).__name__}: {error}", "t_total": time.perf_counter() - t0}
        times.append(time.perf_counter() - t0)
    total = min(times)
    vertices = np.asarray(vertices, dtype=np.float64)
    corr = _correspondence(vertices, case, template)
    errors, covered = template_to_target(vertices, index)
    return {"kind": method, "case": case.name, "method": method, "corr": corr,
            "fit": metrics.error_summary(errors[covered], case.face_size),
            "flipped": metrics.flipped_triangles(level.neutral, vertices, level.triangles), "t_total": total}


def run_shared(template, options):
    """Rows for every shared target with a landmark file; and the names skipped."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.pipeline.register import run_registration

    rows, skipped = [], []
    targets = shared_data_dir() / "targets"
    for folder in sorted(p for p in targets.iterdir() if p.is_dir()):
        lm_path = LANDMARK_FOLDER / f"{folder.name}.json"
        meshes = sorted(f for f in folder.iterdir() if f.suffix.lower() in (".obj", ".ply", ".stl", ".off"))
        if not lm_path.exists() or not meshes:
            skipped.append(folder.name)
            continue
        t0 = time.perf_counter()
        loaded = load_mesh(meshes[0])
        landmarks = read_landmarks(lm_path, known_names=template.landmark_names)
        load = time.perf_counter() - t0
        try:
            reg = run_registration(loaded, landmarks, options, template, load_seconds=load)
        except Exception as error:  # noqa: BLE001
            rows.append({"kind": "shared", "case": folder.name, "method": "faceapp",
                         "error": f"{type(error).__name__}: {error}"})
            continue
        r = reg.report["registration"]
        t = reg.report["timings_s"]
        rows.append({"kind": "shared", "case": folder.name, "method": "faceapp", "fit": r["fit_error"],
                     "back": r["fit_error_target_to_template"], "flipped": r["flipped_triangles"], "status": r["status"], "t_index": t["index"],
                     "t_rigid": t["rigid"], "t_coarse": t["nonrigid_coarse"], "t_dense": t["nonrigid_dense"],
                     "t_total": t["index"] + t["rigid"] + t["nonrigid_coarse"] + t["nonrigid_dense"],
                     "vertices": loaded.mesh.n_vertices})
    return rows, skipped


def print_table(rows) -> None:
    head = (f"{'kind':7s} {'case':22s} {'method':8s} {'corr mean':>9s} {'corr p95':>8s} {'inner p95':>9s} {'fit mean':>8s} "
            f"{'fit p95':>7s} {'fit max':>7s} {'flip':>4s} {'true':>4s} {'index':>6s} {'rigid':>6s} {'coarse':>6s} "
            f"{'dense':>6s} {'total':>6s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        if "error" in r:
            print(f"{r['kind']:7s} {r['case']:22s} {r['method']:8s} failed after {r.get('t_total', 0):.1f} s: "
                  f"{r['error'][:80]}")
            continue
        corr = r.get("corr") or {}
        fit = r.get("fit") or {}

        def sec(key):
            return f"{r[key]:6.2f}" if key in r else f"{'-':>6s}"

        print(f"{r['kind']:7s} {r['case']:22s} {r['method']:8s} {_pct(corr.get('mean')):>9s} "
              f"{_pct(corr.get('p95')):>8s} {_pct(corr.get('inner_p95')):>9s} {_pct(fit.get('mean')):>8s} {_pct(fit.get('p95')):>7s} "
              f"{_pct(fit.get('max')):>7s} {r.get('flipped', '-'):>4} {r.get('flipped_truth', '-'):>4} {sec('t_index')} {sec('t_rigid')} "
              f"{sec('t_coarse')} {sec('t_dense')} {sec('t_total')}"
              + (f"  {r['status']}" if "status" in r else "")
              + (f"  target->template mean {_pct(r['back']['mean'])} p95 {_pct(r['back']['p95'])}" if r.get("back") else ""))
    print("errors in % of face size (diagonal of the 44 landmarks' bounding box); times in seconds; "
          "flip: flipped triangles of the result, true: of the true positions (some ICT identities fold one); "
          f"inner p95: over the template vertices at least {INNER_RINGS} edge rings from its outer rim; "
          "target->template: the target's vertices within the fit's reach, to the conformed template")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick subset of cases")
    parser.add_argument("--cases", help="comma-separated ground-truth case names")
    parser.add_argument("--trimesh-cases", help="comma-separated cases for nricp_amberg/nricp_sumner")
    parser.add_argument("--no-trimesh", action="store_true", help="skip trimesh's nricp_amberg/nricp_sumner")
    parser.add_argument("--no-shared", action="store_true", help="skip the shared targets")
    parser.add_argument("--no-heldout", action="store_true", help="skip the held-out identities' cases")
    parser.add_argument("--no-posed", action="store_true", help="skip the posed faces' cases")
    parser.add_argument("--repeat", type=int, default=5,
                        help="runs of faceapp and of trimesh on the trimesh cases; times are the fastest run's")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="override a RegistrationOptions field (JSON value)")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args(argv)

    from faceapp.core.nonrigid import RegistrationOptions
    from faceapp.io.template import load_template

    template = load_template()
    options = RegistrationOptions()
    for item in args.option:
        key, _, value = item.partition("=")
        options = replace(options, **{key: json.loads(value)})
    names = (args.cases.split(",") if args.cases
             else ground_truth.case_names(args.quick, heldout=not (args.quick or args.no_heldout),
                                          posed=not (args.quick or args.no_posed)))
    trimesh_cases = (args.trimesh_cases.split(",") if args.trimesh_cases
                     else TRIMESH_CASES[:2] if args.quick else TRIMESH_CASES)
    rows = []
    for name in names:
        case = ground_truth.make_case(name, template)
        compared = not args.no_trimesh and name in trimesh_cases
        repeat = args.repeat if compared else 1
        row, result, index = run_faceapp(case, template, options, repeat)
        rows.append(row)
        if compared:
            for method in ("amberg", "sumner"):
                rows.append(run_trimesh(case, template, result, index, method, repeat))
        print(f"... {name} done", file=sys.stderr, flush=True)
    skipped = []
    if not args.no_shared:
        shared_rows, skipped = run_shared(template, options)
        rows += shared_rows
    print_table(rows)
    print_groups(rows)
    if not args.no_trimesh:
        print(f"trimesh runs on: {', '.join(c for c in trimesh_cases if c in names) or 'none'} "
              f"(fastest of {args.repeat} runs each, faceapp's too)")
        print_speed_ratios(rows)
    if skipped:
        print(f"shared targets skipped (no tests/data/landmarks/<folder>.json): {', '.join(skipped)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
