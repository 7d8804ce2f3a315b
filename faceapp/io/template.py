"""The template face: two mesh levels of the ICT face mask with expressions, landmarks and AUs.

The resources (``resources/template/``) are built by ``python -m faceapp.tools.build_template``
from ICT-FaceKit (MIT; the notice travels with them). :func:`load_template` reads and
validates them once and caches the result; every array is read-only.

Conventions: ICT units (cm), +Y up, +Z forward; ``_L``/``_R`` and side "L"/"R" are the
subject's left and right (the subject's left is +X). Triangles are oriented with their normals
pointing out of the face.

Beyond the documented API (a superset, see docs/adr and the brief):

- ``TemplateLevel.sample_ict(ict_vertices)`` evaluates the ICT embedding on any mesh with the
  ICT vertex order (an identity, an expression shape): ``(n, 3)`` positions on the level;
- ``TemplateLevel.deviation(shape)``, ``boundary_vertices`` and ``opening_side_labels(opening,
  radius)`` (which vertices are on the upper / lower lip or lid side of an opening);
- ``Template.ict_region_triangles``: the ICT narrow-face triangulation ``ict_triangles``
  indexes (the fan triangulation of ICT polygons 0..6559, equal to the first rows of
  ``Mesh.triangles`` of the full ICT neutral);
- ``Template.landmark_regions``, ``Template.landmark_multi_pie``;
- ``AUEntry.arkit_shapes``: the ARKit blendshapes (name -> weight) that make the AU, empty
  when ARKit cannot express it (e.g. one side of ARKit's single ``browInnerUp``), and
  ``AUEntry.note``.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from faceapp.errors import TemplateError

LEVEL_NAMES = ("coarse", "dense")
HEAD_FILE = "head.npz"
OPENING_NAMES = ("mouth", "eye_L", "eye_R")
SIDE_NAMES = tuple(f"{o}_{s}" for o in OPENING_NAMES for s in ("upper", "lower"))
N_LANDMARKS = 44
TEMPLATE_FOLDER = "template"
FORMAT_VERSION = 1


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class TemplateLevel:
    """One resolution of the template (arrays are read-only).

    name                 : "coarse" (~1,200 vertices) or "dense" (one subdivision, ~4,700)
    neutral              : (n, 3) float64 source (ICT) neutral, cm, Y up, +Z forward
    triangles            : (t, 3) int64, normals out of the face
    shape_names          : the 55 ICT expression shapes, fixed order
    deviations           : (s, n, 3) float32 shape - neutral, in ``shape_names`` order
    rim                  : (r,) int64 outer boundary loop, ordered (counter-clockwise seen from the front)
    openings             : "mouth", "eye_L", "eye_R" -> ordered loops (from the -X corner, upper side first)
    opening_sides        : "mouth_upper", "mouth_lower", "eye_L_upper", ... -> the loop's vertices on
                           that lip or lid, from the -X corner to the +X corner (corners included)
    landmark_triangles   : (44,) int64 triangle of this level holding each landmark
    landmark_barycentric : (44, 3) float64
    ict_triangles        : (n,) int64 row of ``Template.ict_region_triangles`` holding each vertex
    ict_barycentric      : (n, 3) float64 embedding of each vertex on the ICT neutral
    """

    name: str
    neutral: np.ndarray
    triangles: np.ndarray
    shape_names: tuple[str, ...]
    deviations: np.ndarray
    rim: np.ndarray
    openings: dict[str, np.ndarray]
    opening_sides: dict[str, np.ndarray]
    landmark_triangles: np.ndarray
    landmark_barycentric: np.ndarray
    ict_triangles: np.ndarray
    ict_barycentric: np.ndarray
    ict_region_triangles: np.ndarray = field(repr=False, default=None)

    @property
    def n_vertices(self) -> int:
        return int(len(self.neutral))

    def landmark_positions(self, vertices=None) -> np.ndarray:
        """(44, 3) float: landmark positions on ``vertices`` (n, 3) (default: the neutral)."""
        v = self.neutral if vertices is None else np.asarray(vertices, dtype=np.float64)
        if v.shape != self.neutral.shape:
            raise ValueError(f"vertices must have shape {self.neutral.shape}, got {v.shape}")
        corners = v[self.triangles[self.landmark_triangles]]
        return np.einsum("lk,lkd->ld", self.landmark_barycentric, corners)

    def deviation(self, shape: str) -> np.ndarray:
        """(n, 3) float32: the deviation of one source shape (read-only view)."""
        try:
            return self.deviations[self.shape_names.index(shape)]
        except ValueError:
            raise KeyError(f"unknown shape {shape!r}") from None

    def sample_ict(self, ict_vertices) -> np.ndarray:
        """(n, 3) float: a mesh in ICT vertex order (at least the narrow face vertices) sampled
        at this level's vertices through the ICT embedding."""
        v = np.asarray(ict_vertices, dtype=np.float64)
        needed = int(self.ict_region_triangles.max()) + 1
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < needed:
            raise ValueError(f"ict_vertices must have shape (>= {needed}, 3), got {v.shape}")
        corners = v[self.ict_region_triangles[self.ict_triangles]]
        return np.einsum("nk,nkd->nd", self.ict_barycentric, corners)

    def opening_side_labels(self, opening: str, radius: float | None = None) -> np.ndarray:
        """(n,) int8: +1 where the upper side of ``opening`` ("mouth", "eye_L", "eye_R") is nearer
        along the surface (shortest edge paths) than the lower side, -1 where the lower is, 0
        beyond ``radius`` (same units as ``neutral``; default: everywhere labelled).

        Lets a mapping keep a target's upper-lip or upper-lid vertices on the template's upper
        side (and lower on lower) near the openings.
        """
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        if opening not in self.openings:
            raise KeyError(f"unknown opening {opening!r} (mouth, eye_L, eye_R)")
        from faceapp.core.geometry import triangle_edges

        pairs = triangle_edges(self.triangles)
        length = np.linalg.norm(self.neutral[pairs[:, 0]] - self.neutral[pairs[:, 1]], axis=1)
        n = self.n_vertices
        graph = coo_matrix((length, (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
        upper = self.opening_sides[f"{opening}_upper"][1:-1]
        lower = self.opening_sides[f"{opening}_lower"][1:-1]
        to_upper = dijkstra(graph, directed=False, indices=upper, min_only=True)
        to_lower = dijkstra(graph, directed=False, indices=lower, min_only=True)
        labels = np.where(to_upper < to_lower, 1, -1).astype(np.int8)
        if radius is not None:
            labels[np.minimum(to_upper, to_lower) > radius] = 0
        return labels

    @property
    def boundary_vertices(self) -> np.ndarray:
        """(b,) int64: every vertex of the rim and the openings."""
        return np.concatenate([self.rim, *self.openings.values()])


@dataclass(frozen=True, eq=False)
class AUEntry:
    """One Action Unit as a weighted sum of source shapes.

    key     : "AU12" (both sides), "AU12L", "AU12R", "AU30L", "AU6-raiser", ...
    au      : FACS number
    name    : FACS name, e.g. "Lip corner puller"
    side    : "L", "R" or "both" (subject's left/right)
    shapes  : source shape name -> weight
    arkit   : the single ARKit blendshape that is this AU, or None
    arkit_shapes : ARKit blendshapes (name -> weight) making this AU, {} when ARKit cannot
    note    : remark (e.g. why an alternative exists), or None
    """

    key: str
    au: int
    name: str
    side: str
    shapes: dict[str, float]
    arkit: str | None
    arkit_shapes: dict[str, float] = field(default_factory=dict)
    note: str | None = None


@dataclass(frozen=True, eq=False)
class Template:
    """The template face at two levels with its landmarks and AU table.

    coarse, dense         : the two :class:`TemplateLevel`
    upsample              : (n_dense, n_coarse) csr_matrix, the midpoint-subdivision stencil:
                            ``upsample @ coarse_vertices`` places the dense vertices on the coarse
                            mesh (coarse vertices first, then each edge's midpoint); it carries a
                            coarse fit to the dense level. ``dense.neutral`` differs from
                            ``upsample @ coarse.neutral`` by the projection onto the curved face.
    landmark_names        : the 44 landmark names, fixed order
    landmark_ict_vertices : (44,) int64 vertex index of each landmark on the ICT neutral
    aus                   : every AU entry
    ict_region_triangles  : (t, 3) int64 the ICT narrow-face triangulation the embeddings index
    units                 : the length unit of the template's positions and deviations ("cm")
    head                  : the ICT face + head-and-neck decimated (``faceapp.tools.build_head``): the
                            registration's coarse stage fits it (no shapes, no ICT embedding), or None
    head_to_coarse, head_to_dense : (n_coarse, n_head), (n_dense, n_head) csr_matrix carrying a
                            head displacement to the levels (barycentric in the closest head triangle)
    """

    coarse: TemplateLevel
    dense: TemplateLevel
    upsample: object
    landmark_names: tuple[str, ...]
    landmark_ict_vertices: np.ndarray
    aus: tuple[AUEntry, ...]
    ict_region_triangles: np.ndarray = field(repr=False, default=None)
    landmark_multi_pie: tuple[int, ...] = ()
    landmark_regions: tuple[str, ...] = ()
    folder: Path | None = None
    units: str = "cm"
    head: TemplateLevel | None = None
    head_to_coarse: object = None
    head_to_dense: object = None

    @property
    def shape_names(self) -> tuple[str, ...]:
        return self.coarse.shape_names

    def level(self, level: "TemplateLevel | str") -> TemplateLevel:
        """A level by name ("coarse", "dense") or the level itself."""
        if isinstance(level, TemplateLevel):
            return level
        if level == "coarse":
            return self.coarse
        if level == "dense":
            return self.dense
        raise KeyError(f"unknown template level {level!r} (coarse or dense)")

    def au(self, key: str) -> AUEntry:
        """The AU entry with ``key`` ("AU12", "AU12L", ...)."""
        for entry in self.aus:
            if entry.key == key:
                return entry
        raise KeyError(f"unknown AU {key!r}")

    def au_deviation(self, level: "TemplateLevel | str", key: str) -> np.ndarray:
        """(n, 3) float64: the AU's deviation on a level (weighted sum of its shapes)."""
        lvl = self.level(level)
        entry = self.au(key)
        out = np.zeros((lvl.n_vertices, 3))
        for shape, weight in entry.shapes.items():
            out += weight * lvl.deviation(shape)
        return out

    def landmark_index(self, name: str) -> int:
        """Position of a landmark name in :attr:`landmark_names`."""
        try:
            return self.landmark_names.index(name)
        except ValueError:
            raise KeyError(f"unknown landmark {name!r}") from None

    @property
    def neutral_mesh_paths(self) -> dict[str, Path]:
        """The neutral meshes as OBJ files: {"coarse": path, "dense": path}."""
        return {name: self.folder / f"neutral_{name}.obj" for name in LEVEL_NAMES}


# ---------------------------------------------------------------------------- loading
_cache: dict[str, Template] = {}
_lock = threading.Lock()


def template_folder(resources=None) -> Path:
    """The template resource folder (``resources/template`` unless ``resources`` is given)."""
    if resources is None:
        import faceapp

        return faceapp.resources_dir() / TEMPLATE_FOLDER
    resources = Path(resources)
    return resources / TEMPLATE_FOLDER if (resources / TEMPLATE_FOLDER).is_dir() else resources


def load_template(resources=None) -> Template:
    """Read and validate the template resources (cached per folder).

    resources : the resources folder (holding ``template/``) or the template folder itself;
                default ``faceapp.resources_dir()``.
    Raises :class:`TemplateError` with a one-line reason when files are missing or inconsistent.
    """
    folder = template_folder(resources).resolve()
    key = str(folder)
    with _lock:
        if key not in _cache:
            _cache[key] = _read_template(folder)
        return _cache[key]


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TemplateError(f"template resource missing: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise TemplateError(f"template resource unreadable: {path}: {error}") from None


def _npz_reader(path: Path):
    """``get(name) -> array`` over an .npz resource (TemplateError when missing or unreadable)."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except FileNotFoundError:
        raise TemplateError(f"template resource missing: {path}") from None
    except Exception as error:  # noqa: BLE001 - a corrupt zip raises many kinds
        raise TemplateError(f"template resource unreadable: {path}: {error}") from None

    def get(name: str) -> np.ndarray:
        if name not in arrays:
            raise TemplateError(f"{path}: array {name!r} missing")
        return arrays[name]

    return get


def _sparse(get, prefix: str, path: Path):
    """The csr_matrix stored as ``<prefix>_data/_indices/_indptr/_shape``."""
    from scipy.sparse import csr_matrix

    shape = tuple(int(x) for x in get(f"{prefix}_shape"))
    try:
        return csr_matrix((get(f"{prefix}_data"), get(f"{prefix}_indices"), get(f"{prefix}_indptr")), shape=shape)
    except ValueError as error:
        raise TemplateError(f"{path}: bad {prefix} matrix ({error})") from None


def _read_head(path: Path, shape_names, region) -> dict:
    """The head level of ``head.npz`` (``faceapp.tools.build_head``): {"head", "head_to_coarse",
    "head_to_dense"} for :class:`Template`."""
    get = _npz_reader(path)
    neutral = _readonly(get("neutral").astype(np.float64))
    n = len(neutral)
    head = TemplateLevel(
        name="head", neutral=neutral, triangles=_readonly(get("triangles").astype(np.int64)),
        shape_names=(), deviations=_readonly(np.zeros((0, n, 3), np.float32)),
        rim=_readonly(get("rim").astype(np.int64)),
        openings={o: _readonly(get(f"opening_{o}").astype(np.int64)) for o in OPENING_NAMES}, opening_sides={},
        landmark_triangles=_readonly(get("landmark_triangles").astype(np.int64)),
        landmark_barycentric=_readonly(get("landmark_barycentric").astype(np.float64)),
        ict_triangles=_readonly(np.zeros(n, np.int64)), ict_barycentric=_readonly(np.tile([1.0, 0.0, 0.0], (n, 1))),
        ict_region_triangles=region)
    return {"head": head, "head_to_coarse": _sparse(get, "to_coarse", path),
            "head_to_dense": _sparse(get, "to_dense", path)}


def _read_template(folder: Path) -> Template:
    if not folder.is_dir():
        raise TemplateError(f"template resources not found: {folder} (run python -m faceapp.tools.build_template)")
    meta = _read_json(folder / "template.json")
    landmarks = _read_json(folder / "landmarks.json")
    aus_doc = _read_json(folder / "aus.json")
    if meta.get("format") != "faceapp-template" or meta.get("version") != FORMAT_VERSION:
        raise TemplateError(f"{folder / 'template.json'}: not a version {FORMAT_VERSION} faceapp template")
    get = _npz_reader(folder / "template.npz")
    try:
        shape_names = tuple(str(s) for s in meta["shape_names"])
        landmark_list = landmarks["landmarks"]
        names = tuple(str(entry["name"]) for entry in landmark_list)
        multi_pie = tuple(int(entry["multi_pie"]) for entry in landmark_list)
        regions = tuple(str(entry["region"]) for entry in landmark_list)
        ict_vertices = np.array([int(entry["ict_vertex"]) for entry in landmark_list], dtype=np.int64)
        aus = tuple(AUEntry(key=str(a["key"]), au=int(a["au"]), name=str(a["name"]), side=str(a["side"]),
                            shapes={str(k): float(w) for k, w in a["shapes"].items()},
                            arkit=a.get("arkit"), arkit_shapes={str(k): float(w) for k, w in a.get("arkit_shapes", {}).items()},
                            note=a.get("note")) for a in aus_doc["aus"])
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise TemplateError(f"{folder}: malformed template JSON ({type(error).__name__}: {error})") from None

    region = _readonly(get("ict_region_triangles").astype(np.int64))
    levels = {}
    for level_name in LEVEL_NAMES:
        p = f"{level_name}_"
        levels[level_name] = TemplateLevel(
            name=level_name,
            neutral=_readonly(get(p + "neutral").astype(np.float64)),
            triangles=_readonly(get(p + "triangles").astype(np.int64)),
            shape_names=shape_names,
            deviations=_readonly(get(p + "deviations").astype(np.float32)),
            rim=_readonly(get(p + "rim").astype(np.int64)),
            openings={o: _readonly(get(p + f"opening_{o}").astype(np.int64)) for o in OPENING_NAMES},
            opening_sides={s: _readonly(get(p + f"side_{s}").astype(np.int64)) for s in SIDE_NAMES},
            landmark_triangles=_readonly(get(p + "landmark_triangles").astype(np.int64)),
            landmark_barycentric=_readonly(get(p + "landmark_barycentric").astype(np.float64)),
            ict_triangles=_readonly(get(p + "ict_triangles").astype(np.int64)),
            ict_barycentric=_readonly(get(p + "ict_barycentric").astype(np.float64)),
            ict_region_triangles=region,
        )
    upsample = _sparse(get, "upsample", folder / "template.npz")
    head = _read_head(folder / HEAD_FILE, shape_names, region) if (folder / HEAD_FILE).exists() else {}
    template = Template(coarse=levels["coarse"], dense=levels["dense"], upsample=upsample, landmark_names=names,
                        landmark_ict_vertices=_readonly(ict_vertices), aus=aus, ict_region_triangles=region,
                        landmark_multi_pie=multi_pie, landmark_regions=regions, folder=folder,
                        units=str(meta.get("source", {}).get("units", "cm")), **head)
    problem = template_problem(template)
    if problem:
        raise TemplateError(f"{folder}: inconsistent template: {problem}")
    return template


def template_problem(template: Template) -> str | None:
    """The first inconsistency found in a template, or None (cheap checks, run at load)."""
    names = template.landmark_names
    if len(names) != N_LANDMARKS or len(set(names)) != N_LANDMARKS:
        return f"expected {N_LANDMARKS} unique landmark names, got {len(names)} ({len(set(names))} unique)"
    if template.landmark_ict_vertices.shape != (N_LANDMARKS,):
        return "landmark_ict_vertices must have one index per landmark"
    n_region = int(template.ict_region_triangles.max()) + 1
    if template.landmark_ict_vertices.min() < 0 or template.landmark_ict_vertices.max() >= n_region:
        return "a landmark ICT vertex lies outside the ICT face region"
    shapes = template.shape_names
    if len(set(shapes)) != len(shapes):
        return "shape names are not unique"
    for level in (template.coarse, template.dense):
        n = level.n_vertices
        tag = level.name
        if level.neutral.ndim != 2 or level.neutral.shape[1] != 3 or not np.isfinite(level.neutral).all():
            return f"{tag}: neutral must be finite (n, 3)"
        if level.triangles.ndim != 2 or level.triangles.shape[1] != 3:
            return f"{tag}: triangles must be (t, 3)"
        if level.triangles.min() < 0 or level.triangles.max() >= n:
            return f"{tag}: triangle index out of range"
        if level.deviations.shape != (len(shapes), n, 3) or not np.isfinite(level.deviations).all():
            return f"{tag}: deviations must be finite ({len(shapes)}, {n}, 3), got {level.deviations.shape}"
        for loop_name, loop in [("rim", level.rim), *level.openings.items(), *level.opening_sides.items()]:
            if loop.ndim != 1 or len(loop) < 3 or loop.min() < 0 or loop.max() >= n:
                return f"{tag}: loop {loop_name} is empty or out of range"
        if level.landmark_triangles.shape != (N_LANDMARKS,) or level.landmark_barycentric.shape != (N_LANDMARKS, 3):
            return f"{tag}: landmark embedding must be (44,) and (44, 3)"
        if level.landmark_triangles.min() < 0 or level.landmark_triangles.max() >= len(level.triangles):
            return f"{tag}: landmark triangle out of range"
        if level.ict_triangles.shape != (n,) or level.ict_barycentric.shape != (n, 3):
            return f"{tag}: ICT embedding must be (n,) and (n, 3)"
        if level.ict_triangles.min() < 0 or level.ict_triangles.max() >= len(template.ict_region_triangles):
            return f"{tag}: ICT triangle index out of range"
        for bary in (level.landmark_barycentric, level.ict_barycentric):
            if bary.min() < -1e-9 or not np.allclose(bary.sum(axis=1), 1.0, atol=1e-9):
                return f"{tag}: barycentric coordinates must be non-negative and sum to 1"
    if template.upsample.shape != (template.dense.n_vertices, template.coarse.n_vertices):
        return f"upsample must be ({template.dense.n_vertices}, {template.coarse.n_vertices}), got {template.upsample.shape}"
    if template.head is not None:
        head = template.head
        if head.neutral.ndim != 2 or head.neutral.shape[1] != 3 or not np.isfinite(head.neutral).all():
            return "head: neutral must be finite (n, 3)"
        if head.triangles.ndim != 2 or head.triangles.shape[1] != 3 or head.triangles.min() < 0 \
                or head.triangles.max() >= head.n_vertices:
            return "head: triangles must be (t, 3) indices of its vertices"
        if head.landmark_triangles.shape != (N_LANDMARKS,) or head.landmark_triangles.max() >= len(head.triangles):
            return "head: landmark embedding must be (44,) triangles of the head"
        for name, matrix, level in (("head_to_coarse", template.head_to_coarse, template.coarse),
                                    ("head_to_dense", template.head_to_dense, template.dense)):
            if matrix is None or matrix.shape != (level.n_vertices, head.n_vertices):
                return f"{name} must be ({level.n_vertices}, {head.n_vertices})"
    keys = [a.key for a in template.aus]
    if len(set(keys)) != len(keys):
        return "AU keys are not unique"
    for entry in template.aus:
        unknown = [s for s in entry.shapes if s not in shapes]
        if unknown:
            return f"AU {entry.key} uses unknown shapes {unknown}"
        if entry.side not in ("L", "R", "both"):
            return f"AU {entry.key} has side {entry.side!r} (L, R or both)"
    return None


def template_summary(resources=None) -> dict:
    """What ``faceapp info --template --json`` prints: counts, mesh paths, landmarks, AUs, shapes."""
    t = load_template(resources)
    return {
        "coarse_vertices": t.coarse.n_vertices,
        "dense_vertices": t.dense.n_vertices,
        "coarse_triangles": int(len(t.coarse.triangles)),
        "dense_triangles": int(len(t.dense.triangles)),
        "folder": str(t.folder),
        "neutral_meshes": {name: str(path) for name, path in t.neutral_mesh_paths.items()},
        "landmarks": [{"name": name, "ict_vertex": int(vertex), "multi_pie": mp, "region": region}
                      for name, vertex, mp, region in zip(t.landmark_names, t.landmark_ict_vertices,
                                                          t.landmark_multi_pie, t.landmark_regions)],
        "aus": [{"key": a.key, "au": a.au, "name": a.name, "side": a.side, "shapes": dict(a.shapes),
                 "arkit": a.arkit, "arkit_shapes": dict(a.arkit_shapes)} for a in t.aus],
        "shapes": list(t.shape_names),
        "openings": {name: int(len(loop)) for name, loop in t.coarse.openings.items()},
        "rim_vertices": {"coarse": int(len(t.coarse.rim)), "dense": int(len(t.dense.rim))},
    }
