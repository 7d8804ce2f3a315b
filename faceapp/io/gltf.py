"""glTF 2.0 (``.gltf`` JSON and ``.glb`` binary) reading and writing with pygltflib.

Reading takes every mesh primitive reachable from the default scene (or every root node
when the file names no scene), applies the node transforms, and concatenates the
primitives in traversal order, keeping each primitive's vertex order. Triangles, strips and
fans become triangles; ``POINTS`` primitives become points; lines are skipped. UVs
(``TEXCOORD_0``, flipped to the OBJ convention v' = 1 - v), colours (``COLOR_0``) and normals
are kept; the base-colour texture's image path is reported when the image is an external file.

The GLB container is parsed here (strict length checks); the JSON model is decoded by
pygltflib; buffers are read from the GLB chunk, ``data:`` URIs or files beside the model.
"""

from __future__ import annotations

import base64
import binascii
import json
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import EmptyMeshError, MeshFileError, MeshFormatError, MeshWriteError, TruncatedMeshError
from faceapp.io.memory import check_memory
from faceapp.io.validation import build_mesh, check_finite

_COMPONENTS = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_JSON_CHUNK, _BIN_CHUNK = 0x4E4F534A, 0x004E4942
_MAX_DEPTH = 64
_MODE_POINTS, _MODE_TRIANGLES, _MODE_STRIP, _MODE_FAN = 0, 4, 5, 6


def split_glb(data: bytes, path) -> tuple[bytes, bytes | None]:
    """(JSON chunk, BIN chunk or None) of a GLB file."""
    if len(data) < 20:
        raise TruncatedMeshError(path, f"GLB file of {len(data)} bytes is shorter than its header")
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF":
        raise MeshFormatError(path, "not a GLB file (no 'glTF' signature)")
    if version != 2:
        raise MeshFormatError(path, f"GLB version {version} is not supported (only glTF 2.0)")
    if length > len(data):
        raise TruncatedMeshError(path, f"GLB header declares {length} bytes, the file has {len(data)}")
    position, json_chunk, bin_chunk = 12, None, None
    while position + 8 <= length:
        chunk_length, chunk_type = struct.unpack_from("<II", data, position)
        position += 8
        if position + chunk_length > length:
            raise TruncatedMeshError(path, f"GLB chunk at byte {position - 8} declares {chunk_length} bytes "
                                           f"past the end of the file")
        chunk = data[position:position + chunk_length]
        if chunk_type == _JSON_CHUNK and json_chunk is None:
            json_chunk = chunk
        elif chunk_type == _BIN_CHUNK and bin_chunk is None:
            bin_chunk = chunk
        position += chunk_length
    if json_chunk is None:
        raise MeshFormatError(path, "GLB file has no JSON chunk")
    return json_chunk, bin_chunk


def _decode_model(text: bytes, path):
    import pygltflib

    try:
        document = json.loads(text.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError) as error:
        raise MeshFormatError(path, f"the glTF JSON is not valid ({str(error).splitlines()[0][:80]})") from None
    except RecursionError:
        raise MeshFormatError(path, "the glTF JSON is nested too deeply") from None
    if not isinstance(document, dict) or "asset" not in document:
        raise MeshFormatError(path, "not a glTF model (no 'asset' in the JSON)")
    try:
        return pygltflib.GLTF2.from_json(json.dumps(document))
    except Exception as error:  # noqa: BLE001 - pygltflib's decoder raises many kinds for bad models
        raise MeshFormatError(path, f"malformed glTF model: {type(error).__name__}: {str(error)[:80]}") from None


