"""Build the template's head level (``resources/template/head.npz``) from the ICT-FaceKit neutral.

The head level is the ICT neutral's face + head-and-neck part (ears, scalp and neck included;
eyeballs, teeth and the mouth interior excluded), triangulated and decimated to about
:data:`HEAD_VERTICES` vertices by quadric decimation (``fast_simplification``). The registration
fits it in its coarse stage instead of the face mask alone (``RegistrationOptions.coarse_extent``):
the face mask's outer rim then lies *inside* the fitted surface, held by the ears, the jaw line
and the skull, where the mask alone has nothing beyond its rim to say where along the target's
surface the rim belongs (ADR 0003, round 4).

Stored: the head's neutral (cm, Y up, +Z forward, the template's frame) and triangles, its
boundary loops (``rim``: the neck cut; the eye and mouth openings), the 44 landmarks' embedding,
and two sparse matrices carrying a head displacement to the template's levels
(``to_coarse`` (n_coarse, n_head), ``to_dense`` (n_dense, n_head): each template vertex's
barycentric coordinates in its closest head triangle).

``python -m faceapp.tools.build_head`` rebuilds it (deterministic).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

#: ICT neutral: vertices and polygons of the face + head-and-neck part (the first rows)
ICT_HEAD_VERTICES = 11248
ICT_HEAD_POLYGONS = 11144
#: about this many vertices after decimation. The head fits only the schedule's stiff steps
#: (``RegistrationOptions.head_steps``), a smooth warp: measured on six ground-truth cases (mean
#: correspondence p95 %, coarse stage s on remesh50k_C) 3,000: 1.76, 1.8 s; 2,000: 1.76, 1.7 s;
#: 1,500: 1.77, 1.0 s; 1,000: 1.79, 0.8 s
HEAD_VERTICES = 1500
HEAD_FILE = "head.npz"


def ict_head(data: Path):
    """(vertices (n, 3), triangles (t, 3)) of the ICT neutral's face + head-and-neck part."""
    from faceapp.core.mesh import Mesh
    from faceapp.io.obj import parse_obj

    neutral, _ = parse_obj((Path(data) / "FaceXModel" / "generic_neutral_mesh.obj").read_text())
    end = neutral.face_offsets[ICT_HEAD_POLYGONS]
    head = Mesh(neutral.vertices[:ICT_HEAD_VERTICES], neutral.face_vertices[:end],
                neutral.face_offsets[:ICT_HEAD_POLYGONS + 1])
    return head.vertices.copy(), head.triangles.copy()


def decimated(vertices, triangles, count: int):
    """(vertices, triangles) decimated to about ``count`` vertices, unused vertices removed."""
    import fast_simplification

    v, f = fast_simplification.simplify(np.asarray(vertices, np.float64), np.asarray(triangles, np.int64),
                                        target_count=2 * int(count))
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(v, np.float64)[used], remap[np.asarray(f, np.int64)]


def named_loops(vertices, triangles) -> dict:
    """The head's ordered boundary loops: "rim" (the longest: the neck cut), and the three openings
    named by where they lie ("mouth" the lowest, "eye_L" at +X, "eye_R" at -X)."""
    from faceapp.tools.build_template import ordered_boundary_loops

    loops = sorted(ordered_boundary_loops(triangles), key=len)
    if len(loops) != 4:
        raise ValueError(f"expected the neck cut and three openings, found {len(loops)} boundary loops")
    rim, openings = loops[-1], loops[:3]
    centres = np.array([vertices[o].mean(axis=0) for o in openings])
    mouth = int(np.argmin(centres[:, 1]))
    eyes = [k for k in range(3) if k != mouth]
    eye_l, eye_r = sorted(eyes, key=lambda k: -centres[k, 0])
    return {"rim": rim, "mouth": openings[mouth], "eye_L": openings[eye_l], "eye_R": openings[eye_r]}


def embedding(vertices, triangles, points):
    """(m, n) csr_matrix: each point's barycentric coordinates in its closest triangle."""
    from scipy.sparse import csr_matrix

    from faceapp.core.correspondence import SurfaceIndex

    matches = SurfaceIndex(vertices, triangles).closest(points)
    rows = np.repeat(np.arange(len(points)), 3)
    return csr_matrix((matches.barycentric.ravel(), (rows, triangles[matches.triangles].ravel())),
                      shape=(len(points), len(vertices))), matches


def build(data: Path, template=None, count: int = HEAD_VERTICES) -> dict:
    """Every array of ``head.npz``."""
    from faceapp.io.template import load_template

    template = template or load_template()
    vertices, triangles = decimated(*ict_head(data), count)
    loops = named_loops(vertices, triangles)
    _, landmarks = embedding(vertices, triangles, template.coarse.landmark_positions())
    arrays = {"neutral": vertices, "triangles": triangles,
              "landmark_triangles": landmarks.triangles, "landmark_barycentric": landmarks.barycentric}
    arrays.update({("rim" if name == "rim" else f"opening_{name}"): loop for name, loop in loops.items()})
    for level in (template.coarse, template.dense):
        matrix, _ = embedding(vertices, triangles, np.asarray(level.neutral))
        arrays.update({f"to_{level.name}_data": matrix.data, f"to_{level.name}_indices": matrix.indices,
                       f"to_{level.name}_indptr": matrix.indptr,
                       f"to_{level.name}_shape": np.array(matrix.shape, np.int64)})
    return arrays


def main(argv: list[str] | None = None) -> int:
    """Command line: build ``resources/template/head.npz``."""
    import faceapp
    from faceapp.io.atomic import atomic_write_bytes

    parser = argparse.ArgumentParser(prog="python -m faceapp.tools.build_head", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="ICT-FaceKit folder (default: shared data)")
    parser.add_argument("--out", type=Path, default=None, help=f"output file (default: resources/template/{HEAD_FILE})")
    args = parser.parse_args(argv)
    data = args.data or faceapp.shared_data_dir() / "ict-facekit"
    out = args.out or faceapp.resources_dir() / "template" / HEAD_FILE
    if not (data / "FaceXModel" / "generic_neutral_mesh.obj").is_file():
        print(f"build_head: no ICT-FaceKit data in {data}", file=sys.stderr)
        return 1
    arrays = build(data)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    atomic_write_bytes(out, buffer.getvalue())
    print(f"{out.stat().st_size:>10,d}  {out}: {len(arrays['neutral'])} vertices, {len(arrays['triangles'])} triangles")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
