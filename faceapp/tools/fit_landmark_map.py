"""Fit the detector -> template landmark map (``resources/detector/landmark_map.json``).

    python -m faceapp.tools.fit_landmark_map            # rewrite the map
    python -m faceapp.tools.fit_landmark_map --check    # only report the errors
    python -m faceapp.tools.fit_landmark_map --figure docs/detector_landmark_map.png

The starting point is the documented MediaPipe <-> 68-point correspondence (one or two Face
Mesh points per Multi-PIE landmark; sources in the file). Measured on rendered ICT faces,
some of those points sit where the detector puts a *different* anatomical definition than
the template's (the template's brow points lie on the upper edge of the brow, about 3.5% of
the face size above Face Mesh's brow row; its chin and lower-lip points higher and further
forward). So each landmark is refined to the point of the detector's own mesh (a triangle of
``canonical_face_model.obj`` and barycentric weights, within two rings of the documented
point) that best reproduces the template landmark on training faces: new ICT identities
(neutral + seeded identity modes, seeds disjoint from the benchmark's), rendered and
detected with the same pipeline faceapp runs. The documented index is kept in the file
(``documented``) and the fitted combination is what runs (``mediapipe``/``weights``).
The benchmark (``benchmarks/landmarks.py``) measures the result on other faces.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

#: seeds of the training identities (benchmarks/ground_truth.py uses 11-15)
TRAINING_SEEDS = (101, 102, 103, 104, 105, 106, 107, 108)
TRAINING_STRENGTH = 1.2
ICT_HEAD_FACES = 11144
RINGS = 2


def training_faces(seeds=TRAINING_SEEDS, strength: float = TRAINING_STRENGTH):
    """Yield (Mesh, (44, 3) true landmarks) of ICT identities made from seeded mode weights."""
    from faceapp import shared_data_dir
    from faceapp.core.mesh import Mesh
    from faceapp.io.obj import parse_obj
    from faceapp.io.template import load_template

    folder = shared_data_dir() / "ict-facekit" / "FaceXModel"
    neutral, _ = parse_obj((folder / "generic_neutral_mesh.obj").read_text())
    modes = np.stack([parse_obj((folder / f"identity{k:03d}.obj").read_text())[0].vertices - neutral.vertices
                      for k in range(10)])
    template = load_template()
    fo = neutral.face_offsets
    for seed in seeds:
        rng = np.random.default_rng(seed)
        weights = np.clip(rng.normal(0.0, 1.0, len(modes)), -2.5, 2.5) * strength
        vertices = neutral.vertices + np.einsum("k,kvd->vd", weights, modes)
        head = Mesh(vertices, neutral.face_vertices[:fo[ICT_HEAD_FACES]], fo[:ICT_HEAD_FACES + 1])
        used = np.unique(head.face_vertices)
        remap = np.full(len(vertices), -1, np.int64)
        remap[used] = np.arange(len(used))
        head = Mesh(vertices[used], remap[head.face_vertices], head.face_offsets)
        yield head, vertices[np.asarray(template.landmark_ict_vertices)]


def _ring_points(triangles: np.ndarray, start, rings: int) -> set[int]:
    points = set(int(i) for i in start)
    for _ in range(rings):
        touching = np.any(np.isin(triangles, list(points)), axis=1)
        points |= set(int(i) for i in np.unique(triangles[touching]))
    return points


def _simplex_weights(corners: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Barycentric weights (3,) minimising sum_f |corners_f^T w - target_f|^2, clipped to the triangle.

    corners : (f, 3, 3) per face the triangle's three corner positions
    targets : (f, 3)
    """
    a = corners[:, 0] - corners[:, 2]
    b = corners[:, 1] - corners[:, 2]
    design = np.stack([a.reshape(-1), b.reshape(-1)], axis=1)
    rhs = (targets - corners[:, 2]).reshape(-1)
    uv, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    w = np.array([uv[0], uv[1], 1.0 - uv[0] - uv[1]])
    w = np.clip(w, 0.0, None)
    return w / w.sum()


