"""Ground-truth registration targets made from the ICT-FaceKit identities (importable).

Each case is a new face (the ICT neutral plus seeded weighted identity modes), cut to the
face + head-and-neck parts (vertices 0..11247: not just the face mask, so the target extends
beyond the template as real scans do), re-meshed so its topology differs from the template's
(two midpoint subdivisions, then quadric decimation to 5k / 20k / 50k vertices: irregular,
anisotropic triangles unrelated to the ICT quads) or sampled as a noisy point cloud with
outliers, then moved to other units and orientations or stretched and sheared.

Because the identity shares the ICT vertex order, the true position of every template vertex
is known: its ICT embedding (``TemplateLevel.sample_ict``) evaluated on the identity's own
mesh, then the
case's transform. The true 44 landmarks are the identity's vertices at
``template.landmark_ict_vertices``; the ``lmnoise`` cases give the registration landmarks
perturbed by about 1% of the face size, as a person would place them.

Everything is deterministic (seeded). ``python benchmarks/ground_truth.py`` lists the cases.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from faceapp import shared_data_dir  # noqa: E402
from faceapp.core.mesh import Mesh  # noqa: E402

ICT_HEAD_VERTICES = 11248     # face (0..9408) + head and neck (9409..11247)
ICT_HEAD_FACES = 11144
ICT_IDENTITIES = 10
NOISE = 0.002                 # point-cloud noise, standard deviation per axis, fraction of face size
OUTLIERS = 0.02               # fraction of point-cloud points replaced by uniform outliers
LANDMARK_NOISE = 0.01         # RMS landmark perturbation, fraction of face size
CLOUD_POINTS = 30_000


@dataclass(frozen=True, eq=False)
class Face:
    """One synthetic identity: ICT head vertices and the seed/strength that made them."""

    name: str
    coefficients: np.ndarray     # (10,) identity-mode weights
    vertices: np.ndarray         # (26719, 3) every ICT vertex of this identity (cm, Y up, +Z forward)


@dataclass(frozen=True, eq=False)
class GroundTruthCase:
    """A registration target with the true position of every template vertex.

    mesh           : the target (a triangle mesh or a point cloud)
    landmarks      : (44, 3) float  landmarks given to the registration (maybe perturbed)
    true_landmarks : (44, 3) float  exact landmarks
    true_positions : {"coarse": (n_c, 3), "dense": (n_d, 3)} true template vertex positions
    face_size      : diagonal of the true landmarks' bounding box
    transform      : (4, 4) float  the map from ICT coordinates to the target's
    """

    name: str
    description: str
    mesh: Mesh
    landmarks: np.ndarray
    true_landmarks: np.ndarray
    true_positions: dict = field(default_factory=dict)
    face_size: float = 1.0
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def kind(self) -> str:
        return "points" if self.mesh.is_points else "mesh"


# ---------------------------------------------------------------------- the ICT model
@functools.lru_cache(maxsize=1)
def ict_model() -> tuple[Mesh, np.ndarray]:
    """The ICT neutral mesh and its (10, 26719, 3) identity modes (identity_k - neutral)."""
    from faceapp.io.obj import parse_obj

    folder = shared_data_dir() / "ict-facekit" / "FaceXModel"
    neutral, _ = parse_obj((folder / "generic_neutral_mesh.obj").read_text())
    modes = np.stack([parse_obj((folder / f"identity{k:03d}.obj").read_text())[0].vertices - neutral.vertices
                      for k in range(ICT_IDENTITIES)])
    return neutral, modes


def _head_mesh(vertices) -> Mesh:
    """The face + head-and-neck part of an ICT-topology vertex array."""
    neutral, _ = ict_model()
    fo = neutral.face_offsets
    return Mesh(np.asarray(vertices)[:ICT_HEAD_VERTICES], neutral.face_vertices[:fo[ICT_HEAD_FACES]],
                fo[:ICT_HEAD_FACES + 1])


#: seeded identities: (seed, strength); E is a strongly different face
FACES = {"A": (11, 1.0), "B": (12, 1.0), "C": (13, 1.0), "D": (14, 1.0), "E": (15, 2.0)}
#: held-out identities (seeds 100..111, typical faces): no default was chosen on them; a change
#: measured better on the cases of FACES is kept only if it holds here too
HELDOUT_FACES = {f"H{k}": (100 + k, 1.0) for k in range(12)}
#: faces that are not neutral (seeds 200..205, typical identities; no default chosen on them):
#: name -> (seed, strength, pose). A pose is ICT expression weights ({shape: weight}: in the
#: template's own shape space) and/or ("jaw", degrees): the jaw rotated open about a hinge
#: behind and above it, which no weighting of the template's shapes reproduces
POSED_FACES = {
    "P0": (200, 1.0, {"jaw": 5.0}),
    "P1": (201, 1.0, {"jaw": 10.0}),
    "P2": (202, 1.0, {"jawOpen": 0.4}),
    "P3": (203, 1.0, {"mouthSmile_L": 0.5, "mouthSmile_R": 0.5}),
    "P4": (204, 1.0, {"eyeBlink_L": 0.5, "eyeBlink_R": 0.5}),
    "P5": (205, 1.0, {"jaw": 8.0, "mouthSmile_L": 0.3, "mouthSmile_R": 0.3}),
}
ALL_FACES = {**FACES, **HELDOUT_FACES, **{name: spec[:2] for name, spec in POSED_FACES.items()}}


@functools.lru_cache(maxsize=None)
def face(name: str) -> Face:
    """The identity ``name`` (see :data:`FACES`): neutral + seeded weighted identity modes (and
    the pose of a :data:`POSED_FACES` face)."""
    seed, strength = ALL_FACES[name]
    neutral, modes = ict_model()
    rng = np.random.default_rng(seed)
    coefficients = np.clip(rng.normal(0.0, 1.0, ICT_IDENTITIES), -2.5, 2.5) * strength
    vertices = neutral.vertices + np.einsum("k,kvd->vd", coefficients, modes)
    if name in POSED_FACES:
        vertices = posed(vertices, POSED_FACES[name][2])
    return Face(name, coefficients, vertices)


def ict_expression(shape: str) -> np.ndarray:
    """(26719, 3) float: an ICT expression shape minus the ICT neutral."""
    from faceapp.io.obj import parse_obj

    folder = shared_data_dir() / "ict-facekit" / "FaceXModel"
    return parse_obj((folder / f"{shape}.obj").read_text())[0].vertices - ict_model()[0].vertices


def posed(vertices, pose: dict) -> np.ndarray:
    """(n, 3) float: ICT-topology ``vertices`` with ``pose`` (see :data:`POSED_FACES`) applied.

    The jaw turns about the x axis through the top back corner of the region ICT's jawOpen
    moves (about the jaw joint), each vertex by that region's smoothstep weight (ICT cm, Y up, +Z
    forward)."""
    out = np.asarray(vertices, dtype=np.float64).copy()
    for shape, weight in pose.items():
        if shape != "jaw":
            out += weight * ict_expression(shape)
    if "jaw" in pose:
        moved = np.linalg.norm(ict_expression("jawOpen"), axis=1)
        weight = np.clip(moved / np.percentile(moved, 99.5), 0.0, 1.0)
        weight = weight * weight * (3.0 - 2.0 * weight)
        region = out[weight > 0.3]
        hinge = np.array([0.0, region[:, 1].max(), region[:, 2].min()])
        angle = np.radians(pose["jaw"])
        c, s = np.cos(angle), np.sin(angle)
        turn = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        out += weight[:, None] * (((out - hinge) @ turn.T + hinge) - out)
    return out


def true_template_positions(template, vertices) -> dict:
    """Every template level's vertices embedded on an ICT-topology face: {"coarse", "dense"}.

    vertices : (>= 6706, 3) float ICT-ordered vertices of the face
    """
    return {level.name: level.sample_ict(vertices) for level in (template.coarse, template.dense)}


# ---------------------------------------------------------------------- target geometry
def remeshed_head(vertices, target_vertices: int) -> Mesh:
    """The head part re-meshed: two midpoint subdivisions, then quadric decimation.

    target_vertices : about how many vertices the result has (decimated to twice as many triangles)
    """
    import fast_simplification
    import trimesh

    head = _head_mesh(vertices)
    v, f = trimesh.remesh.subdivide(head.vertices, head.triangles)
    v, f = trimesh.remesh.subdivide(v, f)
    v, f = fast_simplification.simplify(v, f, target_count=2 * int(target_vertices))
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return Mesh.from_triangles(np.asarray(v)[used], remap[f])


def noisy_cloud(vertices, count: int, face_size: float, seed: int) -> Mesh:
    """Area-uniform samples of the head surface with Gaussian noise and uniform outliers."""
    head = _head_mesh(vertices)
    rng = np.random.default_rng(seed)
    tris = head.vertices[head.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    which = rng.choice(len(tris), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = np.einsum("mk,mkd->md", bary, tris[which])
    points += rng.normal(0.0, NOISE * face_size, points.shape)
    n_out = int(OUTLIERS * count)
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = 0.1 * (hi - lo)
    points[rng.choice(count, n_out, replace=False)] = rng.uniform(lo - pad, hi + pad, (n_out, 3))
    return Mesh.points(points)


def rotation_about(axis: str, degrees: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler(axis, degrees, degrees=True).as_matrix()


def random_rotation(seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=seed).as_matrix()


def stretch_shear(axis: int, stretch: float = 1.3, shear: float = 0.2) -> np.ndarray:
    """(3, 3) float: stretch ``axis`` by ``stretch`` and shear it along the next axis."""
    m = np.eye(3)
    m[axis, axis] = stretch
    m[axis, (axis + 1) % 3] = shear
    return m


# ---------------------------------------------------------------------- the cases
#: name -> (face, geometry, linear map (3,3) or None, scale, landmark noise, description)
#: geometry: ("mesh", vertices) or ("points", count)
CASES = {
    "remesh5k_A": ("A", ("mesh", 5_000), None, 1.0, False, "re-meshed 5k vertices"),
    "remesh20k_B": ("B", ("mesh", 20_000), None, 1.0, False, "re-meshed 20k vertices"),
    "remesh50k_C": ("C", ("mesh", 50_000), None, 1.0, False, "re-meshed 50k vertices"),
    "remesh20k_E_strong": ("E", ("mesh", 20_000), None, 1.0, False, "strongly different face (2x modes), 20k"),
    "points_A": ("A", ("points", CLOUD_POINTS), None, 1.0, False, "noisy point cloud, 2% outliers"),
    "points_D_rot10x": ("D", ("points", CLOUD_POINTS), "random:5", 10.0, False,
                        "noisy point cloud, random rotation, 10x units"),
    "scale0.01_B_rot": ("B", ("mesh", 20_000), "random:3", 0.01, False, "0.01x units, random rotation"),
    "scale10_C_facing-z": ("C", ("mesh", 20_000), "y:180", 10.0, False, "10x units, facing -Z"),
    "scale100_D_zup": ("D", ("mesh", 20_000), "x:90", 100.0, False, "100x units, Z up"),
    "stretch_y_A": ("A", ("mesh", 20_000), "stretch:1", 1.0, False, "stretched 30% along Y and sheared"),
    "stretch_x_E": ("E", ("mesh", 20_000), "stretch:0", 1.0, False,
                    "strongly different face stretched 30% along X and sheared"),
    "stretch_z_B_points": ("B", ("points", CLOUD_POINTS), "stretch:2", 1.0, False,
                           "noisy point cloud stretched 30% along Z and sheared"),
    "lmnoise_C": ("C", ("mesh", 20_000), None, 1.0, True, "landmarks perturbed by 1% of face size"),
    "lmnoise_E_rot": ("E", ("mesh", 20_000), "random:7", 1.0, True,
                      "strongly different face, perturbed landmarks, random rotation"),
}

#: one case per held-out identity: re-meshed at 8k / 15k / 30k vertices, every other one in other
#: units and a random orientation
HELDOUT_CASES = {
    f"heldout{k}_{(8, 15, 30)[k % 3]}k" + ("_rot" if k % 2 else ""):
        (f"H{k}", ("mesh", (8_000, 15_000, 30_000)[k % 3]), f"random:{40 + k}" if k % 2 else None,
         (0.1, 1.0, 30.0)[k % 3] if k % 2 else 1.0, False, "held-out identity")
    for k in range(len(HELDOUT_FACES))
}
#: one case per posed face, re-meshed at 15k vertices, every other one in other units and a
#: random orientation
POSED_CASES = {
    f"posed{k}_{label}" + ("_rot" if k % 2 else ""):
        (f"P{k}", ("mesh", 15_000), f"random:{60 + k}" if k % 2 else None, 10.0 if k % 2 else 1.0, False,
         f"not neutral: {description}")
    for k, (label, description) in enumerate((("jaw5", "jaw turned 5 degrees open"),
                                              ("jaw10", "jaw turned 10 degrees open"),
                                              ("jawopen", "jawOpen 0.4"), ("smile", "smile 0.5"),
                                              ("blink", "eyes half closed (blink 0.5)"),
                                              ("jaw8smile", "jaw turned 8 degrees, smile 0.3")))
}
ALL_CASES = {**CASES, **HELDOUT_CASES, **POSED_CASES}

QUICK_CASES = ("remesh20k_B", "points_A", "stretch_y_A", "scale0.01_B_rot", "lmnoise_C")


def case_names(quick: bool = False, heldout: bool = False, posed: bool = False) -> list[str]:
    """The cases' names: every case of :data:`CASES` (or the quick subset), then the held-out
    ones, then the posed ones."""
    return (list(QUICK_CASES if quick else CASES) + (list(HELDOUT_CASES) if heldout else [])
            + (list(POSED_CASES) if posed else []))


def is_posed(name: str) -> bool:
    """Whether case ``name`` is one of the posed faces' (:data:`POSED_CASES`)."""
    return name in POSED_CASES