def _buffers(gltf, bin_chunk: bytes | None, path) -> list[bytes]:
    buffers = []
    for i, buffer in enumerate(gltf.buffers or []):
        uri = buffer.uri
        if uri is None:
            if bin_chunk is None:
                raise MeshFormatError(path, f"glTF buffer {i} has no data (no URI and no GLB binary chunk)")
            data = bin_chunk
        elif uri.startswith("data:"):
            header, _, payload = uri.partition(",")
            if not header.endswith(";base64"):
                raise MeshFormatError(path, f"glTF buffer {i}: only base64 data URIs are supported")
            try:
                data = base64.b64decode(payload, validate=False)
            except (binascii.Error, ValueError):
                raise MeshFormatError(path, f"glTF buffer {i}: broken base64 data") from None
        else:
            file = Path(path).parent / unquote(uri)
            try:
                data = file.read_bytes()
            except OSError:
                raise MeshFileError(path, f"glTF buffer file {uri!r} not found beside the model") from None
        length = buffer.byteLength
        if not isinstance(length, int) or length < 0:
            raise MeshFormatError(path, f"glTF buffer {i} has no valid byteLength")
        if len(data) < length:
            raise TruncatedMeshError(path, f"glTF buffer {i} declares {length} bytes, only {len(data)} are present")
        buffers.append(data[:length])
    return buffers


def read_accessor(gltf, buffers: list[bytes], index, path) -> np.ndarray:
    """(count, width) array of accessor ``index`` (float64 for normalized or float data)."""
    accessors = gltf.accessors or []
    if not isinstance(index, int) or not 0 <= index < len(accessors):
        raise MeshFormatError(path, f"glTF refers to accessor {index!r}, which does not exist")
    accessor = accessors[index]
    code = _COMPONENTS.get(accessor.componentType)
    width = _WIDTHS.get(accessor.type)
    count = accessor.count
    if code is None or width is None or not isinstance(count, int) or count < 0:
        raise MeshFormatError(path, f"glTF accessor {index}: bad componentType/type/count")
    dtype = np.dtype(code)
    check_memory(path, count * width * 8, f"glTF accessor {index}")
    if accessor.bufferView is None:
        values = np.zeros((count, width), dtype)
    else:
        views = gltf.bufferViews or []
        if not isinstance(accessor.bufferView, int) or not 0 <= accessor.bufferView < len(views):
            raise MeshFormatError(path, f"glTF accessor {index} refers to a missing bufferView")
        view = views[accessor.bufferView]
        if not isinstance(view.buffer, int) or not 0 <= view.buffer < len(buffers):
            raise MeshFormatError(path, f"glTF bufferView {accessor.bufferView} refers to a missing buffer")
        buffer = buffers[view.buffer]
        view_start = view.byteOffset or 0
        view_length = view.byteLength
        if not isinstance(view_start, int) or not isinstance(view_length, int) or view_start < 0 or view_length < 0 \
                or view_start + view_length > len(buffer):
            raise TruncatedMeshError(path, f"glTF bufferView {accessor.bufferView} lies outside its buffer")
        item = dtype.itemsize * width
        stride = view.byteStride or item
        offset = accessor.byteOffset or 0
        if not isinstance(stride, int) or not isinstance(offset, int) or stride < item or offset < 0:
            raise MeshFormatError(path, f"glTF accessor {index}: bad byteStride/byteOffset")
        need = offset + (stride * (count - 1) + item if count else 0)
        if need > view_length:
            raise TruncatedMeshError(path, f"glTF accessor {index} needs {need} bytes, its bufferView has {view_length}")
        values = np.ndarray((count, width), dtype=dtype, buffer=buffer, offset=view_start + offset,
                            strides=(stride, dtype.itemsize)).copy()
    if accessor.sparse is not None:
        values = values.copy()
        sparse = accessor.sparse
        fake_indices = type(accessor)(bufferView=sparse.indices.bufferView, byteOffset=sparse.indices.byteOffset or 0,
                                      componentType=sparse.indices.componentType, count=sparse.count, type="SCALAR")
        fake_values = type(accessor)(bufferView=sparse.values.bufferView, byteOffset=sparse.values.byteOffset or 0,
                                     componentType=accessor.componentType, count=sparse.count, type=accessor.type)
        original = gltf.accessors
        gltf.accessors = [fake_indices, fake_values]
        try:
            where = read_accessor(gltf, buffers, 0, path).ravel().astype(np.int64)
            replacement = read_accessor(gltf, buffers, 1, path)
        finally:
            gltf.accessors = original
        if where.size and (where.min() < 0 or where.max() >= count):
            raise MeshFormatError(path, f"glTF accessor {index}: sparse index out of range")
        values[where] = replacement
    if accessor.normalized and dtype.kind in "iu":
        values = np.maximum(values.astype(np.float64) / np.iinfo(dtype).max, -1.0)
    return values