def fit_entry(points: np.ndarray, truth: np.ndarray, sizes: np.ndarray, triangles: np.ndarray, documented):
    """The best (indices, weights, mean error) for one landmark.

    points : (f, 468, 3) detector points of the training faces
    truth  : (f, 3) the landmark on each face
    sizes  : (f,) face sizes (errors are fractions of them)
    """
    near = _ring_points(triangles, documented, RINGS)
    candidates = triangles[np.all(np.isin(triangles, list(near)), axis=1)]
    best = None
    for tri in candidates:
        corners = points[:, tri]                                   # (f, 3, 3)
        w = _simplex_weights(corners, truth)
        estimate = np.einsum("k,fkd->fd", w, corners)
        error = float(np.mean(np.linalg.norm(estimate - truth, axis=1) / sizes))
        if best is None or error < best[2]:
            best = (tri, w, error)
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="report errors, do not rewrite the map")
    parser.add_argument("--figure", metavar="PNG", help="only draw the current map on the canonical face")
    args = parser.parse_args(argv)
    if args.figure:
        map_figure(args.figure)
        return 0

    from faceapp.io.atomic import atomic_write_text
    from faceapp.io.detector import LANDMARK_MAP, detector_dir, load_canonical_face
    from faceapp.pipeline.propose import propose_landmarks

    path = detector_dir() / LANDMARK_MAP
    document = json.loads(path.read_text())
    entries = document["landmarks"]
    triangles = load_canonical_face().triangles
    points, truths = [], []
    for mesh, truth in training_faces():
        proposal = propose_landmarks(mesh)
        points.append(proposal.detection.positions)
        truths.append(truth)
        print(f"training face {len(points)}: {proposal.detection.log[-1]}", file=sys.stderr)
    points, truths = np.stack(points), np.stack(truths)
    sizes = np.linalg.norm(truths.max(axis=1) - truths.min(axis=1), axis=1)
    print(f"{'landmark':22s} {'documented':>10s} {'fitted':>8s}  points")
    for row, entry in enumerate(entries):
        documented = entry.get("documented", entry["mediapipe"])
        doc_w = np.full(len(documented), 1.0 / len(documented))
        doc_est = np.einsum("k,fkd->fd", doc_w, points[:, documented])
        doc_err = float(np.mean(np.linalg.norm(doc_est - truths[:, row], axis=1) / sizes))
        tri, w, err = fit_entry(points, truths[:, row], sizes, triangles, documented)
        keep = w > 1e-4
        print(f"{entry['name']:22s} {100 * doc_err:9.2f}% {100 * err:7.2f}%  {tri[keep].tolist()}")
        entry["documented"] = [int(i) for i in documented]
        entry["mediapipe"] = [int(i) for i in tri[keep]]
        entry["weights"] = [round(float(x), 4) for x in w[keep] / w[keep].sum()]
        entry["weights"][-1] = round(1.0 - sum(entry["weights"][:-1]), 4)
    if args.check:
        return 0
    document["fitted"] = {
        "how": "python -m faceapp.tools.fit_landmark_map: barycentric point of the detector mesh "
               "(within two rings of the documented point) closest on average to the template "
               "landmark over rendered ICT training identities",
        "training_seeds": list(TRAINING_SEEDS), "training_strength": TRAINING_STRENGTH,
    }
    atomic_write_text(path, format_landmark_map(document))
    print(f"wrote {path.name}")
    return 0


def map_figure(path, size: int = 720) -> None:
    """Draw the map on the detector's canonical face: documented points (red rings), fitted
    landmarks (green dots), with their names; a PNG for checking the correspondence by eye."""
    from PIL import Image, ImageDraw

    from faceapp.core.landmark_detection import OrthoView, frame_target, map_landmarks
    from faceapp.io.detector import load_canonical_face, load_landmark_map
    from faceapp.io.render_views import ViewRenderer

    canonical = load_canonical_face()
    landmark_map = load_landmark_map()
    document = json.loads((__import__("faceapp").resources_dir() / "detector" / "landmark_map.json").read_text())
    center, radius, framing = frame_target(canonical.vertices)
    view = OrthoView.looking(center, [0, 0, -1], [0, 1, 0], 2.1 * framing / size, size, 1.5 * radius)
    with ViewRenderer(canonical, size=size) as renderer:
        image, _ = renderer.render(view)
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    fitted = view.project(map_landmarks(canonical.vertices, landmark_map.indices, landmark_map.weights))
    for entry, point in zip(document["landmarks"], fitted):
        documented = view.project(canonical.vertices[entry["documented"]].mean(axis=0)[None])[0]
        x, y = documented[:2]
        draw.ellipse([x - 4, y - 4, x + 4, y + 4], outline=(220, 30, 30), width=2)
        x, y = point[:2]
        draw.line([documented[0], documented[1], x, y], fill=(250, 250, 60), width=1)
        draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=(20, 200, 60))
    draw.text((8, 8), "red: documented MediaPipe point   green: fitted landmark", fill=(255, 255, 255))
    picture.save(path)


def format_landmark_map(document: dict) -> str:
    """The map file text: header keys one per line, one landmark per line."""
    entries = document["landmarks"]
    head = {k: v for k, v in document.items() if k != "landmarks"}
    lines = [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in head.items()]
    body = ",\n".join(f"    {json.dumps(e)}" for e in entries)
    return "{\n" + "\n".join(lines) + '\n  "landmarks": [\n' + body + "\n  ]\n}\n"


if __name__ == "__main__":
    raise SystemExit(main())
