"""Perfect-correspondence cases for the transfer and mapping tests (ICT-FaceKit, shared data).

An ICT identity's conformed template is exactly the template evaluated on the identity mesh,
and the model's expressions add to any identity, so the true deviation of every shape on that
identity is the source deviation itself (the template's deviation).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

import faceapp
from faceapp.core.mesh import Mesh

ICT_NARROW_VERTICES = 6706
ICT_NARROW_FACES = 6560
ICT_HEAD_VERTICES = 11248     # face + head and neck
ICT_HEAD_FACES = 11144
#: identity coefficients of the test identities (ICT identity modes 0..9, as shipped)
IDENTITY_SEED = 7
IDENTITY_SPREAD = 1.5


def ict_folder():
    return faceapp.shared_data_dir() / "ict-facekit" / "FaceXModel"


def read_obj_positions(path) -> np.ndarray:
    """(n, 3) float: the ``v`` lines of an OBJ (fast path for the many same-topology ICT shapes)."""
    with open(path, "rb") as handle:
        lines = [line[2:] for line in handle if line.startswith(b"v ")]
    return np.array(b" ".join(lines).split(), dtype=np.float64).reshape(-1, 3)


@lru_cache(maxsize=1)
def ict_neutral_mesh() -> Mesh:
    from faceapp.io.obj import parse_obj

    mesh, _ = parse_obj((ict_folder() / "generic_neutral_mesh.obj").read_text())
    return mesh


@lru_cache(maxsize=64)
def ict_positions(name: str) -> np.ndarray:
    return read_obj_positions(ict_folder() / f"{name}.obj")


@lru_cache(maxsize=4)
def ict_identity(k: int) -> np.ndarray:
    """(26719, 3) float: a test identity: the neutral plus a fixed random mix of the 10 modes."""
    neutral = ict_neutral_mesh().vertices
    coefficients = np.random.default_rng(IDENTITY_SEED + k).normal(0.0, IDENTITY_SPREAD, 10)
    modes = np.stack([ict_positions(f"identity{i:03d}") - neutral for i in range(10)])
    return neutral + np.einsum("k,knd->nd", coefficients, modes)


def ict_head_part() -> Mesh:
    """The ICT neutral's face and head-and-neck part (its other parts: eyes, mouth, lashes)."""
    mesh = ict_neutral_mesh()
    end = mesh.face_offsets[ICT_HEAD_FACES]
    return Mesh(mesh.vertices[:ICT_HEAD_VERTICES], mesh.face_vertices[:end], mesh.face_offsets[:ICT_HEAD_FACES + 1])


def ict_narrow_face() -> Mesh:
    mesh = ict_neutral_mesh()
    end = mesh.face_offsets[ICT_NARROW_FACES]
    return Mesh(mesh.vertices[:ICT_NARROW_VERTICES], mesh.face_vertices[:end],
                mesh.face_offsets[:ICT_NARROW_FACES + 1])


@dataclass(frozen=True, eq=False)
class IctCase:
    """A template on the ICT source with some expression shapes and test identities."""

    neutral: np.ndarray            # (n, 3) source neutral on the template
    triangles: np.ndarray          # (t, 3)
    rim: np.ndarray                # (r,)
    shape_names: tuple[str, ...]
    deviations: np.ndarray         # (s, n, 3)
    embed_triangles: np.ndarray    # (n, 3) ICT vertex indices of the triangle holding each vertex
    embed_barycentric: np.ndarray  # (n, 3)
    n_identities: int

    @property
    def n(self) -> int:
        return len(self.neutral)

    def on_template(self, ict_vertices) -> np.ndarray:
        """(n, 3) float: an ICT-topology array (26719, 3) evaluated on the template."""
        v = np.asarray(ict_vertices)
        return np.einsum("nk,nkd->nd", self.embed_barycentric, v[self.embed_triangles])

    def identity_neutral(self, k: int) -> np.ndarray:
        """(n, 3) float: the conformed template of test identity ``k`` (perfect correspondence)."""
        return self.on_template(ict_identity(k))