def is_heldout(name: str) -> bool:
    """Whether case ``name`` is one of the held-out identities' (:data:`HELDOUT_CASES`)."""
    return name in HELDOUT_CASES


def _linear(spec) -> np.ndarray:
    if spec is None:
        return np.eye(3)
    kind, value = spec.split(":")
    if kind == "random":
        return random_rotation(int(value))
    if kind == "stretch":
        return stretch_shear(int(value))
    return rotation_about(kind, float(value))


@functools.lru_cache(maxsize=None)
def _geometry(face_name: str, geometry: tuple) -> Mesh:
    kind, amount = geometry
    vertices = face(face_name).vertices
    if kind == "mesh":
        return remeshed_head(vertices, amount)
    return None  # clouds are sampled per case (their noise is relative to the face size)


def make_case(name: str, template=None) -> GroundTruthCase:
    """Build the ground-truth case ``name`` (see :data:`CASES`) for ``template``."""
    if template is None:
        from faceapp.io.template import load_template

        template = load_template()
    face_name, geometry, linear_spec, scale, perturb, description = ALL_CASES[name]
    identity = face(face_name)
    seed = sum(ord(c) for c in name)
    true_landmarks_ict = identity.vertices[np.asarray(template.landmark_ict_vertices)]
    size_ict = float(np.linalg.norm(true_landmarks_ict.max(axis=0) - true_landmarks_ict.min(axis=0)))
    if geometry[0] == "mesh":
        mesh = _geometry(face_name, geometry)
    else:
        mesh = noisy_cloud(identity.vertices, geometry[1], size_ict, seed)
    linear = scale * _linear(linear_spec)
    rng = np.random.default_rng(seed)
    translation = rng.uniform(-1.0, 1.0, 3) * 3.0 * size_ict * scale
    transform = np.eye(4)
    transform[:3, :3] = linear
    transform[:3, 3] = translation

    def move(points):
        return np.asarray(points) @ linear.T + translation

    target = mesh.with_vertices(move(mesh.vertices))
    true_landmarks = move(true_landmarks_ict)
    face_size = float(np.linalg.norm(true_landmarks.max(axis=0) - true_landmarks.min(axis=0)))
    landmarks = true_landmarks.copy()
    if perturb:
        landmarks += rng.normal(0.0, LANDMARK_NOISE * face_size / np.sqrt(3.0), landmarks.shape)
    truth = {k: move(v) for k, v in true_template_positions(template, identity.vertices).items()}
    return GroundTruthCase(name, description, target, landmarks, true_landmarks, truth, face_size, transform)


def cases(quick: bool = False, template=None, names=None):
    """Yield the ground-truth cases (all, the quick subset, or ``names``)."""
    for name in names or case_names(quick):
        yield make_case(name, template)


if __name__ == "__main__":
    for name, spec in ALL_CASES.items():
        print(f"{name:24s} {spec[-1]}")
