"""Build the template face resources (``resources/template/``) from the ICT-FaceKit data.

    python -m faceapp.tools.build_template [--data DIR] [--out DIR] [--figures docs]

``--data`` is the ICT-FaceKit folder (default: ``faceapp.shared_data_dir() / "ict-facekit"``),
``--out`` the output folder (default: ``faceapp.resources_dir() / "template"``), ``--figures``
also renders ``template.png`` and ``landmarks*.png`` (off-screen pyvista). The build is
deterministic (fixed seed, no timing-dependent steps): a rebuild gives the same arrays.

How the template is made (see also resources/template/README.md):

1. **Face mask.** The ICT *narrow face area* (vertices 0..6705, polygons 0..6559, all quads),
   fan-triangulated: one connected disk with four boundary loops, the outer rim (ears, neck
   and scalp excluded), the two eye openings and the mouth opening. ICT's openings lie a
   little inside the visible lid margin and lip contact line: the lids roll 2 rings inward
   toward the eyeball and the lips 7-8 rings into the mouth. The region is kept as ICT defines
   it (the brief's choice) because the expression shapes move those inner lid and lip surfaces
   (jawOpen, mouthFunnel, mouthRoll*, eyeBlink show them). Consequence: no Multi-PIE landmark
   vertex lies on an opening loop (eye landmarks are 2 rings outside the eye loops, the inner
   eye corners 7, the mouth corners 13), so every landmark is an interior point of the
   template, embedded by barycentric coordinates.
2. **Flat domain.** The holes are closed with a fan each and the closed disk gets a least
   squares conformal map (LSCM, Levy et al. 2002) to the plane, pinned at the nose tip and chin;
   a few creased quads at the mouth corners fold under LSCM and are re-solved with Tutte
   weights. Conformal means angles are kept, so a good triangulation in the plane is good on
   the face.
3. **Vertices.** Every boundary loop is resampled at a spacing ``h(x)`` that is finer near the
   openings (lids and lips matter most for expressions); interior vertices are a centroidal
   Voronoi tessellation (Lloyd iterations over dense surface samples, in the 3D metric, with
   the nearest site searched among flat neighbours only so cells never jump across the lips),
   boundary samples fixed.
4. **Triangles.** A constrained Delaunay triangulation of the flat positions (boundary
   segments recovered by flips, holes and outside removed by flood fill), then 3D Delaunay
   edge flips and tangential relaxation on the ICT surface; interior vertices of the few
   slivers left at the creased mouth corners are dropped and the step redone. Each vertex
   keeps its ICT triangle and barycentric coordinates, so the coarse level lies exactly on
   the ICT neutral.
5. **Dense level.** One midpoint subdivision (coarse vertices first, then one vertex per coarse
   edge in sorted edge order); each new interior vertex is moved onto the ICT face (the surface
   point on the edge's bisector plane nearest to its midpoint, then a light tangential
   relaxation), each new boundary vertex onto its ICT boundary polyline.
6. **Data.** Neutral and the 55 expression deviations (53 + cheekRaiser_L/R) are sampled
   through the embeddings; 44 landmarks (Multi-PIE 17..59 and the chin point 8) get their
   closest point on each level; the AU table follows the ICT README's FACS mapping.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.core.types import FloatArray, IntArray

# ---------------------------------------------------------------------------- source facts
#: The ICT narrow face area (README "Face Area Details"): vertices [0, 6706), polygons [0, 6560).
NARROW_VERTICES = 6706
NARROW_POLYGONS = 6560

#: Multi-PIE 68 landmark vertex indices on the ICT neutral (ICT README, 0-indexed).
MULTI_PIE_68 = (
    1225, 1888, 1052, 367, 1719, 1722, 2199, 1447, 966, 3661, 4390, 3927, 3924, 2608, 3272, 4088,
    3443, 268, 493, 1914, 2044, 1401, 3615, 4240, 4114, 2734, 2509, 978, 4527, 4942, 4857, 1140,
    2075, 1147, 4269, 3360, 1507, 1542, 1537, 1528, 1518, 1511, 3742, 3751, 3756, 3721, 3725,
    3732, 5708, 5695, 2081, 0, 4275, 6200, 6213, 6346, 6461, 5518, 5957, 5841, 5702, 5711, 5533,
    6216, 6207, 6470, 5517, 5966,
)

#: The 44 template landmarks: (name, Multi-PIE index, region). _R/_L are the subject's right
#: and left: Multi-PIE 17..21, 36..41, 48 lie at -X on ICT, which is the subject's right (ICT's
#: ``_L`` shapes such as mouthSmile_L move +X). "inner" means toward the face's midline.
LANDMARKS = (
    ("brow_outer_R", 17, "brows"), ("brow_outer_mid_R", 18, "brows"), ("brow_mid_R", 19, "brows"),
    ("brow_inner_mid_R", 20, "brows"), ("brow_inner_R", 21, "brows"),
    ("brow_inner_L", 22, "brows"), ("brow_inner_mid_L", 23, "brows"), ("brow_mid_L", 24, "brows"),
    ("brow_outer_mid_L", 25, "brows"), ("brow_outer_L", 26, "brows"),
    ("nose_bridge_top", 27, "nose_bridge"), ("nose_bridge_upper", 28, "nose_bridge"),
    ("nose_bridge_lower", 29, "nose_bridge"), ("nose_tip", 30, "nose_bridge"),
    ("nose_wing_R", 31, "nose_base"), ("nostril_R", 32, "nose_base"), ("nose_base", 33, "nose_base"),
    ("nostril_L", 34, "nose_base"), ("nose_wing_L", 35, "nose_base"),
    ("eye_outer_R", 36, "eyes"), ("eye_upper_outer_R", 37, "eyes"), ("eye_upper_inner_R", 38, "eyes"),
    ("eye_inner_R", 39, "eyes"), ("eye_lower_inner_R", 40, "eyes"), ("eye_lower_outer_R", 41, "eyes"),
    ("eye_inner_L", 42, "eyes"), ("eye_upper_inner_L", 43, "eyes"), ("eye_upper_outer_L", 44, "eyes"),
    ("eye_outer_L", 45, "eyes"), ("eye_lower_outer_L", 46, "eyes"), ("eye_lower_inner_L", 47, "eyes"),
    ("mouth_corner_R", 48, "lips"), ("lip_upper_outer_R", 49, "lips"), ("lip_upper_inner_R", 50, "lips"),
    ("lip_upper_mid", 51, "lips"), ("lip_upper_inner_L", 52, "lips"), ("lip_upper_outer_L", 53, "lips"),
    ("mouth_corner_L", 54, "lips"), ("lip_lower_outer_L", 55, "lips"), ("lip_lower_inner_L", 56, "lips"),
    ("lip_lower_mid", 57, "lips"), ("lip_lower_inner_R", 58, "lips"), ("lip_lower_outer_R", 59, "lips"),
    ("chin", 8, "chin"),
)

#: FACS names of the AUs the ICT shapes support (ICT README table).
FACS_NAMES = {
    1: "Inner brow raiser", 2: "Outer brow raiser", 4: "Brow lowerer", 5: "Upper lid raiser",
    6: "Cheek raiser", 7: "Lid tightener", 9: "Nose wrinkler", 10: "Upper lip raiser",
    11: "Nasolabial deepener", 12: "Lip corner puller", 14: "Dimpler", 15: "Lip corner depressor",
    16: "Lower lip depressor", 17: "Chin raiser", 18: "Lip pucker", 20: "Lip stretcher",
    22: "Lip funneler", 24: "Lip pressor", 27: "Mouth stretch", 28: "Lip suck", 29: "Jaw thrust",
    30: "Jaw sideways", 33: "Cheek blow", 45: "Blink", 61: "Eyes turn left", 62: "Eyes turn right",
    63: "Eyes up", 64: "Eyes down",
}

#: AU -> ICT shapes (README). A bare stem with "_*" means the _L + _R pair (split shapes, which
#: also give the unilateral AU..L / AU..R entries).
AU_SOURCES = (
    (1, "browInnerUp_*"), (2, "browOuterUp_*"), (4, "browDown_*"), (5, "eyeWide_*"),
    (6, "cheekSquint_*"), (7, "eyeSquint_*"), (9, "noseSneer_*"), (10, "mouthShrugUpper"),
    (11, "mouthUpperUp_*"), (12, "mouthSmile_*"), (14, "mouthDimple_*"), (15, "mouthFrown_*"),
    (16, "mouthLowerDown_*"), (17, "mouthShrugLower"), (18, "mouthPucker"), (20, "mouthStretch_*"),
    (22, "mouthFunnel"), (24, "mouthPress_*"), (27, "jawOpen"), (28, "mouthRollLower+mouthRollUpper"),
    (29, "jawForward"), (30, "jawLeft|L"), (30, "jawRight|R"), (33, "cheekPuff_*"), (45, "eyeBlink_*"),
    (61, "eyeLookOut_L+eyeLookIn_R"), (62, "eyeLookOut_R+eyeLookIn_L"), (63, "eyeLookUp_*"),
    (64, "eyeLookDown_*"),
)

#: ICT shapes whose ARKit blendshape is one bilateral shape (ARKit does not split them).
ARKIT_BILATERAL = {"browInnerUp_L": "browInnerUp", "browInnerUp_R": "browInnerUp",
                   "cheekPuff_L": "cheekPuff", "cheekPuff_R": "cheekPuff"}
#: ICT shapes ARKit has no blendshape for.
ARKIT_MISSING = {"cheekRaiser_L", "cheekRaiser_R"}
#: Files in the ICT folder that are not expression shapes of the template.
NOT_SHAPES = {"generic_neutral_mesh", "PupilDilate_L", "PupilDilate_R"}

# ---------------------------------------------------------------------------- build settings
#: Vertex count the sizing aims at; the boundary clearance then drops ~1.5%, giving ~1,200 (the paper's 1,200).
TARGET_COARSE_VERTICES = 1218
#: Spacing near the openings as a fraction of the spacing far from them, and the distance
#: (fraction of the landmark bounding-box diagonal) over which it blends back to 1.
OPENING_SPACING_RATIO = 0.4
OPENING_BLEND_DISTANCE = 0.12
#: Boundary loops are sampled a little finer than the interior (keeps rim triangles round).
BOUNDARY_SPACING_RATIO = 0.9
LLOYD_ITERATIONS = 60
#: Rounds of tangential relaxation (on the ICT surface) and Delaunay flips after triangulating.
RELAX_ROUNDS = 3
DENSE_RELAX_STEPS = 5
#: Rounds of removing the interior vertex of triangles with an angle under CLEANUP_MIN_ANGLE.
CLEANUP_ROUNDS = 4
CLEANUP_MIN_ANGLE = 20.0
#: Projections onto the ICT face search the ICT triangles this many rings around a seed.
PROJECTION_RINGS = 3
#: Interior vertices closer than this many local spacings to a boundary sample are dropped.
BOUNDARY_CLEARANCE = 0.65
RELAX_STEPS = 4
SEED = 20240601
FORMAT_VERSION = 1


@dataclass(frozen=True)
class SourceFace:
    """The ICT face region with everything the build needs.

    vertices  : (n, 3) float  ICT neutral positions of the narrow face area
    triangles : (t, 3) int    fan triangulation of its polygons (same as the full mesh's first rows)
    loops     : dict name -> (k,) int ordered ICT boundary loops ("rim", "eye_L", "eye_R", "mouth")
    """

    vertices: FloatArray
    triangles: IntArray
    loops: dict
    n_ict_vertices: int


# ---------------------------------------------------------------------------- reading
def read_obj_vertices(path: Path) -> FloatArray:
    """(n, 3) float: the ``v`` lines of an OBJ file, in file order.

    A fast path for the ICT expression shapes, which share the neutral's topology and only
    differ in positions (``faceapp.io.obj.parse_obj`` reads the neutral; the tests check both
    readers agree on the shapes).
    """
    rows = [line[2:] for line in Path(path).read_text().splitlines() if line.startswith("v ")]
    numbers = np.array(" ".join(rows).split(), dtype=np.float64)
    if len(numbers) != 3 * len(rows):
        raise ValueError(f"{path}: expected 3 coordinates on every v line")
    return numbers.reshape(-1, 3)


def read_source_face(data: Path) -> SourceFace:
    """The ICT narrow face area of the neutral, its triangulation and its ordered boundary loops."""
    from faceapp.io.obj import parse_obj

    neutral, _ = parse_obj((Path(data) / "FaceXModel" / "generic_neutral_mesh.obj").read_text())
    end = neutral.face_offsets[NARROW_POLYGONS]
    region = Mesh(neutral.vertices[:NARROW_VERTICES], neutral.face_vertices[:end],
                  neutral.face_offsets[:NARROW_POLYGONS + 1])
    triangles = region.triangles.copy()
    loops = name_loops(region.vertices, triangles, ordered_boundary_loops(triangles))
    return SourceFace(region.vertices.copy(), triangles, loops, neutral.n_vertices)


def shape_names(data: Path) -> tuple[str, ...]:
    """The expression shapes of the ICT folder (53 + cheekRaiser_L/R), sorted by name."""
    folder = Path(data) / "FaceXModel"
    names = sorted(p.stem for p in folder.glob("*.obj")
                   if p.stem not in NOT_SHAPES and not p.stem.startswith("identity"))
    return tuple(names)


# ---------------------------------------------------------------------------- topology helpers
def ordered_boundary_loops(triangles) -> list[IntArray]:
    """Boundary loops of a consistently oriented triangle mesh, each in half-edge order.

    triangles : (t, 3) int
    returns   : list of (k,) int, each following the boundary half-edges (a -> b inside a triangle)
    """
    t = np.asarray(triangles, dtype=np.int64)
    half = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = int(t.max()) + 1
    key = half[:, 0] * n + half[:, 1]
    twin = half[:, 1] * n + half[:, 0]
    boundary = half[~np.isin(key, twin)]
    following = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    if len(following) != len(boundary):
        raise ValueError("boundary is not a set of simple loops (a vertex has two outgoing boundary edges)")
    loops, seen = [], set()
    for start in sorted(following):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        current = following[start]
        while current != start:
            loop.append(current)
            seen.add(current)
            current = following[current]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def name_loops(vertices, triangles, loops) -> dict:
    """Name the four boundary loops of a face mask: rim (longest), mouth (lowest), eye_L (+X), eye_R.

    Every loop is rotated to a fixed start: the rim at its lowest midline point (the chin), an
    opening at its corner on the subject's right (smallest X). The order is the boundary
    half-edge order (rim counter-clockwise seen from the front, openings clockwise), so an
    opening's upper side comes first.
    """
    v = np.asarray(vertices)
    if len(loops) != 4:
        raise ValueError(f"a face mask needs 4 boundary loops (rim, 2 eyes, mouth), found {len(loops)}")
    lengths = [loop_length(v[loop]) for loop in loops]
    order = np.argsort(lengths)[::-1]
    rim = loops[order[0]]
    openings = [loops[i] for i in order[1:]]
    openings.sort(key=lambda loop: v[loop][:, 1].mean())
    mouth, eyes = openings[0], openings[1:]
    eyes.sort(key=lambda loop: v[loop][:, 0].mean())
    named = {"rim": rim, "eye_R": eyes[0], "eye_L": eyes[1], "mouth": mouth}
    out = {}
    for name, loop in named.items():
        p = v[loop]
        if name == "rim":
            low = p[:, 1] < np.percentile(p[:, 1], 25)
            start = int(np.flatnonzero(low)[np.argmin(np.abs(p[low, 0]))])
        else:
            start = int(np.argmin(p[:, 0]))
        out[name] = np.roll(loop, -start)
    return out


def loop_length(points) -> float:
    """Length of the closed polyline through (k, 3) points."""
    p = np.asarray(points)
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def loop_sides(vertices, loop) -> tuple[IntArray, IntArray]:
    """Split an opening loop at its corners (extreme points along X) into upper and lower sides.

    loop    : (k,) int, starting at the smallest-X corner in boundary order (upper side first)
    returns : ((a,) int upper, (b,) int lower), each ordered from the -X corner to the +X corner,
              both including the two corners
    """
    x = np.asarray(vertices)[loop, 0]
    first, second = int(np.argmin(x)), int(np.argmax(x))
    rolled = np.roll(loop, -first)
    second = (second - first) % len(loop)
    side_a = rolled[: second + 1]
    side_b = np.concatenate([rolled[second:], rolled[:1]])[::-1]
    y = np.asarray(vertices)[:, 1]
    if y[side_a[1:-1]].mean() >= y[side_b[1:-1]].mean():
        return side_a, side_b
    return side_b, side_a


# ---------------------------------------------------------------------------- flattening
def fill_holes(vertices, triangles, holes) -> tuple[FloatArray, IntArray, int]:
    """Close each hole loop with a fan to a new vertex at its centroid.

    holes   : list of (k,) int loops in boundary half-edge order
    returns : ((n + h, 3) float, (t + sum k, 3) int, index of the first fill triangle)
    """
    v = np.asarray(vertices, dtype=np.float64)
    added_v, added_t = [], []
    for i, loop in enumerate(holes):
        centre = len(v) + i
        added_v.append(v[loop].mean(axis=0))
        nxt = np.roll(loop, -1)
        added_t.append(np.stack([nxt, loop, np.full(len(loop), centre)], axis=1))
    return (np.vstack([v, np.array(added_v)]), np.vstack([triangles, *added_t]), len(triangles))


def lscm(vertices, triangles, pinned: IntArray, pinned_uv: FloatArray) -> FloatArray:
    """Least squares conformal map of a triangle mesh with disk topology to the plane.

    vertices  : (n, 3) float
    triangles : (t, 3) int
    pinned    : (2,) int vertices held at ``pinned_uv`` (2, 2) float
    returns   : (n, 2) float
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import spsolve

    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    p0, p1, p2 = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    e1 = p1 - p0
    l1 = np.linalg.norm(e1, axis=1)
    x_axis = e1 / l1[:, None]
    normal = np.cross(e1, p2 - p0)
    area2 = np.linalg.norm(normal, axis=1)
    y_axis = np.cross(normal / area2[:, None], x_axis)
    # local complex coordinates of the corners
    w = np.stack([np.zeros(len(t), complex), l1 + 0j,
                  np.einsum("ij,ij->i", p2 - p0, x_axis) + 1j * np.einsum("ij,ij->i", p2 - p0, y_axis)], axis=1)
    coefficient = np.stack([w[:, 2] - w[:, 1], w[:, 0] - w[:, 2], w[:, 1] - w[:, 0]], axis=1) / np.sqrt(area2)[:, None]
    rows = np.repeat(np.arange(len(t)), 3)
    cols = t.ravel()
    n = len(v)
    real = coo_matrix((coefficient.real.ravel(), (rows, cols)), shape=(len(t), n)).tocsc()
    imag = coo_matrix((coefficient.imag.ravel(), (rows, cols)), shape=(len(t), n)).tocsc()
    from scipy.sparse import bmat

    system = bmat([[real, -imag], [imag, real]]).tocsc()  # acts on [U; V]
    free = np.setdiff1d(np.arange(n), pinned)
    columns_free = np.concatenate([free, free + n])
    columns_pinned = np.concatenate([pinned, np.asarray(pinned) + n])
    a_free = system[:, columns_free]
    rhs = -system[:, columns_pinned] @ np.concatenate([pinned_uv[:, 0], pinned_uv[:, 1]])
    solution = spsolve((a_free.T @ a_free).tocsc(), a_free.T @ rhs)
    uv = np.zeros((n, 2))
    uv[free, 0] = solution[: len(free)]
    uv[free, 1] = solution[len(free):]
    uv[pinned] = pinned_uv
    return uv


def untangle(uv, triangles, rings: int = 3, rounds: int = 6) -> FloatArray:
    """Remove fold-overs of a planar map by re-solving folded patches with uniform (Tutte) weights.

    The ICT mouth corners have tiny, creased quads where LSCM can fold a few triangles; each
    folded patch (grown by ``rings``) is replaced by the convex-combination map with its border
    fixed, which is fold-free for a star-shaped border.

    uv        : (n, 2) float
    triangles : (t, 3) int
    returns   : (n, 2) float without negatively oriented triangles
    """
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import spsolve

    uv = np.array(uv, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    n = len(uv)
    pairs = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    adjacency = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64)
    for grow in range(rounds):
        bad = signed_areas_2d(uv, t) <= 0
        if not bad.any():
            return uv
        patch = np.zeros(n, bool)
        patch[np.unique(t[bad])] = True
        for _ in range(rings + grow):
            patch |= (adjacency @ patch.astype(np.float64)) > 0
        inner = np.flatnonzero(patch)
        laplacian = (diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency).tocsr()
        a = laplacian[inner][:, inner].tocsc()
        fixed = ~patch
        rhs = -(laplacian[inner][:, np.flatnonzero(fixed)] @ uv[fixed])
        uv[inner] = np.column_stack([spsolve(a, rhs[:, 0]), spsolve(a, rhs[:, 1])])
    bad = signed_areas_2d(uv, t) <= 0
    if bad.any():
        raise RuntimeError(f"the flat map of the face still folds {int(bad.sum())} triangles")
    return uv


def signed_areas_2d(uv, triangles) -> FloatArray:
    """(t,) float: signed areas of triangles in the plane (positive: counter-clockwise)."""
    a, b, c = uv[triangles[:, 0]], uv[triangles[:, 1]], uv[triangles[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def barycentric_2d(points, a, b, c) -> FloatArray:
    """(m, 3) float barycentric coordinates of 2D ``points`` in triangles (a, b, c) (each (m, 2))."""
    v0, v1, v2 = b - a, c - a, points - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    denominator = d00 * d11 - d01 * d01
    beta = (d11 * d20 - d01 * d21) / denominator
    gamma = (d00 * d21 - d01 * d20) / denominator
    return np.stack([1.0 - beta - gamma, beta, gamma], axis=1)


class PlanarLocator:
    """Point location in a planar triangulation (which triangle holds a 2D point).

    uv        : (n, 2) float
    triangles : (t, 3) int
    """

    def __init__(self, uv, triangles, candidates: int = 24):
        from scipy.spatial import cKDTree

        self.uv = np.asarray(uv, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.candidates = min(candidates, len(self.triangles))
        self.tree = cKDTree(self.uv[self.triangles].mean(axis=1))

    def locate(self, points) -> tuple[IntArray, FloatArray]:
        """((m,) int triangle or -1 when outside, (m, 3) float barycentric) of (m, 2) points."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        _, index = self.tree.query(p, k=self.candidates)
        tri = self.triangles[index]  # (m, k, 3)
        m, k = index.shape
        bary = barycentric_2d(np.repeat(p, k, axis=0), self.uv[tri[..., 0]].reshape(-1, 2),
                              self.uv[tri[..., 1]].reshape(-1, 2), self.uv[tri[..., 2]].reshape(-1, 2)).reshape(m, k, 3)
        worst = bary.min(axis=2)
        best = np.argmax(worst, axis=1)
        rows = np.arange(m)
        found = worst[rows, best] >= -1e-9
        result = np.where(found, index[rows, best], -1)
        bary_best = np.clip(bary[rows, best], 0.0, None)
        bary_best /= bary_best.sum(axis=1, keepdims=True)
        return result.astype(np.int64), bary_best


# ---------------------------------------------------------------------------- sizing and sampling
def spacing_field(points, source: SourceFace, base: float, diagonal: float) -> FloatArray:
    """(m,) float: wanted edge length at 3D ``points``: ``base`` far from the openings, finer near them."""
    from scipy.spatial import cKDTree

    opening = np.concatenate([source.loops[name] for name in ("eye_L", "eye_R", "mouth")])
    distance, _ = cKDTree(source.vertices[opening]).query(points)
    u = np.clip(distance / (OPENING_BLEND_DISTANCE * diagonal), 0.0, 1.0)
    smooth = u * u * (3.0 - 2.0 * u)
    return base * (OPENING_SPACING_RATIO + (1.0 - OPENING_SPACING_RATIO) * smooth)


def resample_loop(points, spacing_of, ratio: float) -> tuple[IntArray, FloatArray, int]:
    """Resample a closed polyline at a varying spacing, starting at its first point.

    points     : (k, 3) float loop corners
    spacing_of : function (m, 3) -> (m,) wanted spacing
    returns    : ((s,) int polyline segment of each sample, (s,) float parameter in [0, 1) on it,
                  s)
    """
    p = np.asarray(points)
    q = np.roll(p, -1, axis=0)
    length = np.linalg.norm(q - p, axis=1)
    mid = 0.5 * (p + q)
    density = length / (ratio * spacing_of(mid))  # samples per segment
    cumulative = np.concatenate([[0.0], np.cumsum(density)])
    count = max(int(round(cumulative[-1])), 3)
    targets = np.arange(count) * (cumulative[-1] / count)
    segment = np.clip(np.searchsorted(cumulative, targets, side="right") - 1, 0, len(p) - 1)
    parameter = (targets - cumulative[segment]) / np.where(density[segment] > 0, density[segment], 1.0)
    return segment.astype(np.int64), np.clip(parameter, 0.0, 1.0 - 1e-12), count


def triangle_samples(triangles_xyz) -> tuple[FloatArray, FloatArray, IntArray]:
    """Four quadrature points per triangle: barycentric (1/3,1/3,1/3) and the (2/3,1/6,1/6) family.

    triangles_xyz : (t, 3, 3) float
    returns       : ((4t, 3) float barycentric, (4t,) float area weight, (4t,) int triangle)
    """
    pattern = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    t = len(triangles_xyz)
    area = 0.5 * np.linalg.norm(np.cross(triangles_xyz[:, 1] - triangles_xyz[:, 0],
                                         triangles_xyz[:, 2] - triangles_xyz[:, 0]), axis=1)
    bary = np.tile(pattern, (t, 1))
    weight = np.repeat(area / 4.0, 4)
    tri = np.repeat(np.arange(t), 4)
    return bary, weight, tri


# ---------------------------------------------------------------------------- the coarse mesh
@dataclass(frozen=True)
class Embedding:
    """Points on the ICT region: triangle index and barycentric coordinates.

    triangle    : (m,) int   row of ``SourceFace.triangles``
    barycentric : (m, 3) float
    """

    triangle: IntArray
    barycentric: FloatArray

    def evaluate(self, values, triangles) -> np.ndarray:
        """(m, d) values interpolated from per-ICT-vertex ``values`` (n, d)."""
        corners = triangles[self.triangle]
        return np.einsum("mk,mkd->md", self.barycentric, values[corners])


def boundary_embedding(source: SourceFace, loop: IntArray, segment: IntArray, parameter: FloatArray) -> Embedding:
    """Embed points on ICT boundary edges (loop[segment] -> loop[segment + 1] at ``parameter``)."""
    a = loop[segment]
    b = np.roll(loop, -1)[segment]
    t = source.triangles
    half = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = len(source.vertices)
    lookup = {int(k): i for i, k in enumerate(half[:, 0] * n + half[:, 1])}
    rows = np.array([lookup[int(k)] for k in a * n + b], dtype=np.int64)
    triangle = rows % len(t)
    corner = rows // len(t)  # 0: edge (0,1), 1: (1,2), 2: (2,0)
    bary = np.zeros((len(a), 3))
    first = corner
    second = (corner + 1) % 3
    bary[np.arange(len(a)), first] = 1.0 - parameter
    bary[np.arange(len(a)), second] = parameter
    return Embedding(triangle, bary)


def build_coarse(source: SourceFace, target_vertices: int = TARGET_COARSE_VERTICES):
    """Remesh the ICT face mask into an isotropic triangle mesh of about ``target_vertices``.

    returns : dict with "triangles" (t, 3) int, "embedding" Embedding, "uv" (n, 2) float,
              "loops" dict name -> (k,) int, "flat" dict (uv of ICT region, fill data)
    """
    from scipy.spatial import Delaunay, cKDTree

    v, tri = source.vertices, source.triangles
    holes = [source.loops[name] for name in ("eye_R", "eye_L", "mouth")]
    filled_v, filled_t, first_fill = fill_holes(v, tri, holes)
    landmark_points = v[[MULTI_PIE_68[i] for _, i, _ in LANDMARKS]]
    diagonal = float(np.linalg.norm(np.ptp(landmark_points, axis=0)))
    # pin two midline points (nose tip, chin) on the u = 0 axis: a mirror-symmetric face gives a
    # mirror-symmetric map
    pins = np.array([MULTI_PIE_68[30], MULTI_PIE_68[8]])
    gap = float(np.linalg.norm(v[pins[0]] - v[pins[1]]))
    uv_all = lscm(filled_v, filled_t, pins, np.array([[0.0, 0.0], [0.0, -gap]]))
    if np.median(signed_areas_2d(uv_all, filled_t)) < 0:  # LSCM may come out mirrored
        uv_all[:, 0] *= -1.0
    uv_all = untangle(uv_all, filled_t)
    uv = uv_all[: len(v)]
    region_locator = PlanarLocator(uv_all, filled_t)
    rings = triangle_rings(tri)

    # surface samples (domain only) with their 3D area and conformal scale
    corners = v[tri]
    bary, weight3d, sample_tri = triangle_samples(corners)
    sample_xyz = np.einsum("mk,mkd->md", bary, corners[sample_tri])
    sample_uv = np.einsum("mk,mkd->md", bary, uv[tri][sample_tri])
    area2d = np.abs(signed_areas_2d(uv, tri))
    area3d = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    scale = np.sqrt(area3d / area2d)[sample_tri]  # 3D length per unit of flat length

    def count_for(base):
        h = spacing_field(sample_xyz, source, base, diagonal)
        interior = float(np.sum(weight3d / (np.sqrt(3.0) / 2.0 * h * h)))
        boundary = 0.0
        for loop in source.loops.values():
            _, _, c = resample_loop(v[loop], lambda p: spacing_field(p, source, base, diagonal), BOUNDARY_SPACING_RATIO)
            boundary += c
        # a boundary vertex covers about half the area of an interior one
        return interior + 0.5 * boundary

    low, high = 0.01 * diagonal, 0.5 * diagonal
    for _ in range(40):
        middle = np.sqrt(low * high)
        if count_for(middle) > target_vertices:
            low = middle
        else:
            high = middle
    base = np.sqrt(low * high)
    spacing = lambda p: spacing_field(p, source, base, diagonal)  # noqa: E731

    # boundary samples (fixed generators)
    loops_out, boundary_uv, boundary_embeddings, boundary_position = {}, [], [], {}
    offset = 0
    for name in ("rim", "eye_R", "eye_L", "mouth"):
        loop = source.loops[name]
        segment, parameter, count = resample_loop(v[loop], spacing, BOUNDARY_SPACING_RATIO)
        a, b = loop[segment], np.roll(loop, -1)[segment]
        boundary_uv.append((1 - parameter)[:, None] * uv[a] + parameter[:, None] * uv[b])
        boundary_embeddings.append(boundary_embedding(source, loop, segment, parameter))
        loops_out[name] = np.arange(offset, offset + count, dtype=np.int64)
        boundary_position[name] = segment + parameter  # position along the ICT loop
        offset += count
    boundary_uv = np.vstack(boundary_uv)
    n_boundary = len(boundary_uv)

    # interior generators: seeded sampling by density, then Lloyd iterations of a centroidal
    # Voronoi tessellation in the 3D metric (density h^-4 per area gives cells h wide); the
    # nearest site is searched among the flat neighbours only, so cells never jump across the
    # lips, and the centroid is taken in flat coordinates (it stays on the surface)
    h = spacing(sample_xyz)
    lloyd_weight = weight3d / h**4
    probability = weight3d / h**2
    probability /= probability.sum()
    interior_estimate = float(np.sum(weight3d / (np.sqrt(3.0) / 2.0 * h * h)))
    n_interior = max(int(round(interior_estimate - 0.5 * n_boundary)), 1)
    rng = np.random.default_rng(SEED)
    chosen = rng.choice(len(sample_uv), size=n_interior, replace=False, p=probability)
    generators = sample_uv[chosen].copy()
    generator_xyz = sample_xyz[chosen].copy()
    boundary_xyz = np.vstack([e.evaluate(v, tri) for e in boundary_embeddings])
    for _ in range(LLOYD_ITERATIONS):
        sites = np.vstack([boundary_uv, generators])
        sites_xyz = np.vstack([boundary_xyz, generator_xyz])
        _, near = cKDTree(sites).query(sample_uv, k=6)
        distance = np.linalg.norm(sites_xyz[near] - sample_xyz[:, None, :], axis=2)
        owner = near[np.arange(len(near)), np.argmin(distance, axis=1)]
        total = np.bincount(owner, weights=lloyd_weight, minlength=len(sites))
        cx = np.bincount(owner, weights=lloyd_weight * sample_uv[:, 0], minlength=len(sites))
        cy = np.bincount(owner, weights=lloyd_weight * sample_uv[:, 1], minlength=len(sites))
        moved = total[n_boundary:] > 0
        centroid = np.stack([cx, cy], axis=1)[n_boundary:][moved] / total[n_boundary:][moved, None]
        generators[moved] = centroid
        where, bary_where = region_locator.locate(generators)
        on_face = (where >= 0) & (where < first_fill)
        generator_xyz[on_face] = np.einsum("mk,mkd->md", bary_where[on_face], corners[where[on_face]])
    # keep interior generators inside the domain and away from the boundary samples
    triangle_of, _ = region_locator.locate(generators)
    inside = (triangle_of >= 0) & (triangle_of < first_fill)
    generators, triangle_of = generators[inside], triangle_of[inside]
    _, bary_of = region_locator.locate(generators)
    xyz = np.einsum("mk,mkd->md", bary_of, corners[triangle_of])
    local_scale = np.sqrt(area3d / area2d)[triangle_of]
    distance, _ = cKDTree(boundary_uv).query(generators)
    generators = generators[distance * local_scale > BOUNDARY_CLEARANCE * spacing(xyz)]

    points_uv = np.vstack([boundary_uv, generators])
    triangle_of, bary_of = region_locator.locate(generators)
    interior_embedding = Embedding(triangle_of, bary_of)

    points_xyz = np.vstack([boundary_xyz, interior_embedding.evaluate(v, tri)])
    hole_ghosts = uv_all[filled_t[first_fill:]].mean(axis=1)
    spacing_uv = spacing(points_xyz[:n_boundary]) / np.sqrt(area3d / area2d)[np.concatenate(
        [e.triangle for e in boundary_embeddings])]
    distance, nearest = cKDTree(boundary_uv).query(hole_ghosts)
    hole_ghosts = hole_ghosts[distance > 0.75 * spacing_uv[nearest]]
    segments = np.concatenate([np.stack([loop, np.roll(loop, -1)], axis=1) for loop in loops_out.values()])
    embedding = Embedding(np.concatenate([e.triangle for e in boundary_embeddings] + [interior_embedding.triangle]),
                          np.vstack([e.barycentric for e in boundary_embeddings] + [interior_embedding.barycentric]))
    for cleanup in range(CLEANUP_ROUNDS + 1):
        points_xyz, points_uv = embedding.evaluate(v, tri), embedding.evaluate(uv, tri)
        triangles = constrained_delaunay(points_uv, segments, hole_ghosts)
        triangles = domain_triangles(triangles, segments, points_uv, region_locator, first_fill)
        triangles = flip_to_delaunay_3d(triangles, points_xyz, points_uv, segments)
        for _ in range(RELAX_ROUNDS):
            embedding = relax_interior(source, triangles, embedding, np.arange(len(points_uv)) >= n_boundary, uv,
                                       rings)
            points_xyz = embedding.evaluate(v, tri)
            points_uv = embedding.evaluate(uv, tri)
            triangles = flip_to_delaunay_3d(triangles, points_xyz, points_uv, segments)
        # the creased mouth corners can still hold a sliver: drop its interior vertex and redo
        drop = sliver_vertices(points_xyz, triangles, n_boundary, CLEANUP_MIN_ANGLE)
        if len(drop) == 0 or cleanup == CLEANUP_ROUNDS:
            break
        keep = np.setdiff1d(np.arange(len(points_uv)), drop)
        embedding = Embedding(embedding.triangle[keep], embedding.barycentric[keep])
    triangles = triangles[np.lexsort((triangles[:, 2], triangles[:, 1], triangles[:, 0]))]
    return {"triangles": triangles.astype(np.int64), "embedding": embedding, "uv": points_uv,
            "loops": loops_out, "loop_positions": boundary_position, "base_spacing": base, "diagonal": diagonal,
            "region_uv": uv, "region_locator": region_locator, "first_fill": first_fill, "rings": rings}


def facing(xyz, triangles, source: SourceFace, embedding: Embedding) -> FloatArray:
    """(t,) float: cosine between each triangle's normal and the ICT normal under its corners."""
    from faceapp.core.geometry import triangle_normals

    ict_normals = triangle_normals(source.vertices, source.triangles)
    under = ict_normals[embedding.triangle[triangles]].sum(axis=1)
    under /= np.maximum(np.linalg.norm(under, axis=1, keepdims=True), 1e-300)
    return np.einsum("ij,ij->i", triangle_normals(xyz, triangles), under)


def triangle_min_angles(xyz, triangles) -> FloatArray:
    """(t,) float: smallest angle of every triangle, degrees."""
    p = xyz[triangles]
    out = []
    for i in range(3):
        u, w = p[:, (i + 1) % 3] - p[:, i], p[:, (i + 2) % 3] - p[:, i]
        cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        out.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.min(out, axis=0)


def folds(embedding: Embedding, triangles, source: SourceFace, region_uv) -> np.ndarray:
    """(t,) bool: triangles folded in the flat map or facing against the ICT surface."""
    flat = embedding.evaluate(region_uv, source.triangles)
    xyz = embedding.evaluate(source.vertices, source.triangles)
    return (signed_areas_2d(flat, triangles) <= 0) | (facing(xyz, triangles, source, embedding) <= 0)


def sliver_vertices(xyz, triangles, n_fixed: int, min_angle: float) -> IntArray:
    """Interior vertices to remove so triangles with an angle under ``min_angle`` (degrees) go away.

    For each such triangle: the movable end of its shortest edge when that edge is short (a
    needle), else the vertex at its obtuse angle (a cap); vertices below ``n_fixed`` are never
    chosen. returns : (k,) int sorted unique
    """
    p = xyz[triangles]
    edge = np.stack([p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0]], axis=1)  # opposite each corner
    length = np.linalg.norm(edge, axis=2)
    cos = np.stack([np.einsum("ij,ij->i", -edge[:, (i + 1) % 3], edge[:, (i + 2) % 3]) /
                    (length[:, (i + 1) % 3] * length[:, (i + 2) % 3]) for i in range(3)], axis=1)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    bad = np.flatnonzero(angle.min(axis=1) < min_angle)
    chosen = []
    for i in bad:
        corners = triangles[i]
        short = int(np.argmin(length[i]))
        if length[i].min() < 0.5 * np.median(length[i]):
            ends = [corners[(short + 1) % 3], corners[(short + 2) % 3]]
            options = [c for c in ends if c >= n_fixed]
        else:
            options = [corners[int(np.argmax(angle[i]))]] if corners[int(np.argmax(angle[i]))] >= n_fixed else []
        if not options:
            options = [c for c in corners if c >= n_fixed]
        if options:
            chosen.append(max(options))
    return np.unique(np.array(chosen, dtype=np.int64))


def relax_interior(source: SourceFace, triangles, embedding: Embedding, movable, region_uv, rings,
                   steps: int = RELAX_STEPS, rate: float = 0.5) -> Embedding:
    """Tangential Laplacian relaxation of the ``movable`` vertices, kept on the ICT surface.

    Each step moves every movable vertex half way toward the mean of its neighbours, within its
    tangent plane, then projects it back onto the ICT face near where it was; a move that would
    fold a triangle (in the flat map or against the ICT surface normal) is undone.

    triangles : (t, 3) int, movable : (n,) bool, region_uv : (n_ict, 2) float,
    rings : :func:`triangle_rings` of the ICT region
    """
    from faceapp.core.geometry import vertex_normals

    v, tri = source.vertices, source.triangles
    t = np.asarray(triangles)
    n = len(embedding.triangle)
    pairs = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    pairs = np.unique(np.sort(pairs, axis=1), axis=0)
    degree = np.bincount(pairs.ravel(), minlength=n).astype(np.float64)
    current = embedding
    for _ in range(steps):
        xyz = current.evaluate(v, tri)
        flat = current.evaluate(region_uv, tri)
        total = np.zeros_like(xyz)
        np.add.at(total, pairs[:, 0], xyz[pairs[:, 1]])
        np.add.at(total, pairs[:, 1], xyz[pairs[:, 0]])
        move = total / degree[:, None] - xyz
        normal = vertex_normals(xyz, t)
        move -= np.einsum("ij,ij->i", move, normal)[:, None] * normal
        free = np.flatnonzero(movable)
        moved = project_near(xyz[free] + rate * move[free], current.triangle[free], source, rings)
        triangle = current.triangle.copy()
        bary = current.barycentric.copy()
        triangle[free], bary[free] = moved.triangle, moved.barycentric
        candidate = Embedding(triangle, bary)
        folded = folds(candidate, t, source, region_uv) & ~folds(current, t, source, region_uv)
        if folded.any():
            undo = np.unique(t[folded])
            undo = undo[np.asarray(movable)[undo]]
            triangle[undo], bary[undo] = current.triangle[undo], current.barycentric[undo]
            candidate = Embedding(triangle, bary)
        current = candidate
    return current


# ---------------------------------------------------------------------------- triangulation
def _edge_key(a, b, n: int):
    return np.minimum(a, b) * n + np.maximum(a, b)


def _edge_triangles(triangles) -> dict:
    """Undirected edge key -> list of (triangle, corner opposite the edge)."""
    t = np.asarray(triangles)
    n = int(t.max()) + 1
    table: dict[int, list] = {}
    for corner in range(3):
        a, b = t[:, (corner + 1) % 3], t[:, (corner + 2) % 3]
        for index, key in enumerate(_edge_key(a, b, n).tolist()):
            table.setdefault(key, []).append((index, corner))
    return table


def _segments_cross(p, q, r, s) -> bool:
    """True when 2D segments pq and rs cross in their interiors."""
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return (orient(p, q, r) * orient(p, q, s) < 0) and (orient(r, s, p) * orient(r, s, q) < 0)


def constrained_delaunay(points, segments, ghosts) -> IntArray:
    """Delaunay triangulation of 2D ``points`` that contains every constraint segment.

    ``ghosts`` (g, 2) are extra points inside the holes that keep edges from spanning them;
    triangles touching a ghost are dropped. Segments missing from the Delaunay triangulation
    are recovered by flipping the edges that cross them (Lawson's recovery, enough for the
    nearly-Delaunay boundaries here).

    points   : (n, 2) float
    segments : (s, 2) int
    returns  : (t, 3) int counter-clockwise triangles (still including the holes' outside)
    """
    from scipy.spatial import Delaunay

    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    triangles = Delaunay(np.vstack([p, ghosts]) if len(ghosts) else p).simplices
    triangles = triangles[(triangles < n).all(axis=1)].astype(np.int64)
    triangles[signed_areas_2d(p, triangles) < 0] = triangles[signed_areas_2d(p, triangles) < 0][:, [0, 2, 1]]
    existing = set(_edge_key(triangles[:, [0, 1, 2]].ravel(), triangles[:, [1, 2, 0]].ravel(), n).tolist())
    segments = np.asarray(segments)
    missing = ~np.isin(_edge_key(segments[:, 0], segments[:, 1], n), list(existing))
    for a, b in segments[missing].tolist():
        for _ in range(50):
            table = _edge_triangles(triangles)
            if _edge_key(a, b, n) in table:
                break
            crossing = None
            for key, users in table.items():
                if len(users) != 2:
                    continue
                c, d = divmod(key, n)
                if a in (c, d) or b in (c, d):
                    continue
                if _segments_cross(p[a], p[b], p[c], p[d]):
                    (t0, k0), (t1, k1) = users
                    e, f = triangles[t0, k0], triangles[t1, k1]
                    candidate = np.array([[e, c, f], [f, d, e]])
                    candidate[signed_areas_2d(p, candidate) < 0] = candidate[signed_areas_2d(p, candidate) < 0][:, [0, 2, 1]]
                    if np.all(np.abs(signed_areas_2d(p, candidate)) > 0) and _convex_quad(p, c, e, d, f):
                        crossing = (t0, t1, candidate)
                        break
            if crossing is None:
                raise RuntimeError(f"cannot recover boundary segment {a}-{b}")
            t0, t1, candidate = crossing
            triangles[[t0, t1]] = candidate
    return triangles


def _convex_quad(p, c, e, d, f) -> bool:
    """True when the quad with diagonal cd and opposite corners e, f is strictly convex."""
    return _segments_cross(p[c], p[d], p[e], p[f])


def domain_triangles(triangles, segments, points, locator: PlanarLocator, first_fill: int) -> IntArray:
    """The triangles inside the face domain: flood fill from the triangles whose centroid lies on
    the face, never crossing a constraint segment.

    triangles : (t, 3) int, segments : (s, 2) int, points : (n, 2) float
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = np.asarray(triangles)
    n = len(points)
    constrained = set(_edge_key(np.asarray(segments)[:, 0], np.asarray(segments)[:, 1], n).tolist())
    rows, cols = [], []
    for key, users in _edge_triangles(t).items():
        if len(users) == 2 and key not in constrained:
            rows.append(users[0][0])
            cols.append(users[1][0])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(t), len(t)))
    _, label = connected_components(graph, directed=False)
    where, _ = locator.locate(np.asarray(points)[t].mean(axis=1))
    on_face = (where >= 0) & (where < first_fill)
    votes_in = np.bincount(label, weights=on_face.astype(float), minlength=label.max() + 1)
    votes_all = np.bincount(label, minlength=label.max() + 1)
    inside_labels = np.flatnonzero(votes_in > 0.5 * votes_all)
    return t[np.isin(label, inside_labels)]


def _opposite_angles(xyz, apex, c, d) -> FloatArray:
    """(m,) float: angle at ``apex`` in triangles (apex, c, d) of 3D points ``xyz``."""
    u, w = xyz[c] - xyz[apex], xyz[d] - xyz[apex]
    cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _shared_edges(triangles, n: int):
    """Edges used by two triangles: (keys, t0, k0, t1, k1) with k the corner opposite the edge,
    and the set of every edge key."""
    t = np.asarray(triangles)
    count = len(t)
    corner = np.repeat(np.arange(3), count)
    tri = np.tile(np.arange(count), 3)
    key = _edge_key(t[tri, (corner + 1) % 3], t[tri, (corner + 2) % 3], n)
    order = np.argsort(key, kind="stable")
    ordered = key[order]
    same = np.flatnonzero(ordered[1:] == ordered[:-1])
    i0, i1 = order[same], order[same + 1]
    return ordered[same], tri[i0], corner[i0], tri[i1], corner[i1], set(ordered.tolist())


def flip_to_delaunay_3d(triangles, xyz, uv, segments, max_passes: int = 50) -> IntArray:
    """Flip interior edges whose opposite 3D angles sum to more than pi (intrinsic Delaunay
    criterion on the 3D triangles), keeping constraint segments and the flat map fold-free.

    triangles : (t, 3) int, xyz : (n, 3) float, uv : (n, 2) float, segments : (s, 2) int
    """
    t = np.array(triangles, dtype=np.int64)
    n = len(xyz)
    constrained = _edge_key(np.asarray(segments)[:, 0], np.asarray(segments)[:, 1], n)
    for _ in range(max_passes):
        keys, t0, k0, t1, k1, existing = _shared_edges(t, n)
        c, d = keys // n, keys % n
        e, f = t[t0, k0], t[t1, k1]
        total = _opposite_angles(xyz, e, c, d) + _opposite_angles(xyz, f, c, d)
        candidates = np.flatnonzero((total > np.pi + 1e-9) & ~np.isin(keys, constrained))
        candidates = candidates[np.argsort(-total[candidates], kind="stable")]  # worst first
        touched = np.zeros(len(t), bool)
        flips = 0
        for i in candidates.tolist():
            if touched[t0[i]] or touched[t1[i]]:
                continue
            ci, di, ei, fi = int(c[i]), int(d[i]), int(e[i]), int(f[i])
            if int(_edge_key(ei, fi, n)) in existing or not _convex_quad(uv, ci, ei, di, fi):
                continue
            new = np.array([[ei, fi, ci], [fi, ei, di]])
            wrong = signed_areas_2d(uv, new) < 0
            new[wrong] = new[wrong][:, [0, 2, 1]]
            t[t0[i]], t[t1[i]] = new
            touched[[t0[i], t1[i]]] = True
            existing.add(int(_edge_key(ei, fi, n)))
            flips += 1
        if flips == 0:
            break
    return t


# ---------------------------------------------------------------------------- the dense level
def unique_edges(triangles) -> IntArray:
    """(e, 2) int: sorted unique undirected edges of (t, 3) triangles, lexicographic order."""
    t = np.asarray(triangles, dtype=np.int64)
    pairs = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    return np.unique(pairs, axis=0)


def midpoint_subdivision(triangles, n_vertices: int):
    """One midpoint subdivision: every edge gets a vertex, every triangle becomes four.

    triangles : (t, 3) int coarse triangles
    returns   : ((4t, 3) int dense triangles, (e, 2) int coarse edge of each new vertex,
                 scipy.sparse.csr_matrix (n + e, n) stencil: coarse vertices first, then one
                 vertex per edge at the edge's midpoint)
    """
    from scipy.sparse import csr_matrix

    t = np.asarray(triangles, dtype=np.int64)
    edges = unique_edges(t)
    key = edges[:, 0] * n_vertices + edges[:, 1]

    def edge_vertex(a, b):
        k = np.minimum(a, b) * n_vertices + np.maximum(a, b)
        return n_vertices + np.searchsorted(key, k)

    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    ab, bc, ca = edge_vertex(a, b), edge_vertex(b, c), edge_vertex(c, a)
    dense = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                            np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    n_dense = n_vertices + len(edges)
    rows = np.concatenate([np.arange(n_vertices), np.repeat(np.arange(n_vertices, n_dense), 2)])
    cols = np.concatenate([np.arange(n_vertices), edges.ravel()])
    data = np.concatenate([np.ones(n_vertices), np.full(2 * len(edges), 0.5)])
    stencil = csr_matrix((data, (rows, cols)), shape=(n_dense, n_vertices))
    return dense, edges, stencil


def triangle_rings(triangles, rings: int = PROJECTION_RINGS):
    """(t, t) bool csr_matrix: triangles within ``rings`` steps of each other (sharing a vertex per step)."""
    from scipy.sparse import csr_matrix, identity

    t = np.asarray(triangles)
    incidence = csr_matrix((np.ones(t.size), (np.repeat(np.arange(len(t)), 3), t.ravel())))
    step = ((incidence @ incidence.T) > 0).astype(np.int8).tocsr()
    reach = identity(len(t), dtype=np.int8, format="csr")
    for _ in range(rings):
        reach = ((reach @ step) > 0).astype(np.int8).tocsr()
    return reach


def project_near(points, seeds, source: SourceFace, rings) -> Embedding:
    """Closest points on the ICT region to 3D ``points``, each searched only among the ICT
    triangles within a few rings of its ``seeds`` (so it never jumps to the other lip, lid or
    along a crease).

    points : (m, 3) float
    seeds  : (m, s) int ICT triangles near each point (e.g. where an edge's ends are embedded)
    rings  : :func:`triangle_rings` of the ICT region
    """
    import trimesh

    p = np.asarray(points, dtype=np.float64)
    seeds = np.asarray(seeds, dtype=np.int64).reshape(len(p), -1)
    queries, candidates = [], []
    for column in range(seeds.shape[1]):
        block = rings[seeds[:, column]].tocoo()
        queries.append(block.row)
        candidates.append(block.col)
    query = np.concatenate(queries).astype(np.int64)
    candidate = np.concatenate(candidates).astype(np.int64)
    order = np.lexsort((candidate, query))
    query, candidate = query[order], candidate[order]
    corners = source.vertices[source.triangles[candidate]]
    closest = trimesh.triangles.closest_point(corners, p[query])
    distance = np.linalg.norm(closest - p[query], axis=1)
    # per query: the candidate with the smallest distance (ties: the lowest triangle index)
    order = np.lexsort((candidate, distance, query))
    first = order[np.concatenate([[0], np.flatnonzero(np.diff(query[order])) + 1])]
    if len(first) != len(p):
        raise RuntimeError("a point has no candidate triangle")
    bary = trimesh.triangles.points_to_barycentric(corners[first], closest[first])
    bary = np.clip(bary, 0.0, None)
    return Embedding(candidate[first], bary / bary.sum(axis=1, keepdims=True))


def project_on_bisector(a, b, seeds, source: SourceFace, rings) -> Embedding:
    """For each edge (a, b): the point of the ICT face on the edge's bisector plane nearest to
    the edge's midpoint, searched among the ICT triangles near ``seeds``.

    Unlike the plain closest point, it stays equally far from both ends, so a midpoint over a
    tight fold (mouth corners, nostrils) cannot slide toward one end and leave thin triangles.
    Falls back to the closest point when no nearby triangle crosses the plane.

    a, b  : (m, 3) float edge ends
    seeds : (m, s) int ICT triangles near each edge
    """
    import trimesh

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    middle = 0.5 * (a + b)
    axis = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    seeds = np.asarray(seeds, dtype=np.int64).reshape(len(a), -1)
    blocks = [rings[seeds[:, column]].tocoo() for column in range(seeds.shape[1])]
    query = np.concatenate([blk.row for blk in blocks]).astype(np.int64)
    candidate = np.concatenate([blk.col for blk in blocks]).astype(np.int64)
    corners = source.vertices[source.triangles[candidate]]  # (k, 3, 3)
    side = np.einsum("kcd,kd->kc", corners - middle[query][:, None, :], axis[query])  # signed distances
    crossings = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        si, sj = side[:, i], side[:, j]
        crosses = (si * sj <= 0) & (si != sj)
        t = np.where(crosses, si / np.where(si != sj, si - sj, 1.0), 0.0)
        point = corners[:, i] + t[:, None] * (corners[:, j] - corners[:, i])
        crossings.append(np.where(crosses[:, None], point, np.nan))
    crossings = np.stack(crossings, axis=1)  # (k, 3, 3): up to two valid crossing points
    valid = ~np.isnan(crossings[..., 0])
    straddles = valid.sum(axis=1) >= 2
    first = np.argmax(valid, axis=1)
    last = 2 - np.argmax(valid[:, ::-1], axis=1)
    rows = np.arange(len(candidate))
    p, q = crossings[rows, first], crossings[rows, last]
    d = q - p
    length2 = np.einsum("ij,ij->i", d, d)
    m = middle[query]
    t = np.clip(np.einsum("ij,ij->i", np.nan_to_num(m - p), np.nan_to_num(d)) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    point = p + t[:, None] * d
    distance = np.where(straddles, np.linalg.norm(np.nan_to_num(point - m, nan=np.inf), axis=1), np.inf)
    order = np.lexsort((candidate, distance, query))
    starts = np.concatenate([[0], np.flatnonzero(np.diff(query[order])) + 1])
    best = order[starts]
    result_triangle = np.full(len(a), -1, dtype=np.int64)
    result_triangle[query[best]] = np.where(np.isfinite(distance[best]), candidate[best], -1)
    result_point = np.zeros((len(a), 3))
    result_point[query[best]] = point[best]
    missing = np.flatnonzero(result_triangle < 0)
    found = np.flatnonzero(result_triangle >= 0)
    out_triangle = result_triangle.copy()
    bary = np.zeros((len(a), 3))
    if len(found):
        bary[found] = trimesh.triangles.points_to_barycentric(
            source.vertices[source.triangles[result_triangle[found]]], result_point[found])
    if len(missing):
        fallback = project_near(middle[missing], seeds[missing], source, rings)
        out_triangle[missing], bary[missing] = fallback.triangle, fallback.barycentric
    bary = np.clip(bary, 0.0, None)
    return Embedding(out_triangle, bary / bary.sum(axis=1, keepdims=True))


def project_to_loop(points, loop_xyz, start: FloatArray, stop: FloatArray) -> FloatArray:
    """Closest points on the closed ICT polyline ``loop_xyz`` (k, 3), each searched only on the
    arc from loop position ``start`` to ``stop`` (segment + fraction, increasing, may wrap).

    returns : (m,) float loop positions of the closest points
    """
    k = len(loop_xyz)
    out = np.empty(len(points))
    nxt = np.roll(loop_xyz, -1, axis=0)
    for i, point in enumerate(points):
        first, last = int(np.floor(start[i])), int(np.floor(stop[i]))
        if stop[i] < start[i]:
            last += k
        segments = np.arange(first, last + 1) % k
        a, b = loop_xyz[segments], nxt[segments]
        d = b - a
        t = np.clip(np.einsum("ij,ij->i", point - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
        lo = np.where(np.arange(len(segments)) == 0, start[i] - np.floor(start[i]), 0.0)
        hi = np.where(np.arange(len(segments)) == len(segments) - 1, stop[i] - np.floor(stop[i]), 1.0)
        hi = np.where(hi <= lo, 1.0, hi) if len(segments) == 1 else hi
        t = np.clip(t, lo, hi)
        distance = np.linalg.norm(a + t[:, None] * d - point, axis=1)
        j = int(np.argmin(distance))
        out[i] = segments[j] + t[j]
    return out


def build_dense(source: SourceFace, coarse: dict):
    """The dense level: one midpoint subdivision of the coarse mesh, projected onto the ICT face.

    returns : dict with "triangles", "embedding", "loops", "upsample", "edges"
    """
    v, tri = source.vertices, source.triangles
    c_tri = coarse["triangles"]
    c_xyz = coarse["embedding"].evaluate(v, tri)
    n = len(c_xyz)
    d_tri, edges, stencil = midpoint_subdivision(c_tri, n)
    midpoint = 0.5 * (c_xyz[edges[:, 0]] + c_xyz[edges[:, 1]])
    ends = coarse["embedding"].triangle[edges]
    embedding = project_on_bisector(c_xyz[edges[:, 0]], c_xyz[edges[:, 1]], ends, source, coarse["rings"])
    triangle, bary = embedding.triangle.copy(), embedding.barycentric.copy()
    edge_index = {(int(a), int(b)): i for i, (a, b) in enumerate(edges.tolist())}
    loops = {}
    for name, loop in coarse["loops"].items():
        nxt = np.roll(loop, -1)
        which = np.array([edge_index[(min(a, b), max(a, b))] for a, b in zip(loop.tolist(), nxt.tolist())])
        position = coarse["loop_positions"][name]
        ict_loop = source.loops[name]
        on_loop = project_to_loop(midpoint[which], v[ict_loop], position, np.roll(position, -1))
        segment = np.floor(on_loop).astype(np.int64) % len(ict_loop)
        boundary = boundary_embedding(source, ict_loop, segment, on_loop - np.floor(on_loop))
        triangle[which], bary[which] = boundary.triangle, boundary.barycentric
        loops[name] = np.stack([loop, n + which], axis=1).ravel()
    coarse_part = coarse["embedding"]
    full = Embedding(np.concatenate([coarse_part.triangle, triangle]), np.vstack([coarse_part.barycentric, bary]))
    # closest points can jump along the creases of the mouth corners; a light tangential
    # relaxation of the interior edge vertices (coarse and boundary vertices fixed) evens them out
    movable = np.arange(len(full.triangle)) >= n
    movable[np.concatenate(list(loops.values()))] = False
    full = relax_interior(source, d_tri, full, movable, coarse["region_uv"], coarse["rings"],
                          steps=DENSE_RELAX_STEPS)
    return {"triangles": d_tri, "embedding": full, "loops": loops, "upsample": stencil, "edges": edges}


# ---------------------------------------------------------------------------- data on the levels
def landmark_embedding(level_xyz, level_triangles, points) -> tuple[IntArray, FloatArray]:
    """Closest point of each (m, 3) point on a level: ((m,) int triangle, (m, 3) float barycentric)."""
    import trimesh

    mesh = trimesh.Trimesh(level_xyz, level_triangles, process=False)
    closest, _, triangle = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(level_xyz[level_triangles[triangle]], closest)
    bary = np.clip(bary, 0.0, None)
    return triangle.astype(np.int64), bary / bary.sum(axis=1, keepdims=True)


def arkit_name(shape: str) -> str | None:
    """The ARKit blendshape of an ICT shape (``mouthSmile_L`` -> ``mouthSmileLeft``), or None."""
    if shape in ARKIT_MISSING:
        return None
    if shape in ARKIT_BILATERAL:
        return ARKIT_BILATERAL[shape]
    if shape.endswith("_L"):
        return shape[:-2] + "Left"
    if shape.endswith("_R"):
        return shape[:-2] + "Right"
    return shape


def au_table(shapes: tuple[str, ...]) -> list[dict]:
    """Every AU the ICT shapes support, bilateral entries followed by their L and R variants.

    returns : list of {"key", "au", "name", "side", "shapes", "arkit", "arkit_shapes", "note"}
    """
    entries = []

    def add(key, au, side, weights, note=None, name=None):
        missing = [s for s in weights if s not in shapes]
        if missing:
            raise ValueError(f"AU table refers to missing shapes {missing}")
        arkit_shapes: dict[str, float] = {}
        complete = True
        for shape, weight in weights.items():
            arkit = arkit_name(shape)
            if arkit is None:
                complete = False
                continue
            arkit_shapes[arkit] = weight
        # a unilateral half of a bilateral ARKit shape (browInnerUp) has no ARKit equivalent
        if side != "both" and any(s in ARKIT_BILATERAL for s in weights):
            arkit_shapes, complete = {}, False
        single = next(iter(arkit_shapes)) if complete and len(arkit_shapes) == 1 else None
        entry = {"key": key, "au": au, "name": name or FACS_NAMES[au], "side": side,
                 "shapes": {s: float(w) for s, w in weights.items()}, "arkit": single,
                 "arkit_shapes": arkit_shapes if complete else {}}
        if note:
            entry["note"] = note
        entries.append(entry)

    for au, source in AU_SOURCES:
        if source.endswith("_*"):
            stem = source[:-2]
            add(f"AU{au}", au, "both", {f"{stem}_L": 1.0, f"{stem}_R": 1.0})
            add(f"AU{au}L", au, "L", {f"{stem}_L": 1.0})
            add(f"AU{au}R", au, "R", {f"{stem}_R": 1.0})
        elif "|" in source:
            shape, side = source.split("|")
            add(f"AU{au}{side}", au, side, {shape: 1.0},
                name=f"{FACS_NAMES[au]} ({'left' if side == 'L' else 'right'})")
        else:
            add(f"AU{au}", au, "both", {s: 1.0 for s in source.split("+")})
    note = ("alternative AU6 source: cheekRaiser is nearly cheekSquint's motion (correlation 0.97) but "
            "about 14% stronger on the cheek and lower lid and without cheekSquint's small motion above "
            "the eye; AU6 follows the ICT README (cheekSquint)")
    add("AU6-raiser", 6, "both", {"cheekRaiser_L": 1.0, "cheekRaiser_R": 1.0}, note)
    add("AU6L-raiser", 6, "L", {"cheekRaiser_L": 1.0}, note)
    add("AU6R-raiser", 6, "R", {"cheekRaiser_R": 1.0}, note)
    return entries


def triangle_quality(xyz, triangles) -> dict:
    """Angle and aspect statistics of a triangle mesh (degrees; aspect = longest / shortest edge)."""
    p = xyz[triangles]
    edge = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], axis=1)
    length = np.linalg.norm(edge, axis=2)
    angles = []
    for i in range(3):
        u, w = -edge[:, (i + 2) % 3], edge[:, i]
        cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    angles = np.stack(angles, axis=1)
    smallest = angles.min(axis=1)
    aspect = length.max(axis=1) / length.min(axis=1)
    return {"min_angle": round(float(smallest.min()), 3), "min_angle_p1": round(float(np.percentile(smallest, 1)), 3),
            "min_angle_median": round(float(np.median(smallest)), 3), "max_angle": round(float(angles.max()), 3),
            "aspect_max": round(float(aspect.max()), 3), "aspect_median": round(float(np.median(aspect)), 3),
            "edge_length_median_cm": round(float(np.median(length)), 4)}


def build(data: Path) -> dict:
    """Everything the resources hold, as arrays and JSON-ready dicts (nothing written)."""
    data = Path(data)
    source = read_source_face(data)
    coarse = build_coarse(source)
    dense = build_dense(source, coarse)
    names = shape_names(data)
    folder = data / "FaceXModel"
    ict_neutral = source.vertices
    deviations_ict = []
    for name in names:
        shape = read_obj_vertices(folder / f"{name}.obj")
        if len(shape) != source.n_ict_vertices:
            raise ValueError(f"{name}.obj has {len(shape)} vertices, the neutral {source.n_ict_vertices}")
        deviations_ict.append(shape[:NARROW_VERTICES] - ict_neutral)
    deviations_ict = np.stack(deviations_ict)
    landmark_vertices = np.array([MULTI_PIE_68[i] for _, i, _ in LANDMARKS], dtype=np.int64)
    arrays = {"ict_region_triangles": source.triangles.astype(np.int32),
              "landmark_ict_vertices": landmark_vertices.astype(np.int32)}
    levels_info = {}
    for level_name, level in (("coarse", coarse), ("dense", dense)):
        emb: Embedding = level["embedding"]
        xyz = emb.evaluate(ict_neutral, source.triangles)
        triangles = level["triangles"]
        corners = source.triangles[emb.triangle]
        deviations = np.einsum("nk,snkd->snd", emb.barycentric, deviations_ict[:, corners])
        lm_tri, lm_bary = landmark_embedding(xyz, triangles, ict_neutral[landmark_vertices])
        prefix = f"{level_name}_"
        arrays.update({
            prefix + "neutral": xyz,
            prefix + "triangles": triangles.astype(np.int32),
            prefix + "deviations": deviations.astype(np.float32),
            prefix + "ict_triangles": emb.triangle.astype(np.int32),
            prefix + "ict_barycentric": emb.barycentric,
            prefix + "landmark_triangles": lm_tri.astype(np.int32),
            prefix + "landmark_barycentric": lm_bary,
            prefix + "rim": level["loops"]["rim"].astype(np.int32),
        })
        for opening in ("mouth", "eye_L", "eye_R"):
            loop = level["loops"][opening]
            loop = np.roll(loop, -int(np.argmin(xyz[loop, 0])))
            arrays[prefix + f"opening_{opening}"] = loop.astype(np.int32)
            upper, lower = loop_sides(xyz, loop)
            arrays[prefix + f"side_{opening}_upper"] = upper.astype(np.int32)
            arrays[prefix + f"side_{opening}_lower"] = lower.astype(np.int32)
        levels_info[level_name] = {
            "vertices": int(len(xyz)), "triangles": int(len(triangles)),
            "boundary_vertices": {k: int(len(v)) for k, v in level["loops"].items()},
            "neutral_mesh": f"neutral_{level_name}.obj", "quality": triangle_quality(xyz, triangles)}
    upsample = dense["upsample"].tocsr()
    arrays.update({"upsample_indptr": upsample.indptr.astype(np.int32), "upsample_indices": upsample.indices.astype(np.int32),
                   "upsample_data": upsample.data.astype(np.float64),
                   "upsample_shape": np.array(upsample.shape, dtype=np.int32)})
    landmarks = [{"name": name, "multi_pie": mp, "region": region, "ict_vertex": int(MULTI_PIE_68[mp]),
                  "ict_position_cm": [round(float(x), 6) for x in ict_neutral[MULTI_PIE_68[mp]]]}
                 for name, mp, region in LANDMARKS]
    metadata = {
        "format": "faceapp-template", "version": FORMAT_VERSION,
        "source": {"name": "ICT-FaceKit (ICT Face Model Light)", "licence": "MIT", "notice": "LICENSE-ICT-FaceKit.txt",
                   "units": "cm", "up": "+Y", "forward": "+Z",
                   "region": {"vertices": [0, NARROW_VERTICES - 1], "polygons": [0, NARROW_POLYGONS - 1],
                              "name": "narrow face area", "triangulation": "fan of each quad (0, k+1, k+2)"}},
        "shape_names": list(names), "levels": levels_info,
        "build": {"target_coarse_vertices": TARGET_COARSE_VERTICES, "opening_spacing_ratio": OPENING_SPACING_RATIO,
                  "opening_blend_distance": OPENING_BLEND_DISTANCE, "boundary_spacing_ratio": BOUNDARY_SPACING_RATIO,
                  "lloyd_iterations": LLOYD_ITERATIONS, "seed": SEED,
                  "base_spacing_cm": round(float(coarse["base_spacing"]), 6)},
    }
    return {"arrays": arrays, "metadata": metadata, "landmarks": landmarks, "aus": au_table(names)}


README_TEMPLATE = """# Template face resources (derived from ICT-FaceKit, MIT)

Built by `python -m faceapp.tools.build_template` from the ICT-FaceKit data in
`../shared/data/ict-facekit/` (see that module's docstring for the method). Everything here is
derived from the ICT Face Model Light; its MIT notice is `LICENSE-ICT-FaceKit.txt`.

- `template.npz`: both levels (coarse, dense) of the template: neutral positions (float64, cm,
  Y up, +Z forward), triangles, the deviation (shape - neutral, float32) of every expression
  shape in `template.json`'s `shape_names` order, outer rim and opening loops with their
  upper/lower sides, landmark triangles and barycentric coordinates, and the embedding of
  every template vertex on the ICT narrow face area (ICT triangle + barycentric); the dense
  level's `upsample` stencil (midpoint subdivision, coarse vertices first).
- `template.json`: shape names, counts, triangle quality, build settings.
- `landmarks.json`: the 44 landmarks (name, Multi-PIE index, ICT vertex, position).
- `aus.json`: the AU table (FACS number and name, side, ICT shapes and weights, ARKit names).
- `neutral_coarse.obj`, `neutral_dense.obj`: the two neutral meshes.
- `head.npz` (built by `python -m faceapp.tools.build_head`): the ICT face + head-and-neck part
  decimated to about 3,000 vertices, with its neck cut and opening loops, the landmarks'
  embedding and the matrices carrying its displacement to both levels: the registration's
  coarse stage fits it, so that the ears, jaw line and skull hold the face mask's rim.

AU6 has two sources: `cheekSquint_L/R` (the ICT README's mapping, entries `AU6`, `AU6L`,
`AU6R`) and `cheekRaiser_L/R` (entries `AU6-raiser`, `AU6L-raiser`, `AU6R-raiser`). Measured on
the coarse template, cheekRaiser is nearly the same motion (correlation 0.97 with cheekSquint,
difference 30% of its norm): about 14% stronger (rms) on the cheek and lower lid, and without
cheekSquint's small motion above the eye (3% of cheekSquint's energy lies above the eyes,
0.3% of cheekRaiser's). Both are kept so a user can pick either.

The face mask is ICT's narrow face area (ears, neck and scalp excluded); its eye and mouth
openings lie a little inside the visible lid margin and lip line (the inner lid and lip
surfaces are part of the template because the expressions move them), so the 44 landmarks
are interior points of the template (barycentric in a triangle of each level).

| level | vertices | triangles | rim / mouth / eye_L / eye_R vertices | min angle | 1st percentile | median min angle | max aspect |
|---|---|---|---|---|---|---|---|
{rows}

Load them with `faceapp.io.template.load_template()`; do not edit by hand (rebuild instead).
"""


def readme_text(metadata: dict) -> str:
    """The resources' README with the counts and triangle quality of this build."""
    rows = []
    for name, info in metadata["levels"].items():
        q, b = info["quality"], info["boundary_vertices"]
        rows.append(f"| {name} | {info['vertices']:,} | {info['triangles']:,} | {b['rim']} / {b['mouth']} / "
                    f"{b['eye_L']} / {b['eye_R']} | {q['min_angle']:.1f} deg | {q['min_angle_p1']:.1f} deg | "
                    f"{q['min_angle_median']:.1f} deg | {q['aspect_max']:.2f} |")
    return README_TEMPLATE.replace("{rows}", "\n".join(rows))


def write_resources(result: dict, out: Path, data: Path) -> list[Path]:
    """Write the built resources into ``out`` (each file atomically); returns the written paths."""
    import io

    from faceapp.io.atomic import atomic_write_bytes, atomic_write_text
    from faceapp.io.obj import format_obj

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **result["arrays"])
    written.append(atomic_write_bytes(out / "template.npz", buffer.getvalue()))

    def dump(obj):
        return json.dumps(obj, indent=1, ensure_ascii=False) + "\n"

    written.append(atomic_write_text(out / "template.json", dump(result["metadata"])))
    written.append(atomic_write_text(out / "landmarks.json", dump({"format": "faceapp-template-landmarks", "version": 1,
                                                                  "landmarks": result["landmarks"]})))
    written.append(atomic_write_text(out / "aus.json", dump({"format": "faceapp-aus", "version": 1, "aus": result["aus"]})))
    for level in ("coarse", "dense"):
        mesh = Mesh.from_triangles(result["arrays"][f"{level}_neutral"], result["arrays"][f"{level}_triangles"])
        header = (f"faceapp template, {level} level, neutral (derived from ICT-FaceKit, MIT: see LICENSE-ICT-FaceKit.txt)\n"
                  "units cm, +Y up, +Z forward")
        written.append(atomic_write_text(out / f"neutral_{level}.obj", format_obj(mesh, header=header)))
    written.append(atomic_write_text(out / "LICENSE-ICT-FaceKit.txt", (Path(data) / "LICENSE").read_text()))
    written.append(atomic_write_text(out / "README.md", readme_text(result["metadata"])))
    return written


def main(argv: list[str] | None = None) -> int:
    """Command line: build the template resources."""
    import faceapp

    parser = argparse.ArgumentParser(prog="python -m faceapp.tools.build_template", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="ICT-FaceKit folder (default: shared data)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: resources/template)")
    parser.add_argument("--figures", type=Path, default=None, metavar="DIR",
                        help="also render template.png and landmarks*.png into DIR (e.g. docs)")
    parser.add_argument("--figures-only", action="store_true", help="only render the figures of the built template in --out")
    args = parser.parse_args(argv)
    data = args.data or faceapp.shared_data_dir() / "ict-facekit"
    out = args.out or faceapp.resources_dir() / "template"
    if not (data / "FaceXModel" / "generic_neutral_mesh.obj").is_file():
        print(f"build_template: no ICT-FaceKit data in {data}", file=sys.stderr)
        return 1
    if args.figures_only:
        from faceapp.io.template import load_template

        for path in render_figures(load_template(out), args.figures or Path("docs")):
            print(f"{path.stat().st_size:>10,d}  {path}")
        return 0
    result = build(data)
    for path in write_resources(result, out, data):
        print(f"{path.stat().st_size:>10,d}  {path}")
    for level, info in result["metadata"]["levels"].items():
        print(f"{level}: {info['vertices']} vertices, {info['triangles']} triangles, quality {info['quality']}")
    if args.figures:
        from faceapp.io.template import _read_template

        for path in render_figures(_read_template(out.resolve()), args.figures):
            print(f"{path.stat().st_size:>10,d}  {path}")
    return 0



# ---------------------------------------------------------------------------- figures
def render_figures(template, folder: Path) -> list[Path]:
    """Render docs/template.png (both levels, rim and openings) and docs/landmarks*.png (the 44
    landmarks, numbered, with their names) off-screen with pyvista; returns the written files."""
    import pyvista as pv

    pv.OFF_SCREEN = True
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    def poly(level):
        faces = np.hstack([np.full((len(level.triangles), 1), 3), level.triangles]).ravel()
        return pv.PolyData(np.asarray(level.neutral), faces)

    def loop_line(points, closed=True):
        p = np.asarray(points)
        if closed:
            p = np.vstack([p, p[:1]])
        return pv.lines_from_points(p)

    written = []
    # both levels with boundary loops and opening sides; the openings lie a little inside the
    # lids and lips, so the close-ups draw the surface half transparent
    plotter = pv.Plotter(off_screen=True, shape=(2, 2), window_size=(2000, 2000), border=False)
    views = [(0, 0, template.coarse, None), (0, 1, template.dense, None),
             (1, 0, template.coarse, "mouth"), (1, 1, template.coarse, "eye_R")]
    for row, column, level, focus in views:
        plotter.subplot(row, column)
        plotter.add_mesh(poly(level), color="#e8d3c0", show_edges=True, edge_color="#6b5b4e", line_width=0.6,
                         opacity=1.0 if focus is None else 0.45)
        plotter.add_mesh(loop_line(level.neutral[level.rim]), color="#1f5fbf", line_width=5)
        for name, side in level.opening_sides.items():
            colour = "#d62728" if name.endswith("upper") else "#2ca02c"
            plotter.add_mesh(loop_line(level.neutral[side], closed=False), color=colour, line_width=5)
        plotter.view_xy()
        if focus is None:
            plotter.add_text(f"{level.name}: {level.n_vertices} vertices, {len(level.triangles)} triangles\n"
                             "blue rim; red upper, green lower lid/lip side of each opening", font_size=11)
            plotter.camera.zoom(1.3)
        else:
            loop = level.openings[focus]
            centre = level.neutral[loop].mean(axis=0)
            extent = np.ptp(level.neutral[loop], axis=0)[:2].max()
            plotter.camera.focal_point = tuple(centre)
            plotter.camera.position = tuple(centre + np.array([0.0, 0.0, 40.0]))
            plotter.camera.up = (0.0, 1.0, 0.0)
            plotter.camera.view_angle = float(np.degrees(2 * np.arctan(0.9 * extent / 40.0)))
            plotter.add_text(f"{level.name}, {focus} opening ({len(loop)} vertices), surface see-through",
                             font_size=11)
    path = folder / "template.png"
    plotter.screenshot(str(path))
    plotter.close()
    written.append(path)

    positions = template.coarse.landmark_positions()
    labels = [str(i) for i in range(len(positions))]
    legend = "\n".join(f"{i:>2} {name}" for i, name in enumerate(template.landmark_names))
    plotter = pv.Plotter(off_screen=True, window_size=(1800, 1500))
    plotter.add_mesh(poly(template.coarse), color="#e8d3c0", show_edges=True, edge_color="#b8a89a", line_width=0.4)
    plotter.add_point_labels(positions + np.array([0, 0, 0.05]), labels, point_size=12, font_size=16,
                             point_color="#d62728", text_color="black", shape_opacity=0.6,
                             render_points_as_spheres=True, always_visible=True)
    plotter.add_text(legend, position="upper_right", font_size=11)
    plotter.add_text("44 template landmarks (subject's left = _L = image right)", position="upper_left", font_size=12)
    plotter.view_xy()
    plotter.camera.zoom(1.25)
    shift = np.array([0.22 * np.ptp(template.coarse.neutral[:, 0]), 0.0, 0.0])
    plotter.camera.position = tuple(np.array(plotter.camera.position) + shift)
    plotter.camera.focal_point = tuple(np.array(plotter.camera.focal_point) + shift)
    path = folder / "landmarks.png"
    plotter.screenshot(str(path))
    plotter.close()
    written.append(path)

    # close-ups of the eyes, nose and mouth with names
    regions = {"eyes": ("eyes", "brows"), "nose": ("nose_bridge", "nose_base"), "mouth": ("lips", "chin")}
    plotter = pv.Plotter(off_screen=True, shape=(1, 3), window_size=(2400, 900), border=False)
    for column, (title, keep) in enumerate(regions.items()):
        plotter.subplot(0, column)
        chosen = [i for i, region in enumerate(template.landmark_regions) if region in keep]
        plotter.add_mesh(poly(template.coarse), color="#e8d3c0", show_edges=True, edge_color="#b8a89a", line_width=0.4)
        for side in template.coarse.opening_sides.values():
            plotter.add_mesh(loop_line(template.coarse.neutral[side], closed=False), color="#1f5fbf", line_width=3)
        plotter.add_point_labels(positions[chosen] + np.array([0, 0, 0.05]), [template.landmark_names[i] for i in chosen],
                                 point_size=10, font_size=11, point_color="#d62728", shape_opacity=0.5,
                                 render_points_as_spheres=True, always_visible=True)
        centre = positions[chosen].mean(axis=0)
        extent = np.ptp(positions[chosen], axis=0)[:2].max()
        plotter.camera.focal_point = tuple(centre)
        plotter.camera.position = tuple(centre + np.array([0, 0, 40.0]))
        plotter.camera.up = (0, 1, 0)
        plotter.camera.view_angle = float(np.degrees(2 * np.arctan(0.8 * extent / 40.0)))
        plotter.add_text(title, font_size=12)
    path = folder / "landmarks_detail.png"
    plotter.screenshot(str(path))
    plotter.close()
    written.append(path)
    return written


if __name__ == "__main__":
    raise SystemExit(main())
