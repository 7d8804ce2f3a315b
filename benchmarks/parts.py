"""Targets as real files come: with separate parts, vertices repeated along seams, mixed windings.

    python benchmarks/parts.py [--identities H0,H3,H7] [--no-auto]

Three tables, on held-out ICT identities (``benchmarks/ground_truth.py``), whose true positions
are known:

1. **Whole heads.** ICT's whole head has 56 parts: the skin, eyeballs, teeth, gums, tongue,
   lashes and the shells over the eyes, as a game character's or a scanned-and-rigged head's
   file has. Registration (``register_target``, default options) of the whole head and of
   its face-and-neck part alone, with the true and with the proposed landmarks: correspondence
   p95 (% of face size), the parts the fit left out, the time.
2. **Texture seams.** The face-and-neck part with its vertices repeated along seams (12
   islands, as a glTF exporter writes them; and as a triangle soup, every triangle with its own
   vertices), through registration and transfer with the true landmarks: how far the two copies of a seam vertex move apart in the worst shape, and how far
   each shape is from the one the unseamed part gets (% of face size).
3. **Windings.** The face-and-neck part with 30% of its triangles, its left half, or all of
   them wound the other way: correspondence p95 and how far each shape is from the one the
   consistently wound part gets. A vertex exactly where the lips touch takes one lip or the
   other on differences of 1e-13 in the fit: a wound-inward copy can differ there (3-9 vertices
   here, the same as a consistent copy fitted with a 1e-13 difference).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import ground_truth  # noqa: E402
from transfer_cases import with_seams  # noqa: E402


def whole_head(identity) -> "Mesh":
    """The identity's whole ICT head, every part (ICT's own topology)."""
    from faceapp.core.mesh import Mesh

    neutral, _ = ground_truth.ict_model()
    return Mesh(identity.vertices, neutral.face_vertices, neutral.face_offsets)


def islands(mesh, rows: int = 3, columns: int = 4) -> np.ndarray:
    """(f,) int: a grid of seam islands over the face (by each polygon's first corner)."""
    first = mesh.vertices[mesh.face_vertices[mesh.face_offsets[:-1]]]
    x = np.digitize(first[:, 0], np.quantile(first[:, 0], np.linspace(0, 1, columns + 1)[1:-1]))
    y = np.digitize(first[:, 1], np.quantile(first[:, 1], np.linspace(0, 1, rows + 1)[1:-1]))
    return x * rows + y


def identity_case(name: str, template):
    """(identity, true dense template positions (n, 3), true landmarks LandmarkSet, face size)."""
    from faceapp.core.landmarks import LandmarkSet

    identity = ground_truth.face(name)
    truth = ground_truth.true_template_positions(template, identity.vertices)["dense"]
    true = identity.vertices[np.asarray(template.landmark_ict_vertices)]
    size = float(np.linalg.norm(np.ptp(true, axis=0)))
    return identity, truth, LandmarkSet(tuple(template.landmark_names), true), size


def correspondence_p95(registration, truth, size) -> float:
    from faceapp.core import metrics

    return 100 * float(np.percentile(metrics.correspondence_errors(registration.result.dense, truth), 95)) / size


def whole_heads(names, template, auto: bool) -> None:
    from faceapp.pipeline.propose import propose_landmarks
    from faceapp.pipeline.register import run_registration

    print(f"{'identity':9s} {'target':14s} {'parts':>5s} {'landmarks':9s} {'lm median':>9s} {'corr p95':>8s} "
          f"{'left out':>14s} {'time s':>6s}")
    for name in names:
        identity, truth, true_landmarks, size = identity_case(name, template)
        true = true_landmarks.positions
        for label, mesh in (("whole head", whole_head(identity)), ("face and neck", ground_truth._head_mesh(identity.vertices))):
            sets = {"true": true_landmarks}
            if auto:
                sets["proposed"] = propose_landmarks(mesh, template=template).landmark_set()
            for kind, landmarks in sets.items():
                start = time.perf_counter()
                registration = run_registration(mesh, landmarks, template=template)
                seconds = time.perf_counter() - start
                left_out = registration.report["registration"]["parts_left_out"]
                text = "-" if left_out is None else f"{left_out['parts']} ({left_out['vertices']} v)"
                median = 100 * float(np.median(np.linalg.norm(landmarks.positions - true, axis=1))) / size
                print(f"{name:9s} {label:14s} {mesh.n_components:5d} {kind:9s} {median:9.2f} "
                      f"{correspondence_p95(registration, truth, size):8.2f} {text:>14s} {seconds:6.2f}", flush=True)


def _fit_and_transfer(mesh, landmarks, template):
    """(registration, (k, N, 3) target deltas) of one target with the default options."""
    from faceapp.pipeline.register import run_registration
    from faceapp.pipeline.transfer import transfer_to_target

    registration = run_registration(mesh, landmarks, template=template)
    return registration, transfer_to_target(mesh, registration.result.dense, template,
                                            face_size=registration.result.face_size, quality=False).target_deltas


def seams(names, template) -> None:
    print(f"\n{'identity':9s} {'cut':13s} {'vertices':>8s} {'repeated':>8s} {'parts':>5s} {'worst seam gap':>14s} "
          f"{'vs unseamed':>11s} {'corr p95':>8s} {'unseamed':>8s}")
    for name in names:
        identity, truth, landmarks, size = identity_case(name, template)
        plain = ground_truth._head_mesh(identity.vertices)
        plain_fit, plain_deltas = _fit_and_transfer(plain, landmarks, template)
        for cut, faces in (("12 islands", islands(plain)), ("triangle soup", np.arange(plain.n_faces))):
            seamed, original = with_seams(plain, faces)
            registration, deltas = _fit_and_transfer(seamed, landmarks, template)
            repeated = np.flatnonzero(np.bincount(original)[original] > 1)
            order = repeated[np.argsort(original[repeated], kind="stable")]
            starts = np.flatnonzero(np.diff(original[order], prepend=-1))
            gap = max(float(np.ptp(deltas[:, order[a:b]], axis=1).max())
                      for a, b in zip(starts, list(starts[1:]) + [len(order)]))
            difference = float(np.abs(deltas - plain_deltas[:, original]).max())
            print(f"{name:9s} {cut:13s} {seamed.n_vertices:8d} {seamed.n_vertices - plain.n_vertices:8d} "
                  f"{seamed.n_components:5d} {100 * gap / size:13.3f}% {100 * difference / size:10.3f}% "
                  f"{correspondence_p95(registration, truth, size):8.2f} "
                  f"{correspondence_p95(plain_fit, truth, size):8.2f}", flush=True)


def windings(names, template) -> None:
    from faceapp.core.mesh import Mesh

    print(f"\n{'identity':9s} {'winding':18s} {'corr p95':>8s} {'vs consistent':>13s} {'vertices off':>12s}")
    for name in names:
        identity, truth, landmarks, size = identity_case(name, template)
        head = ground_truth._head_mesh(identity.vertices)
        triangles = head.triangles
        centres = head.vertices[triangles].mean(axis=1)
        turned = {"consistent": np.zeros(len(triangles), bool),
                  "30% turned": np.random.default_rng(0).random(len(triangles)) < 0.3,
                  "left half turned": centres[:, 0] > 0, "all turned": np.ones(len(triangles), bool)}
        reference = None
        for label, which in turned.items():
            wound = triangles.copy()
            wound[which] = wound[which][:, ::-1]
            registration, deltas = _fit_and_transfer(Mesh.from_triangles(head.vertices, wound), landmarks, template)
            reference = deltas if reference is None else reference
            off = np.abs(deltas - reference).max(axis=(0, 2)) / size
            print(f"{name:9s} {label:18s} {correspondence_p95(registration, truth, size):8.2f} "
                  f"{100 * float(off.max()):12.3f}% {int(np.count_nonzero(off > 1e-3)):12d}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--identities", default="H0,H3,H7", help="held-out identities (ground_truth.HELDOUT_FACES)")
    parser.add_argument("--no-auto", action="store_true", help="skip the proposed landmarks")
    args = parser.parse_args(argv)

    from faceapp.io.template import load_template

    template = load_template()
    names = args.identities.split(",")
    whole_heads(names, template, not args.no_auto)
    seams(names, template)
    windings(names, template)
    print("\nlm median: the landmarks' median distance to the true ones (0 for the true ones); "
          "corr p95: correspondence error p95, % of face size; left out: separate parts the fit left out "
          "(faceapp.core.mapping.accessory_parts) and their vertices; seam gap: the farthest two copies of a "
          "seam vertex move apart in any shape; vs unseamed: largest difference of any shape from the unseamed "
          "part's, vertex for vertex; vs consistent: the same for the consistently wound part's shapes, and how many vertices are over 0.1% off "
          "(a few vertices where the lips touch take one lip or the other on differences of 1e-13 in the fit)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