def ict_case(shapes=None, identities: int = 3, level: str = "dense") -> IctCase:
    """A template level with ``shapes`` (default: all 55) and ``identities`` test identities."""
    from faceapp.io.template import load_template

    template = load_template()
    lvl = template.level(level)
    names = tuple(lvl.shape_names if shapes is None else shapes)
    deviations = np.stack([np.asarray(lvl.deviation(s), dtype=np.float64) for s in names])
    embed = template.ict_region_triangles[lvl.ict_triangles]
    return IctCase(np.asarray(lvl.neutral), np.asarray(lvl.triangles), np.asarray(lvl.rim), names, deviations,
                   embed, np.asarray(lvl.ict_barycentric), identities)


def relative_errors(predicted, truth):
    """Per shape: (relative error, p95 / largest true displacement, p99 / largest), each (s,).

    relative error = mean |error| / mean |true displacement| (a face left unmoved scores 1.0).
    """
    error = np.linalg.norm(np.asarray(predicted) - truth, axis=-1)
    size = np.linalg.norm(truth, axis=-1)
    largest = np.maximum(size.max(axis=-1), 1e-300)
    rel = error.mean(axis=-1) / np.maximum(size.mean(axis=-1), 1e-300)
    return rel, np.percentile(error, 95, axis=-1) / largest, np.percentile(error, 99, axis=-1) / largest


def template_uvs(level) -> np.ndarray:
    """(n, 2) float: ICT texture coordinates at every vertex of a template level.

    Each template vertex lies in a triangle of the ICT face (its embedding); its UV is that
    triangle's corner UVs (the ICT face region has no UV seams) at the same barycentric weights.
    """
    mesh = ict_neutral_mesh()
    corners = mesh.triangle_corners[np.asarray(level.ict_triangles)]
    uv = mesh.uvs[mesh.face_uvs[corners]]                                   # (n, 3, 2)
    return np.einsum("nk,nkc->nc", np.asarray(level.ict_barycentric), uv)


def ict_vertex_uvs() -> np.ndarray:
    """(26719, 2) float: one UV per ICT vertex (the first corner's; NaN for vertices on a seam)."""
    mesh = ict_neutral_mesh()
    uv = np.full((mesh.n_vertices, 2), np.nan)
    first = np.full(mesh.n_vertices, -1)
    order = np.arange(len(mesh.face_vertices))[::-1]
    first[mesh.face_vertices[order]] = mesh.face_uvs[order]
    seen = first >= 0
    uv[seen] = mesh.uvs[first[seen]]
    # a vertex whose corners use different UVs sits on a seam
    spread = np.zeros(mesh.n_vertices)
    np.maximum.at(spread, mesh.face_vertices, np.abs(mesh.uvs[mesh.face_uvs] - uv[mesh.face_vertices]).max(axis=1))
    uv[spread > 1e-9] = np.nan
    return uv