def _node_matrix(node, path) -> np.ndarray:
    if node.matrix is not None:
        m = np.asarray(node.matrix, dtype=np.float64)
        if m.size != 16:
            raise MeshFormatError(path, "a glTF node matrix must have 16 numbers")
        return m.reshape(4, 4).T  # column-major
    result = np.eye(4)
    if node.scale is not None:
        result = np.diag(list(np.asarray(node.scale, dtype=np.float64).reshape(3)) + [1.0]) @ result
    if node.rotation is not None:
        x, y, z, w = np.asarray(node.rotation, dtype=np.float64).reshape(4)
        norm = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
        x, y, z, w = x / norm, y / norm, z / norm, w / norm
        rotation = np.eye(4)
        rotation[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
        result = rotation @ result
    if node.translation is not None:
        translation = np.eye(4)
        translation[:3, 3] = np.asarray(node.translation, dtype=np.float64).reshape(3)
        result = translation @ result
    return result


def _scene_nodes(gltf, path) -> list[tuple[int, np.ndarray]]:
    """(node index, world matrix) of every node of the default scene, depth first."""
    nodes = gltf.nodes or []
    if gltf.scenes:
        scene_index = gltf.scene if isinstance(gltf.scene, int) and 0 <= gltf.scene < len(gltf.scenes) else 0
        roots = list(gltf.scenes[scene_index].nodes or [])
    else:
        children = {c for n in nodes for c in (n.children or [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    out, seen = [], set()
    stack = [(r, np.eye(4), 0) for r in reversed(roots)]
    while stack:
        index, parent, depth = stack.pop()
        if not isinstance(index, int) or not 0 <= index < len(nodes):
            raise MeshFormatError(path, f"glTF scene refers to node {index!r}, which does not exist")
        if index in seen or depth > _MAX_DEPTH:
            raise MeshFormatError(path, f"glTF node {index} appears twice in the scene graph (a cycle)")
        seen.add(index)
        world = parent @ _node_matrix(nodes[index], path)
        out.append((index, world))
        stack.extend((c, world, depth + 1) for c in reversed(nodes[index].children or []))
    return out


def _triangles(indices: np.ndarray, mode: int) -> np.ndarray:
    if mode == _MODE_TRIANGLES:
        return indices[:len(indices) - len(indices) % 3].reshape(-1, 3)
    if len(indices) < 3:
        return np.zeros((0, 3), np.int64)
    k = np.arange(len(indices) - 2)
    if mode == _MODE_STRIP:
        even = (k % 2) == 0
        a = np.where(even, indices[k], indices[k + 1])
        b = np.where(even, indices[k + 1], indices[k])
        return np.stack([a, b, indices[k + 2]], axis=1)
    return np.stack([np.full(len(k), indices[0]), indices[k + 1], indices[k + 2]], axis=1)  # fan


def _texture_path(gltf, material_index, path) -> str | None:
    try:
        material = gltf.materials[material_index]
        texture = gltf.textures[material.pbrMetallicRoughness.baseColorTexture.index]
        uri = gltf.images[texture.source].uri
    except (TypeError, IndexError, AttributeError):
        return None
    if not uri or uri.startswith("data:"):
        return None
    return str(Path(path).parent / unquote(uri))


def read_gltf(data: bytes, path) -> tuple[Mesh, list[str]]:
    """Read glTF/GLB content into one Mesh (primitives concatenated in scene order)."""
    if data.startswith(b"glTF"):
        json_chunk, bin_chunk = split_glb(data, path)
    else:
        json_chunk, bin_chunk = data, None
    gltf = _decode_model(json_chunk, path)
    try:
        return _assemble(gltf, _buffers(gltf, bin_chunk, path), path)
    except (TypeError, AttributeError, KeyError, IndexError, ValueError, OverflowError, struct.error) as error:
        if isinstance(error, (MeshFormatError, EmptyMeshError)):
            raise
        raise MeshFormatError(path, f"malformed glTF model: {type(error).__name__}: {str(error)[:80]}") from None


def _assemble(gltf, buffers, path) -> tuple[Mesh, list[str]]:
    warnings: list[str] = []
    positions, normals, uvs, colors, has_uv, has_normal = [], [], [], [], [], []
    faces, face_groups, face_materials, group_names = [], [], [], []
    texture = None
    n = 0
    skipped_lines = 0
    meshes = gltf.meshes or []
    for node_index, world in _scene_nodes(gltf, path):
        node = gltf.nodes[node_index]
        if node.mesh is None:
            continue
        if not isinstance(node.mesh, int) or not 0 <= node.mesh < len(meshes):
            raise MeshFormatError(path, f"glTF node {node_index} refers to a missing mesh")
        gmesh = meshes[node.mesh]
        group = len(group_names)
        group_names.append(node.name or gmesh.name or f"node{node_index}")
        linear = world[:3, :3]
        normal_matrix = np.linalg.inv(linear).T if abs(np.linalg.det(linear)) > 1e-300 else linear
        flip = np.linalg.det(linear) < 0
        for primitive in gmesh.primitives or []:
            mode = _MODE_TRIANGLES if primitive.mode is None else primitive.mode
            if primitive.attributes.POSITION is None:
                raise MeshFormatError(path, f"glTF mesh {node.mesh} has a primitive without POSITION")
            p = read_accessor(gltf, buffers, primitive.attributes.POSITION, path)
            if p.shape[1] != 3:
                raise MeshFormatError(path, "glTF POSITION must be VEC3")
            p = p.astype(np.float64) @ linear.T + world[:3, 3]
            count = len(p)
            positions.append(p)
            if primitive.attributes.NORMAL is not None:
                q = read_accessor(gltf, buffers, primitive.attributes.NORMAL, path)
                if q.shape != (count, 3):
                    raise MeshFormatError(path, "glTF NORMAL must be VEC3 with one per vertex")
                q = q.astype(np.float64) @ normal_matrix.T
                length = np.linalg.norm(q, axis=1, keepdims=True)
                normals.append(q / np.where(length > 0, length, 1.0))
                has_normal.append(True)
            else:
                normals.append(np.zeros((count, 3)))
                has_normal.append(False)
            if primitive.attributes.TEXCOORD_0 is not None:
                t = read_accessor(gltf, buffers, primitive.attributes.TEXCOORD_0, path).astype(np.float64)
                if t.shape != (count, 2):
                    raise MeshFormatError(path, "glTF TEXCOORD_0 must be VEC2 with one per vertex")
                uvs.append(np.stack([t[:, 0], 1.0 - t[:, 1]], axis=1))
                has_uv.append(np.ones(count, bool))
            else:
                uvs.append(np.zeros((count, 2)))
                has_uv.append(np.zeros(count, bool))
            if primitive.attributes.COLOR_0 is not None:
                c = read_accessor(gltf, buffers, primitive.attributes.COLOR_0, path).astype(np.float64)
                if len(c) != count or c.shape[1] not in (3, 4):
                    raise MeshFormatError(path, "glTF COLOR_0 must be VEC3/VEC4 with one per vertex")
                colors.append(np.hstack([c, np.ones((count, 1))]) if c.shape[1] == 3 else c)
            else:
                colors.append(None)
            if mode in (_MODE_TRIANGLES, _MODE_STRIP, _MODE_FAN):
                if primitive.indices is not None:
                    indices = read_accessor(gltf, buffers, primitive.indices, path).ravel()
                    if indices.dtype.kind not in "iu":
                        raise MeshFormatError(path, "glTF indices must be integers")
                    indices = indices.astype(np.int64)
                else:
                    indices = np.arange(count, dtype=np.int64)
                if indices.size and (indices.min() < 0 or indices.max() >= count):
                    bad = int(np.argmax((indices < 0) | (indices >= count)))
                    from faceapp.errors import FaceIndexError

                    raise FaceIndexError(path, f"glTF mesh {node.mesh} triangle {bad // 3} refers to vertex "
                                               f"{int(indices[bad])}, the primitive has {count} vertices")
                tri = _triangles(indices, mode)
                if flip:
                    tri = tri[:, ::-1]
                faces.append(tri + n)
                face_groups.append(np.full(len(tri), group))
                material = primitive.material if isinstance(primitive.material, int) else -1
                face_materials.append(np.full(len(tri), material))
                if texture is None and material >= 0:
                    texture = _texture_path(gltf, material, path)
            elif mode != _MODE_POINTS:
                skipped_lines += 1
            n += count
    if not positions or n == 0:
        raise EmptyMeshError(path, "the glTF scene has no mesh vertices")
    if skipped_lines:
        warnings.append(f"skipped {skipped_lines} line primitive(s) (their vertices are kept)")
    vertices = np.concatenate(positions)
    check_finite(path, vertices)
    triangles = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    attributes: dict = {}
    if any(has_normal):
        if all(has_normal):
            attributes["vertex_normals"] = np.concatenate(normals)
        else:
            warnings.append("ignored normals given on only some primitives")
    uv_mask = np.concatenate(has_uv)
    if uv_mask.any() and len(triangles):
        attributes["uvs"] = np.concatenate(uvs)
        corners = triangles.ravel()
        attributes["face_uvs"] = np.where(uv_mask[corners], corners, -1)
    if any(c is not None for c in colors):
        filled = [c if c is not None else np.ones((len(p), 4)) for c, p in zip(colors, positions)]
        all_colors = np.clip(np.nan_to_num(np.concatenate(filled)), 0.0, 1.0)
        attributes["colors"] = all_colors[:, :3] if np.all(all_colors[:, 3] == 1.0) else all_colors
    if len(triangles):
        attributes["face_groups"] = np.concatenate(face_groups)
        attributes["group_names"] = tuple(group_names)
        materials = np.concatenate(face_materials)
        if (materials >= 0).any():
            names = tuple((m.name or f"material{i}") for i, m in enumerate(gltf.materials or []))
            if materials.max() < len(names):
                attributes["face_materials"] = materials
                attributes["material_names"] = names
    if texture:
        attributes["texture_path"] = texture
    mesh = build_mesh(path, vertices, triangles.ravel(), np.arange(len(triangles) + 1) * 3,
                      describe=lambda i: f"triangle {i}", **attributes)
    return mesh, warnings


# ---------------------------------------------------------------------------- writing

def _per_vertex_uvs(mesh: Mesh) -> np.ndarray | None:
    """(n, 2) UVs when every vertex has a single UV over all its corners, else None."""
    if mesh.uvs is None or mesh.face_uvs is None or mesh.is_points:
        return None
    per_vertex = np.full((mesh.n_vertices, 2), np.nan)
    corner_uv = np.where((mesh.face_uvs >= 0)[:, None], mesh.uvs[np.maximum(mesh.face_uvs, 0)], np.nan)
    per_vertex[mesh.face_vertices] = corner_uv
    if not np.allclose(per_vertex[mesh.face_vertices], corner_uv, equal_nan=True, atol=0, rtol=0):
        return None
    return np.nan_to_num(per_vertex)


def format_gltf(mesh: Mesh, binary: bool = True) -> tuple[bytes, list[str]]:
    """GLB (or .gltf JSON with an embedded buffer) bytes of ``mesh`` and what could not be kept."""
    import pygltflib

    warnings = ["coordinates rounded to 32-bit floats (glTF)"]
    blob = bytearray()
    views, accessors = [], []

    def add(array: np.ndarray, component: int, kind: str, target=None, bounds=False) -> int:
        data = np.ascontiguousarray(array).tobytes()
        while len(blob) % 4:
            blob.append(0)
        views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        accessor = pygltflib.Accessor(bufferView=len(views) - 1, componentType=component,
                                      count=len(array), type=kind)
        if bounds and len(array):
            accessor.min = array.min(axis=0).tolist()
            accessor.max = array.max(axis=0).tolist()
        accessors.append(accessor)
        return len(accessors) - 1

    attributes = pygltflib.Attributes(
        POSITION=add(mesh.vertices.astype(np.float32), pygltflib.FLOAT, pygltflib.VEC3, pygltflib.ARRAY_BUFFER, True))
    if mesh.vertex_normals is not None:
        attributes.NORMAL = add(mesh.vertex_normal_estimate.astype(np.float32), pygltflib.FLOAT, pygltflib.VEC3,
                                pygltflib.ARRAY_BUFFER)
    uv = _per_vertex_uvs(mesh)
    if uv is not None:
        flipped = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float32)
        attributes.TEXCOORD_0 = add(flipped, pygltflib.FLOAT, pygltflib.VEC2, pygltflib.ARRAY_BUFFER)
    elif mesh.face_uvs is not None:
        warnings.append("UVs not written: they differ between the corners of a vertex (glTF stores one per vertex)")
    if mesh.colors is not None:
        kind = pygltflib.VEC4 if mesh.colors.shape[1] == 4 else pygltflib.VEC3
        attributes.COLOR_0 = add(mesh.colors.astype(np.float32), pygltflib.FLOAT, kind, pygltflib.ARRAY_BUFFER)
    if mesh.is_points:
        primitive = pygltflib.Primitive(attributes=attributes, mode=pygltflib.POINTS)
    else:
        if mesh.kind != "triangles":
            warnings.append("polygons written as fan triangles (glTF holds triangles only)")
        indices = add(mesh.triangles.astype(np.uint32).reshape(-1, 1), pygltflib.UNSIGNED_INT, pygltflib.SCALAR,
                      pygltflib.ELEMENT_ARRAY_BUFFER)
        accessors[indices].count = int(mesh.triangles.size)
        primitive = pygltflib.Primitive(attributes=attributes, indices=indices, mode=pygltflib.TRIANGLES)
    gltf = pygltflib.GLTF2(
        asset=pygltflib.Asset(version="2.0", generator="faceapp"),
        scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(mesh=0, name="mesh")],
        meshes=[pygltflib.Mesh(primitives=[primitive], name="mesh")],
        accessors=accessors, bufferViews=views, buffers=[pygltflib.Buffer(byteLength=len(blob))])
    if binary:
        gltf.set_binary_blob(bytes(blob))
        return b"".join(gltf.save_to_bytes()), warnings
    gltf.buffers[0].uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode("ascii")
    return gltf.gltf_to_json().encode("utf-8"), warnings


def write_gltf(mesh: Mesh, path, fmt: str = "glb") -> list[str]:
    """Write ``mesh`` as GLB (``fmt="glb"``) or a single-file .gltf (``fmt="gltf"``)."""
    if mesh.n_vertices == 0:
        raise MeshWriteError(f"{path}: nothing to write (no vertices)")
    data, warnings = format_gltf(mesh, binary=fmt != "gltf")
    Path(path).write_bytes(data)
    return warnings
