"""glTF 2.0 binary (``.glb``) export: the target's neutral mesh, one morph target per shape, one
animation per clip.

What the file holds:

* one mesh with one primitive: the target's polygons fan-triangulated (``Mesh.triangles``;
  a point cloud becomes a POINTS primitive), POSITION, NORMAL (the file's own normals where
  the target has them, else area-weighted vertex normals), TEXCOORD_0 where the target has
  UVs (glTF's V axis points down: ``v_gltf = 1 - v_obj``), COLOR_0 where it has vertex colours,
  and the colour texture embedded when the target names a PNG or JPEG image;
* one morph target per shape (POSITION deltas, optionally NORMAL deltas), named in
  ``mesh.extras.targetNames`` (the convention Blender, three.js and Babylon.js read), default
  weights 0. A target whose deltas are mostly zero (an AU moves only part of a head) is stored
  as a *sparse* accessor: only the moving vertices' indices and deltas are written, over one
  all-zero base bufferView shared by every sparse target (the spec allows omitting the base,
  but several readers, VTK's among them, then read uninitialised memory);
* one animation per clip, named after it, driving the node's morph ``weights`` with one
  keyframe per frame (times ``i / fps``) and LINEAR interpolation, which reproduces the
  sampled weights exactly at every frame time.

**Vertex order.** glTF has one UV (and normal) per vertex, OBJ-style files one per face
corner, so a vertex on a UV seam (or a hard normal edge) must be duplicated inside the glb.
The glb's first ``N`` vertices are the target's ``N`` vertices in their own order; the seam
copies follow, and the custom attribute ``_SOURCE_VERTEX`` gives, for every glb vertex, the
target vertex it copies, so any consumer can map back (a float; for targets of 2^24 vertices
or more a VEC2 of unsigned shorts, low and high 16 bits: glTF forbids 32-bit integer attributes). The OBJ and
PLY frame exports keep the target's vertex order exactly, without any duplication.
"""

from __future__ import annotations

import mimetypes
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import ExportError

_FLOAT = 5126
_UNSIGNED_SHORT = 5123
_UNSIGNED_INT = 5125
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_TRIANGLES = 4
_POINTS = 0
_IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
#: a delta whose length is at most this fraction of the mesh's bounding-box diagonal is stored
#: as zero (far below float32 resolution of the positions themselves)
ZERO_DELTA_FRACTION = 1e-7
#: a morph target is written sparse when at most this fraction of its vertices move
#: (sparse costs 16 bytes per moving vertex, dense 12 bytes per vertex)
SPARSE_FRACTION = 0.7


@dataclass(frozen=True, eq=False)
class GlbLayout:
    """How the target's vertices become glb vertices.

    source_vertex : (M,) int   target vertex of every glb vertex (``source_vertex[:N] == arange(N)``)
    uv_index      : (M,) int   index into ``mesh.uvs`` (-1: none)
    normal_index  : (M,) int   index into ``mesh.normals`` (-1: none)
    triangles     : (t, 3) int glb vertex indices of every triangle (empty for a point cloud)
    """

    source_vertex: np.ndarray
    uv_index: np.ndarray
    normal_index: np.ndarray
    triangles: np.ndarray

    @property
    def n_vertices(self) -> int:
        return int(len(self.source_vertex))