def ict_lip_sides(radius: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
    """ICT face vertices of the upper and of the lower lip, from the ICT mesh's own topology.

    The ICT face region's mouth loop is split at its two corners (leftmost and rightmost loop
    vertices); every face vertex within ``radius`` cm (along the surface) of the loop belongs to
    the lip whose half of the loop is geodesically nearer, and clearly so (1.5 times: beside the
    corners the skin belongs to neither lip). The lips meet only at the corners, so this needs no
    geometry from the template or from the mapping under test.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    face = ict_narrow_face()
    loops = face.boundary_loops
    centre_y = -3.4  # the mouth loop is the loop around the lips (ICT cm, Y up)
    mouth = min(loops, key=lambda loop: abs(face.vertices[loop, 1].mean() - centre_y) + abs(face.vertices[loop, 0].mean()))
    x = face.vertices[mouth, 0]
    corners = mouth[[np.argmin(x), np.argmax(x)]]
    rest = np.setdiff1d(mouth, corners)
    mid_y = face.vertices[corners, 1].mean()
    upper_half = rest[face.vertices[rest, 1] > mid_y]
    lower_half = rest[face.vertices[rest, 1] <= mid_y]
    e = face.edges
    length = np.linalg.norm(face.vertices[e[:, 0]] - face.vertices[e[:, 1]], axis=1)
    n = face.n_vertices
    graph = sp.csr_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n))
    d_up = dijkstra(graph, directed=False, indices=upper_half, min_only=True)
    d_low = dijkstra(graph, directed=False, indices=lower_half, min_only=True)
    upper = np.flatnonzero((1.5 * d_up < d_low) & (d_up <= radius))
    lower = np.flatnonzero((1.5 * d_low < d_up) & (d_low <= radius))
    return upper, lower


def ict_opening_sides(opening: str, template_level, radius: float | None = None):
    """(upper, lower, corners): ICT face vertices of the two lips ("mouth") or lids ("eye_L",
    "eye_R") and the loop's two corner vertices, from the ICT mesh's own topology as in
    :func:`ict_lip_sides` (the loop nearest the template's opening; corners at its x extremes;
    halves split by the corner-to-corner line; clear 1.5x geodesic ratio within ``radius`` cm,
    default 2.5 for the mouth and 1.2 for the eyes)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    face = ict_narrow_face()
    centre = np.asarray(template_level.neutral)[np.asarray(template_level.openings[opening])].mean(axis=0)
    loop = min(face.boundary_loops, key=lambda l: np.linalg.norm(face.vertices[l].mean(axis=0) - centre))
    x = face.vertices[loop, 0]
    corners = loop[[np.argmin(x), np.argmax(x)]]
    rest = np.setdiff1d(loop, corners)
    a, b = face.vertices[corners]
    line_y = a[1] + (face.vertices[rest, 0] - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
    upper_half, lower_half = rest[face.vertices[rest, 1] > line_y], rest[face.vertices[rest, 1] <= line_y]
    e = face.edges
    length = np.linalg.norm(face.vertices[e[:, 0]] - face.vertices[e[:, 1]], axis=1)
    graph = sp.csr_matrix((length, (e[:, 0], e[:, 1])), shape=(face.n_vertices, face.n_vertices))
    d_up = dijkstra(graph, directed=False, indices=upper_half, min_only=True)
    d_low = dijkstra(graph, directed=False, indices=lower_half, min_only=True)
    radius = (2.5 if opening == "mouth" else 1.2) if radius is None else radius
    return (np.flatnonzero((1.5 * d_up < d_low) & (d_up <= radius)),
            np.flatnonzero((1.5 * d_low < d_up) & (d_low <= radius)), corners)


def with_seams(mesh: Mesh, island_of_face) -> tuple[Mesh, np.ndarray]:
    """The mesh split along texture-like seams, as a glTF exporter writes it: every vertex
    repeated once per island (``island_of_face`` (f,) int) whose polygons use it.
    Returns (the split mesh, (N',) int the original vertex of each of its vertices)."""
    island = np.repeat(np.asarray(island_of_face, dtype=np.int64), mesh.face_sizes)
    keys, corners = np.unique(np.stack([mesh.face_vertices, island], axis=1), axis=0, return_inverse=True)
    split = Mesh(mesh.vertices[keys[:, 0]], corners.ravel(), mesh.face_offsets)
    return split, keys[:, 0]


def quadrant_islands(mesh: Mesh, centre) -> np.ndarray:
    """(f,) int: the quadrant (left/right x above/below ``centre`` (3,)) of every polygon's first
    corner: seams down the face's midline and across it at the height of ``centre``."""
    first = mesh.vertices[mesh.face_vertices[mesh.face_offsets[:-1]]] - np.asarray(centre, dtype=np.float64)
    return (first[:, 0] > 0).astype(np.int64) * 2 + (first[:, 1] > 0)
