"""A real target with real expression deltas: the ICT-FaceKit face region and its shapes.

The ICT neutral's face skin (vertices 0..9408, quads 0..9229, with UVs and their seams) is a
valid target on its own, and the ICT expression shapes minus the neutral are valid per-shape
deltas on it, so the animation and export code can be tested on real data without waiting
for registration and transfer.
"""

from __future__ import annotations

import functools

import numpy as np

import faceapp
from faceapp.core.mesh import Mesh

FACE_VERTICES = 9409       # face skin region
FACE_POLYGONS = 9230
NARROW_VERTICES = 6706     # narrow face region
NARROW_POLYGONS = 6560
#: a few shapes that cover brows, lids, cheeks, nose, lips and jaw
DEFAULT_SHAPES = ("browInnerUp_L", "browInnerUp_R", "eyeBlink_L", "eyeWide_R", "cheekSquint_L",
                  "noseSneer_R", "mouthSmile_L", "mouthSmile_R", "mouthFrown_L", "jawOpen")


def model_dir():
    return faceapp.shared_data_dir() / "ict-facekit" / "FaceXModel"


def read_positions(path) -> np.ndarray:
    """(n, 3) float: the ``v`` lines of an OBJ (fast: the ICT shapes share the neutral's topology)."""
    text = path.read_text()
    rows = [line[2:] for line in text.splitlines() if line.startswith("v ")]
    return np.array(" ".join(rows).split(), dtype=np.float64).reshape(-1, 3)


@functools.lru_cache(maxsize=64)
def shape_positions(name: str) -> np.ndarray:
    """(26719, 3) float: the vertices of one ICT expression shape (read once per test run)."""
    positions = read_positions(model_dir() / f"{name}.obj")
    positions.setflags(write=False)
    return positions


@functools.lru_cache(maxsize=4)
def ict_neutral() -> Mesh:
    from faceapp.io.obj import parse_obj

    mesh, _ = parse_obj((model_dir() / "generic_neutral_mesh.obj").read_text())
    return mesh


@functools.lru_cache(maxsize=8)
def ict_face(shapes: tuple[str, ...] = DEFAULT_SHAPES, narrow: bool = False):
    """(target Mesh, shape names, (k, N, 3) float deltas) on the ICT face (or narrow face) region."""
    from faceapp.io.validation import keep_faces

    full = ict_neutral()
    n_vertices = NARROW_VERTICES if narrow else FACE_VERTICES
    n_polygons = NARROW_POLYGONS if narrow else FACE_POLYGONS
    keep = np.zeros(full.n_faces, bool)
    keep[:n_polygons] = True
    faces = keep_faces(full, keep)
    assert faces.face_vertices.max() < n_vertices
    mesh = Mesh(vertices=full.vertices[:n_vertices], face_vertices=faces.face_vertices,
                face_offsets=faces.face_offsets, uvs=faces.uvs, face_uvs=faces.face_uvs,
                face_materials=faces.face_materials, material_names=faces.material_names)
    deltas = np.stack([shape_positions(name)[:n_vertices] - mesh.vertices for name in shapes])
    return mesh, tuple(shapes), deltas


@functools.lru_cache(maxsize=2)
def emotion_case(narrow: bool = False):
    """(target Mesh, shape names, deltas, clips): the ICT face with every shape the six presets use."""
    from faceapp.io.emotions import load_emotions
    from faceapp.pipeline.export import au_combinations

    clips = load_emotions()
    combinations = au_combinations()
    shapes = tuple(sorted({s for clip in clips.values() for key in clip.keys for s in combinations[key]}))
    mesh, names, deltas = ict_face(shapes, narrow)
    return mesh, names, deltas, clips