def glb_vertex_layout(mesh: Mesh) -> GlbLayout:
    """Split the target's vertices where their face corners disagree on UV or normal.

    Every distinct (vertex, uv, normal) triple of the face corners is one glb vertex. Each
    target vertex keeps its own index for the triple of its first corner; the other triples
    (seam copies) are numbered from N on, in order of first use.
    """
    n = mesh.n_vertices
    if mesh.is_points or (mesh.face_uvs is None and mesh.face_normals is None):
        empty = np.full(n, -1, np.int64)
        triangles = np.zeros((0, 3), np.int64) if mesh.is_points else mesh.triangles
        return GlbLayout(np.arange(n, dtype=np.int64), empty, empty.copy(), triangles)
    corners = len(mesh.face_vertices)
    cv = mesh.face_vertices
    ct = mesh.face_uvs if mesh.face_uvs is not None else np.full(corners, -1, np.int64)
    cn = mesh.face_normals if mesh.face_normals is not None else np.full(corners, -1, np.int64)
    # one int64 key per (vertex, uv, normal) triple: a 1-D unique is much faster than rows
    n_uv, n_normal = int(ct.max()) + 2, int(cn.max()) + 2
    if n * n_uv * n_normal < 2 ** 62:
        key = (cv * n_uv + (ct + 1)) * n_normal + (cn + 1)
        _, first_corner, inverse = np.unique(key, return_index=True, return_inverse=True)
        unique = np.stack([cv[first_corner], ct[first_corner], cn[first_corner]], axis=1)
    else:
        unique, first_corner, inverse = np.unique(np.stack([cv, ct, cn], axis=1), axis=0,
                                                  return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    # per vertex, the triple with the earliest corner is primary
    order = np.lexsort((first_corner, unique[:, 0]))
    is_primary = np.zeros(len(unique), bool)
    starts = np.ones(len(order), bool)
    starts[1:] = unique[order[1:], 0] != unique[order[:-1], 0]
    is_primary[order[starts]] = True
    new_index = np.empty(len(unique), np.int64)
    new_index[is_primary] = unique[is_primary, 0]
    extra = np.flatnonzero(~is_primary)
    extra = extra[np.argsort(first_corner[extra], kind="stable")]
    new_index[extra] = n + np.arange(len(extra))
    total = n + len(extra)
    source_vertex = np.empty(total, np.int64)
    source_vertex[:n] = np.arange(n)
    source_vertex[new_index[extra]] = unique[extra, 0]
    uv_index = np.full(total, -1, np.int64)
    normal_index = np.full(total, -1, np.int64)
    uv_index[new_index] = unique[:, 1]
    normal_index[new_index] = unique[:, 2]
    triangles = new_index[inverse[mesh.triangle_corners]]
    return GlbLayout(source_vertex, uv_index, normal_index, triangles)


def source_vertex_attribute(source: np.ndarray) -> tuple[np.ndarray, str]:
    """The ``_SOURCE_VERTEX`` attribute data and type for (M,) target vertex indices.

    glTF forbids UNSIGNED_INT vertex attributes, so the index is a float (exact below 2^24);
    for bigger targets it is a VEC2 of UNSIGNED_SHORT ``(index & 0xFFFF, index >> 16)``.
    """
    source = np.asarray(source, dtype=np.int64)
    if len(source) == 0 or source.max() < 2 ** 24:
        return source.astype(np.float32), "SCALAR"
    return np.stack([source & 0xFFFF, source >> 16], axis=1).astype(np.uint16), "VEC2"


class _Buffer:
    """Collects binary chunks (4-byte aligned), their bufferViews and accessors."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.size = 0
        self.buffer_views: list[dict] = []
        self.accessors: list[dict] = []
        self._zero_views: dict[int, int] = {}

    def view(self, data: bytes, target: int | None = None) -> int:
        padding = -self.size % 4
        if padding:
            self.chunks.append(b"\0" * padding)
            self.size += padding
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.chunks.append(data)
        self.size += len(data)
        self.buffer_views.append(view)
        return len(self.buffer_views) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int | None = None,
                 bounds: bool = False, name: str | None = None) -> int:
        """Add a dense accessor for ``array`` (float32 or uint16/uint32), optionally with min/max."""
        array = np.ascontiguousarray(array)
        accessor = {"bufferView": self.view(array.tobytes(), target),
                    "componentType": _component_type(array.dtype),
                    "count": int(len(array)), "type": kind}
        if bounds:
            accessor["min"], accessor["max"] = _bounds(array)
        if name:
            accessor["name"] = name
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def sparse_accessor(self, count: int, indices: np.ndarray, values: np.ndarray,
                        bounds: tuple[list, list], name: str | None = None) -> int:
        """A VEC3 float accessor of ``count`` zeros but ``values`` (s, 3) at ``indices`` (s,).

        The zeros are one bufferView shared by every sparse accessor of that count.
        """
        if count not in self._zero_views:
            # one shared all-zero base: spec-wise the bufferView may be omitted (zeros), but
            # several consumers (VTK's reader among them) then read uninitialised memory
            self._zero_views[count] = self.view(bytes(12 * count), _ARRAY_BUFFER)
            self.buffer_views[-1]["byteStride"] = 12  # required for a view shared by vertex accessors
        accessor = {"bufferView": self._zero_views[count], "byteOffset": 0,
                    "componentType": _FLOAT, "count": int(count), "type": "VEC3",
                    "min": bounds[0], "max": bounds[1]}
        if len(indices):  # a target that moves nothing is just the zero view (sparse count must be >= 1)
            index_array = indices.astype(np.uint16 if count <= 65535 else np.uint32)
            accessor["sparse"] = {"count": int(len(indices)),
                                  "indices": {"bufferView": self.view(index_array.tobytes()),
                                              "componentType": _component_type(index_array.dtype)},
                                  "values": {"bufferView": self.view(np.ascontiguousarray(values, np.float32).tobytes())}}
        if name:
            accessor["name"] = name
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def blob(self) -> bytes:
        data = b"".join(self.chunks)
        return data + b"\0" * (-len(data) % 4)


def _component_type(dtype) -> int:
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        return _FLOAT
    if dtype == np.uint16:
        return _UNSIGNED_SHORT
    if dtype == np.uint32:
        return _UNSIGNED_INT
    raise ValueError(f"no glTF component type for {dtype}")


def _bounds(array: np.ndarray) -> tuple[list, list]:
    """Per-component min and max as JSON numbers (exact float32 values)."""
    rows = array.reshape(len(array), -1)
    if len(rows) == 0:
        return [0.0] * rows.shape[1], [0.0] * rows.shape[1]
    columns = np.ascontiguousarray(rows.T)  # measured 20x faster than reducing a (m, 3) array over axis 0
    return columns.min(axis=1).tolist(), columns.max(axis=1).tolist()


def _unit_rows(vectors: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length; zero or non-finite rows become +Z (glTF requires unit normals)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    length = np.linalg.norm(vectors, axis=1)
    good = np.isfinite(length) & (length > 1e-12)
    out = np.tile([0.0, 0.0, 1.0], (len(vectors), 1))
    out[good] = vectors[good] / length[good, None]
    return out.astype(np.float32)


def _layout_normals(mesh: Mesh, layout: GlbLayout, positions=None) -> np.ndarray:
    """(M, 3) float32 unit normals of the glb vertices: the file's per-corner ones, else estimated."""
    from faceapp.core.geometry import vertex_normals

    if positions is None:
        estimate = mesh.vertex_normal_estimate
    elif mesh.is_points:
        estimate = mesh.with_vertices(positions).vertex_normal_estimate
    else:
        estimate = vertex_normals(positions, mesh.triangles)
    normals = estimate[layout.source_vertex].copy()
    if positions is None and mesh.normals is not None:
        given = layout.normal_index >= 0
        normals[given] = mesh.normals[layout.normal_index[given]]
    return _unit_rows(normals)


def _texture_image(mesh: Mesh, texture) -> tuple[bytes, str] | None:
    """(bytes, MIME type) of the texture to embed (``texture`` overrides ``mesh.texture_path``)."""
    source = texture if texture is not None else mesh.texture_path
    if source is None or source is False:
        return None
    path = Path(source)
    mime = _IMAGE_TYPES.get(path.suffix.lower()) or mimetypes.guess_type(path.name)[0]
    if mime not in ("image/png", "image/jpeg"):
        raise ExportError(f"{path}: glTF embeds only PNG or JPEG textures, not {path.suffix or 'this file'}")
    try:
        return path.read_bytes(), mime
    except OSError as error:
        raise ExportError(f"{path}: cannot read the texture ({error.strerror or error})") from None


@dataclass(frozen=True)
class GlbSummary:
    """What :func:`write_glb` wrote."""

    path: Path
    n_vertices: int          # glb vertices (target vertices plus seam copies)
    n_triangles: int
    n_targets: int
    n_sparse_targets: int
    animations: tuple[str, ...]
    n_bytes: int


def build_glb(mesh: Mesh, shape_names: Sequence[str], deltas, animations: Mapping[str, tuple] | None = None,
              *, texture=None, morph_normals: bool = False, name: str = "face") -> tuple[bytes, dict]:
    """The glb bytes and a summary dict (see :func:`write_glb` for the arguments)."""
    import pygltflib

    deltas = np.asarray(deltas)
    k = len(shape_names)
    if deltas.shape != (k, mesh.n_vertices, 3):
        raise ValueError(f"deltas must have shape ({k}, {mesh.n_vertices}, 3), got {deltas.shape}")
    if len(set(shape_names)) != k:
        raise ExportError("shape names must be unique (they name the glTF morph targets)")
    animations = dict(animations or {})
    if mesh.n_vertices == 0:
        raise ExportError("the target has no vertices")

    layout = glb_vertex_layout(mesh)
    source = layout.source_vertex
    m = layout.n_vertices
    buffer = _Buffer()
    positions = mesh.vertices[source].astype(np.float32)
    attributes = {"POSITION": buffer.accessor(positions, "VEC3", _ARRAY_BUFFER, bounds=True)}
    neutral_normals = _layout_normals(mesh, layout)
    attributes["NORMAL"] = buffer.accessor(neutral_normals, "VEC3", _ARRAY_BUFFER)
    has_uvs = mesh.uvs is not None and bool(np.any(layout.uv_index >= 0))
    if has_uvs:
        uv = np.zeros((m, 2), np.float64)
        given = layout.uv_index >= 0
        uv[given] = mesh.uvs[layout.uv_index[given]]
        uv[:, 1] = 1.0 - uv[:, 1]
        attributes["TEXCOORD_0"] = buffer.accessor(uv.astype(np.float32), "VEC2", _ARRAY_BUFFER)
    if mesh.colors is not None:
        colors = np.clip(mesh.colors[source], 0.0, 1.0).astype(np.float32)
        attributes["COLOR_0"] = buffer.accessor(colors, "VEC4" if colors.shape[1] == 4 else "VEC3", _ARRAY_BUFFER)
    if m > len(mesh.vertices):
        attributes["_SOURCE_VERTEX"] = buffer.accessor(*source_vertex_attribute(source), _ARRAY_BUFFER)

    primitive = {"attributes": attributes}
    if mesh.is_points:
        primitive["mode"] = _POINTS
    else:
        index_type = np.uint16 if m <= 65535 else np.uint32
        primitive["indices"] = buffer.accessor(layout.triangles.astype(index_type).ravel(), "SCALAR",
                                               _ELEMENT_ARRAY_BUFFER)
        primitive["mode"] = _TRIANGLES

    # morph targets
    tolerance = ZERO_DELTA_FRACTION * max(mesh.diagonal, np.finfo(np.float32).tiny)
    targets = []
    n_sparse = 0
    base_normals = _layout_normals(mesh, layout, mesh.vertices) if morph_normals else None
    for j in range(k):
        delta = deltas[j][source].astype(np.float32)
        magnitude = np.maximum(np.maximum(np.abs(delta[:, 0]), np.abs(delta[:, 1])), np.abs(delta[:, 2]))
        still = magnitude <= tolerance  # (column-wise: numpy reduces a length-3 axis slowly)
        moving = np.flatnonzero(~still)
        target = {}
        if len(moving) <= SPARSE_FRACTION * m:
            values = delta[moving]
            low = np.zeros(3, np.float32)  # the vertices left out are zero
            high = np.zeros(3, np.float32)
            if len(moving):
                low, high = (np.asarray(b, np.float32) for b in _bounds(values))
                low, high = np.minimum(low, 0), np.maximum(high, 0)
            target["POSITION"] = buffer.sparse_accessor(m, moving, values, (low.tolist(), high.tolist()))
            n_sparse += 1
        else:
            delta[still] = 0.0
            target["POSITION"] = buffer.accessor(delta, "VEC3", _ARRAY_BUFFER, bounds=True)
        if morph_normals:
            normal_delta = _layout_normals(mesh, layout, mesh.vertices + deltas[j]) - base_normals
            target["NORMAL"] = buffer.accessor(normal_delta.astype(np.float32), "VEC3", _ARRAY_BUFFER)
        targets.append(target)
    if targets:
        primitive["targets"] = targets

    # material and texture
    material = {"name": "face", "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                                                         "metallicFactor": 0.0, "roughnessFactor": 0.8},
                "doubleSided": True}
    images, textures, samplers = [], [], []
    image = _texture_image(mesh, texture) if has_uvs else None
    if image is not None:
        data, mime = image
        images.append({"bufferView": buffer.view(data), "mimeType": mime})
        samplers.append({"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497})
        textures.append({"source": 0, "sampler": 0})
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0, "texCoord": 0}
    elif mesh.colors is None:
        material["pbrMetallicRoughness"]["baseColorFactor"] = [0.8, 0.7, 0.62, 1.0]
    primitive["material"] = 0

    # animations
    gltf_animations = []
    for clip_name, (times, weights) in animations.items():
        times = np.asarray(times, dtype=np.float32).ravel()
        weights = np.asarray(weights, dtype=np.float32)
        if weights.shape != (len(times), k):
            raise ValueError(f"animation {clip_name!r}: weights must have shape ({len(times)}, {k}), got {weights.shape}")
        if len(times) == 0 or np.any(np.diff(times) <= 0) or not np.isfinite(times).all() or times[0] < 0:
            raise ExportError(f"animation {clip_name!r}: keyframe times must be finite, >= 0 and increasing")
        if not np.isfinite(weights).all():
            raise ExportError(f"animation {clip_name!r}: weights must be finite")
        time_accessor = buffer.accessor(times, "SCALAR", bounds=True)
        weight_accessor = buffer.accessor(weights.ravel(), "SCALAR")
        gltf_animations.append({"name": str(clip_name),
                                "samplers": [{"input": time_accessor, "output": weight_accessor,
                                              "interpolation": "LINEAR"}],
                                "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]})

    gltf_mesh = {"name": name, "primitives": [primitive]}
    if k:
        gltf_mesh["weights"] = [0.0] * k
        gltf_mesh["extras"] = {"targetNames": [str(s) for s in shape_names]}
    blob = buffer.blob()
    document = {
        "asset": {"version": "2.0", "generator": "faceapp"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [gltf_mesh],
        "materials": [material],
        "accessors": buffer.accessors,
        "bufferViews": buffer.buffer_views,
        "buffers": [{"byteLength": len(blob)}],
    }
    if images:
        document.update(images=images, textures=textures, samplers=samplers)
    if gltf_animations:
        document["animations"] = gltf_animations
    with warnings.catch_warnings():  # dataclasses_json warns about the optional image uri
        warnings.simplefilter("ignore", RuntimeWarning)
        gltf = pygltflib.GLTF2.from_dict(document)
    for accessor in gltf.accessors:
        if accessor.bufferView is None:  # pygltflib's default byteOffset=0 needs a bufferView
            accessor.byteOffset = None
    gltf.set_binary_blob(blob)
    data = b"".join(gltf.save_to_bytes())
    summary = {"n_vertices": m, "n_triangles": int(len(layout.triangles)), "n_targets": k,
               "n_sparse_targets": n_sparse, "animations": tuple(animations), "n_bytes": len(data)}
    return data, summary


def write_glb(path, mesh: Mesh, shape_names: Sequence[str], deltas, animations: Mapping[str, tuple] | None = None,
              *, texture=None, morph_normals: bool = False, name: str = "face") -> GlbSummary:
    """Write the target, its morph targets and animations as a glTF 2.0 binary file, atomically.

    mesh        : the target (its own topology and vertex order)
    shape_names : k names, one per morph target (AU keys or source shape names)
    deltas      : (k, N, 3) float  per-shape deltas on the target's vertices
    animations  : {clip name: (times (f,) float seconds, weights (f, k) float)}, one glTF
                  animation each (LINEAR between keyframes)
    texture     : image file to embed instead of ``mesh.texture_path`` (False: none)
    morph_normals : also store NORMAL deltas per target (better shading of creases in players
                  that use them, larger file)
    """
    from faceapp.io.atomic import atomic_write_bytes

    path = Path(path)
    if not path.parent.is_dir():
        raise ExportError(f"{path}: the folder {path.parent} does not exist")
    data, summary = build_glb(mesh, shape_names, deltas, animations, texture=texture,
                              morph_normals=morph_normals, name=name)
    try:
        atomic_write_bytes(path, data)
    except OSError as error:
        raise ExportError(f"{path}: cannot write ({error.strerror or error})") from None
    return GlbSummary(path=path, **summary)
