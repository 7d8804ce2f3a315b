"""The core geometry type: a polygon mesh or a point cloud in its original vertex order.

A :class:`Mesh` keeps the user's own topology (triangles, quads, n-gons, or none for a
point cloud) so that every export can write the mesh back with exactly its own vertices and
polygons. Algorithms that need triangles use :attr:`Mesh.triangles` (a fan triangulation of
every polygon) and map results back through :attr:`Mesh.triangle_face`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from faceapp.core.types import FloatArray, IntArray, as_points

KIND_POINTS = "points"
KIND_TRIANGLES = "triangles"
KIND_QUADS = "quads"
KIND_POLYGONS = "polygons"


@dataclass(frozen=True, eq=False)
class Mesh:
    """A polygon mesh (or point cloud when it has no faces) with optional attributes.

    vertices       : (n, 3) float  positions, in the file's own order and units
    face_vertices  : (k,) int      every polygon's corners, concatenated
    face_offsets   : (f + 1,) int  polygon i is ``face_vertices[face_offsets[i]:face_offsets[i+1]]``
    uvs            : (u, 2) float  texture coordinates, or None
    face_uvs       : (k,) int      per-corner index into ``uvs`` (-1: none), or None
    normals        : (q, 3) float  normals as stored in the file, or None
    face_normals   : (k,) int      per-corner index into ``normals`` (-1: none), or None
    vertex_normals : (n, 3) float  per-vertex normals given by the file (point clouds, PLY), or None
    colors         : (n, 3|4) float per-vertex colours in [0, 1], or None
    face_groups    : (f,) int      index into ``group_names`` per polygon, or None
    face_materials : (f,) int      index into ``material_names`` per polygon, or None
    material_library : name of the material library the file refers to (OBJ ``mtllib``)
    texture_path   : path of the colour texture image, when known
    """

    vertices: FloatArray
    face_vertices: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    face_offsets: IntArray = field(default_factory=lambda: np.zeros(1, np.int64))
    uvs: FloatArray | None = None
    face_uvs: IntArray | None = None
    normals: FloatArray | None = None
    face_normals: IntArray | None = None
    vertex_normals: FloatArray | None = None
    colors: FloatArray | None = None
    face_groups: IntArray | None = None
    group_names: tuple[str, ...] = ()
    face_materials: IntArray | None = None
    material_names: tuple[str, ...] = ()
    material_library: str | None = None
    texture_path: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "vertices", as_points(self.vertices, "vertices"))
        fv = np.ascontiguousarray(self.face_vertices, dtype=np.int64).ravel()
        fo = np.ascontiguousarray(self.face_offsets, dtype=np.int64).ravel()
        if fo.size == 0 or fo[0] != 0 or fo[-1] != fv.size or np.any(np.diff(fo) < 1):
            raise ValueError("face_offsets must start at 0, increase, and end at len(face_vertices)")
        if fv.size and (fv.min() < 0 or fv.max() >= len(self.vertices)):
            raise ValueError(f"face vertex index out of range [0, {len(self.vertices)})")
        object.__setattr__(self, "face_vertices", fv)
        object.__setattr__(self, "face_offsets", fo)
        for corner_name in ("face_uvs", "face_normals"):
            corner = getattr(self, corner_name)
            if corner is not None:
                corner = np.ascontiguousarray(corner, dtype=np.int64).ravel()
                if corner.size != fv.size:
                    raise ValueError(f"{corner_name} must have one entry per face corner")
                object.__setattr__(self, corner_name, corner)
        for per_face_name in ("face_groups", "face_materials"):
            per_face = getattr(self, per_face_name)
            if per_face is not None:
                per_face = np.ascontiguousarray(per_face, dtype=np.int64).ravel()
                if per_face.size != self.n_faces:
                    raise ValueError(f"{per_face_name} must have one entry per face")
                object.__setattr__(self, per_face_name, per_face)
        if self.colors is not None:
            colors = np.ascontiguousarray(self.colors, dtype=np.float64)
            if colors.ndim != 2 or colors.shape[0] != len(self.vertices) or colors.shape[1] not in (3, 4):
                raise ValueError("colors must have shape (n, 3) or (n, 4)")
            object.__setattr__(self, "colors", colors)
        if self.vertex_normals is not None:
            vn = as_points(self.vertex_normals, "vertex_normals")
            if len(vn) != len(self.vertices):
                raise ValueError("vertex_normals must have one row per vertex")
            object.__setattr__(self, "vertex_normals", vn)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_triangles(cls, vertices, triangles, **attributes) -> "Mesh":
        """Build a mesh from (n, 3) vertices and (f, 3) triangles."""
        return cls.from_polygons(vertices, np.asarray(triangles, dtype=np.int64).reshape(-1, 3), **attributes)

    @classmethod
    def from_polygons(cls, vertices, polygons, **attributes) -> "Mesh":
        """Build a mesh from vertices and polygons: a (f, c) int array or a list of index lists."""
        if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
            f, c = polygons.shape
            flat = polygons.reshape(-1)
            offsets = np.arange(f + 1, dtype=np.int64) * c
        else:
            sizes = np.array([len(p) for p in polygons], dtype=np.int64)
            flat = np.concatenate([np.asarray(p, dtype=np.int64) for p in polygons]) if len(sizes) else np.zeros(0, np.int64)
            offsets = np.concatenate([[0], np.cumsum(sizes)])
        return cls(vertices=vertices, face_vertices=flat, face_offsets=offsets, **attributes)

    @classmethod
    def points(cls, vertices, **attributes) -> "Mesh":
        """A point cloud (no faces)."""
        return cls(vertices=vertices, **attributes)

    def with_vertices(self, vertices) -> "Mesh":
        """The same mesh (topology and attributes) with new (n, 3) vertex positions."""
        vertices = as_points(vertices, "vertices")
        if len(vertices) != self.n_vertices:
            raise ValueError(f"expected {self.n_vertices} vertices, got {len(vertices)}")
        return replace(self, vertices=vertices, vertex_normals=None)

    def with_faces(self, keep) -> "Mesh":
        """The mesh with only the polygons ``keep`` ((f,) bool), all its vertices kept (in order);
        per-corner and per-face attributes go with their polygons."""
        keep = np.asarray(keep, dtype=bool).reshape(self.n_faces)
        corners = np.repeat(keep, self.face_sizes)
        offsets = np.concatenate([[0], np.cumsum(self.face_sizes[keep])])
        per_corner = {name: getattr(self, name)[corners] for name in ("face_uvs", "face_normals")
                      if getattr(self, name) is not None}
        per_face = {name: getattr(self, name)[keep] for name in ("face_groups", "face_materials")
                    if getattr(self, name) is not None}
        return replace(self, face_vertices=self.face_vertices[corners], face_offsets=offsets, **per_corner, **per_face)

    def welded(self, apart=None) -> tuple["Mesh", IntArray | None]:
        """The mesh with its coincident vertices merged, and the merged vertex of every vertex.

        A glTF file repeats every vertex on a texture seam or a hard edge (and an OBJ or PLY
        exporter may too), which splits one surface into separate parts along the seams; code
        that follows the surface (the movement map, the unfolding, normals, boundaries) works on
        the welded mesh and gives the result back per original vertex: ``values[index]``.
        Only seams are joined: two boundary edges lying on each other, with no other polygon edge
        there, as a texture seam splits an edge of one surface. Parts that merely touch at a point
        (an eyeball at one vertex of its socket), or a shell glued onto a surface's inner edges
        (ICT's eye shells along the lids), stay apart.
        The first vertex at a position stands for the others (its normal and colour are kept);
        polygons keep their corners (UVs, normals) and order.

        apart   : (n,) int, optional: vertices with different labels stay apart (a cut's rims)
        returns : (welded Mesh, (n,) int index into its vertices), or (self, None) when no two
                  vertices coincide (and for a point cloud: its points have no surface to join)
        """
        if apart is None:
            return self._welded
        return self._weld(apart)

    @cached_property
    def _welded(self) -> tuple["Mesh", IntArray | None]:
        return self._weld(None)

    def _weld(self, apart) -> tuple["Mesh", IntArray | None]:
        from faceapp.core.geometry import coincident_points, unique_pairs

        if self.is_points:
            return self, None
        first, index = coincident_points(self.vertices, apart)
        if len(first) == self.n_vertices:
            return self, None
        n = self.n_vertices
        # a seam splits an edge of the surface in two: two boundary edges between the same two
        # positions and no other polygon edge there (a shell glued onto inner edges is no seam)
        edges, uses = self._edge_counts
        joined = np.sort(index[edges], axis=1)
        keys, _, which = unique_pairs(joined)
        rim = uses == 1
        rims_at = np.bincount(which, weights=rim, minlength=len(keys))
        inner_at = np.bincount(which, weights=~rim, minlength=len(keys))
        seam = rim & (rims_at[which] == 2) & (inner_at[which] == 0) & (joined[:, 0] != joined[:, 1])
        on_seam = np.zeros(n, bool)
        on_seam[edges[seam].ravel()] = True
        if not on_seam.any():
            return self, None
        group = np.where(on_seam, index, len(first) + np.arange(n))
        _, first_of_group, inverse = np.unique(group, return_index=True, return_inverse=True)
        by_appearance = np.argsort(first_of_group, kind="stable")
        rank = np.empty(len(by_appearance), dtype=np.int64)
        rank[by_appearance] = np.arange(len(by_appearance))
        first, index = first_of_group[by_appearance], rank[inverse.ravel()]
        colors = None if self.colors is None else self.colors[first]
        normals = None if self.vertex_normals is None else self.vertex_normals[first]
        welded = replace(self, vertices=self.vertices[first], face_vertices=index[self.face_vertices],
                         colors=colors, vertex_normals=normals)
        welded.__dict__["_welded"] = (welded, None)     # its seams are joined: welding it again is a no-op
        return welded, index

    # ------------------------------------------------------------------ counts and kind
    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    @property
    def n_faces(self) -> int:
        return int(len(self.face_offsets) - 1)

    @cached_property
    def face_sizes(self) -> IntArray:
        """(f,) int: number of corners of every polygon."""
        return np.diff(self.face_offsets)

    @property
    def is_points(self) -> bool:
        return self.n_faces == 0

    @cached_property
    def kind(self) -> str:
        """'points', 'triangles', 'quads' (every face has 4 corners, or mostly quads) or 'polygons'."""
        if self.is_points:
            return KIND_POINTS
        sizes = self.face_sizes
        if np.all(sizes == 3):
            return KIND_TRIANGLES
        if np.all((sizes == 3) | (sizes == 4)) and np.count_nonzero(sizes == 4) >= 0.5 * len(sizes):
            return KIND_QUADS
        return KIND_POLYGONS

    def polygon(self, i: int) -> IntArray:
        """(c,) int: the corners of polygon ``i``."""
        return self.face_vertices[self.face_offsets[i]:self.face_offsets[i + 1]]

    def polygons(self) -> list[IntArray]:
        """Every polygon as an index array (slow for big meshes; prefer the flat arrays)."""
        return np.split(self.face_vertices, self.face_offsets[1:-1])

    # ------------------------------------------------------------------ triangulation
    @cached_property
    def _fan(self) -> tuple[IntArray, IntArray, IntArray]:
        """Fan triangulation: ((t, 3) vertex corners, (t,) polygon index, (t, 3) flat corner index)."""
        sizes = self.face_sizes
        n_tri = np.maximum(sizes - 2, 0)
        face_of_tri = np.repeat(np.arange(self.n_faces, dtype=np.int64), n_tri)
        # k-th triangle of a polygon: corners (0, k+1, k+2)
        first_tri = np.concatenate([[0], np.cumsum(n_tri)[:-1]]) if len(n_tri) else np.zeros(0, np.int64)
        k = np.arange(len(face_of_tri), dtype=np.int64) - np.repeat(first_tri, n_tri)
        base = self.face_offsets[:-1][face_of_tri]
        corners = np.stack([base, base + k + 1, base + k + 2], axis=1)
        return self.face_vertices[corners], face_of_tri, corners

    @property
    def triangles(self) -> IntArray:
        """(t, 3) int: fan triangulation of every polygon (empty for point clouds)."""
        return self._fan[0]

    @cached_property
    def oriented_triangles(self) -> IntArray:
        """(t, 3) int: :attr:`triangles` with their winding made consistent over the surface
        (:func:`faceapp.core.geometry.consistently_oriented`): normals, matching and drawing use
        these, so a file whose polygons are wound every which way still has one front side."""
        from faceapp.core.geometry import consistently_oriented

        return consistently_oriented(self.vertices, self.triangles) if len(self.triangles) else self.triangles

    @property
    def triangle_face(self) -> IntArray:
        """(t,) int: the polygon each triangle of :attr:`triangles` comes from."""
        return self._fan[1]

    @property
    def triangle_corners(self) -> IntArray:
        """(t, 3) int: index into the flat corner arrays (``face_uvs``...) of each triangle corner."""
        return self._fan[2]

    # ------------------------------------------------------------------ derived geometry
    @cached_property
    def bounds(self) -> FloatArray:
        """(2, 3) float: min and max corner of the bounding box."""
        if self.n_vertices == 0:
            return np.zeros((2, 3))
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal."""
        return float(np.linalg.norm(self.bounds[1] - self.bounds[0]))

    @cached_property
    def edges(self) -> IntArray:
        """(e, 2) int: unique undirected polygon edges (sorted pairs), not triangulation diagonals."""
        return self._edge_counts[0]

    @cached_property
    def _edge_counts(self) -> tuple[IntArray, IntArray]:
        """((e, 2) unique sorted polygon edges, (e,) how many polygons use each)."""
        fv, fo = self.face_vertices, self.face_offsets
        if self.is_points:
            return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
        following = np.arange(1, len(fv) + 1, dtype=np.int64)
        following[fo[1:] - 1] = fo[:-1]
        pairs = np.sort(np.stack([fv, fv[following]], axis=1), axis=1)
        pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        from faceapp.core.geometry import unique_pairs

        return unique_pairs(pairs)[:2]

    @cached_property
    def components(self) -> IntArray:
        """(n,) int: connected-component label of every vertex (isolated vertices get their own)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        n = self.n_vertices
        e = self.edges
        graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        return labels.astype(np.int64)

    @property
    def n_components(self) -> int:
        """Number of connected parts, counting only vertices used by faces (all for a point cloud)."""
        if self.is_points:
            return 1 if self.n_vertices else 0
        used = np.unique(self.face_vertices)
        return int(len(np.unique(self.components[used])))

    @cached_property
    def boundary_edges(self) -> IntArray:
        """(b, 2) int: polygon edges used by exactly one polygon."""
        edges, counts = self._edge_counts
        return edges[counts == 1]

    @cached_property
    def boundary_loops(self) -> list[IntArray]:
        """Closed boundary loops as vertex-index arrays (holes and the outer rim)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        be = self.boundary_edges
        if len(be) == 0:
            return []
        verts, inverse = np.unique(be, return_inverse=True)
        inverse = inverse.reshape(-1, 2)
        m = len(verts)
        graph = coo_matrix((np.ones(len(be)), (inverse[:, 0], inverse[:, 1])), shape=(m, m))
        count, labels = connected_components(graph, directed=False)
        return [verts[labels == c] for c in range(count)]

    @property
    def n_holes(self) -> int:
        """Number of boundary loops (openings, including an outer rim)."""
        return len(self.boundary_loops)

    @cached_property
    def vertex_normal_estimate(self) -> FloatArray:
        """(n, 3) float: unit normals: the file's when given, else area-weighted from the triangles.

        Point clouds without normals get PCA normals of their neighbourhoods, oriented away from
        the centroid.
        """
        if self.vertex_normals is not None:
            normals = self.vertex_normals.copy()
        elif self.is_points:
            from faceapp.core.geometry import point_cloud_normals

            return point_cloud_normals(self.vertices)
        else:
            from faceapp.core.geometry import vertex_normals

            return vertex_normals(self.vertices, self.oriented_triangles)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        return normals / np.where(length > 0, length, 1.0)

    def to_trimesh(self):
        """A trimesh.Trimesh of the triangulation (same vertex order, ``process=False``)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.triangles, process=False)
