"""Deviation transfer: source expression deviations onto the conformed target template (SPEC 2).

The source is the template in neutral pose plus one deviation per shape, all on the template's
topology; the target is the *conformed* template (same topology, the target's shape). Four
methods share one interface::

    transfer = prepare_transfer("localmap", source_neutral, target_neutral, triangles, rim)
    target_deviations = transfer.apply(source_deviations)       # (s, n, 3) -> (s, n, 3)

``prepare_transfer`` does everything that depends only on the two neutrals (the global
similarity, per-vertex frames, and the sparse factorisation, ONCE per target: x, y and z and
every shape share it); ``apply`` transfers any batch of shapes with back-substitutions.

First the source is moved into the target's frame with one similarity (Umeyama over all
template vertices, source neutral -> target neutral), so every per-vertex quantity below is
free of the target's global rotation and scale. Then:

``"copy"``
    The aligned deviation itself, ``d_i = s R delta_i`` (what simple tools do).
``"paper"``
    The paper's 1-ring transforms: ``V_i = [v_i - v_j ..., h_i n_i]`` (the length-consistent
    extra column: unit area-weighted normal times the mean 1-ring edge length, recomputed on
    the deformed source), ``T_i = V~_i V_i^T (V_i V_i^T)^-1``, and the deformed target solves
    ``min sum_i sum_j |(x_i - x_j) - T_i (t_i - t_j)|^2 + w_a sum_rim |x_k - a_k|^2`` with
    uniform edge rows and soft anchors on the outer rim only.
``"localmap"``
    The deviation-space local map: ``K_i`` maps the source neutral's 1-ring edges onto the
    target neutral's (lightly regularised toward the global affine fit of the two neutrals),
    ``d_i = K_i delta_i``. If the target is an affine image ``A`` of the source, every ``K_i``
    is exactly ``A`` and so is the transferred expression (equivariance). Optionally the edge
    deviations ``K_i (delta_i - delta_j)`` are integrated with the paper's system instead.
``"sumner"``
    Sumner-Popovic deformation transfer: per-triangle deformation gradients with a fourth
    vertex ``v_1 + (e_1 x e_2) / sqrt|e_1 x e_2|``, rows weighted by sqrt(area), rim anchors.

Every method works on deviations (displacements), never on positions, so a zero deviation
gives exactly zero: neutral in, neutral out, to machine precision.

**Expression scale.** By default the source deviations are moved into the target's frame by
the full similarity ``s R``: expressions scale with the face (a face 10% smaller smiles 10%
less far). That is the only correct choice when the target's units are unknown, since units
arrive through the same ``s``. ``expression_scale=k`` replaces ``s`` by ``k`` (source length
units -> target length units, e.g. 10 for a source in cm and a target in mm): the expressions
keep the source's physical size on a face of any size (ICT-FaceKit adds the same expression,
in cm, to every identity). The local map still adapts them to the face's local shape.

The default method and weights were chosen on ``benchmarks/transfer.py`` (see
``docs/adr/0004-transfer-method.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from faceapp.core.geometry import triangle_edges
from faceapp.core.rigid import Similarity, affine_from_points, similarity_from_points
from faceapp.core.sparse_factor import SparseFactor
# the method names (and the user's settings) live in a module without scipy: the GUI and the
# project file read them at start-up
from faceapp.core.transfer_settings import METHODS
from faceapp.core.types import FloatArray, IntArray, as_finite_points, as_triangles

RIM_ANCHORS = ("copy", "still")
LOCALMAP_PRIORS = ("affine", "similarity")


@dataclass(frozen=True)
class TransferOptions:
    """Weights of the transfer methods (defaults chosen on ``benchmarks/transfer.py``).

    rim_weight : weight ``w_a`` of the soft rim anchors relative to one uniform edge row
        ("paper", "sumner" and the integrated "localmap"). Both are position rows, so the
        ratio is unitless.
    rim_anchor : what the rim anchors hold: ``"copy"`` (the rim follows the aligned source
        deviation, so a shape that moves the rim, e.g. jawOpen at the chin, is not pinned) or
        ``"still"`` (the rim stays at the neutral).
    localmap_regularization : ``lambda`` of the local map, relative to the squared mean 1-ring
        edge length: ``K_i = argmin |K E_s - E_t|^2 + lambda h_i^2 |K - K_0|^2``.
    localmap_prior : ``K_0``: ``"affine"`` (the global affine fit of the aligned source neutral
        to the target neutral; keeps the map exact for affine images) or ``"similarity"``
        (the identity in the aligned frame).
    localmap_integrate : integrate the local map's edge deviations with the paper's sparse
        system instead of mapping each vertex's deviation directly.
    """

    rim_weight: float = 10.0
    rim_anchor: str = "copy"
    localmap_regularization: float = 10.0
    localmap_prior: str = "affine"
    localmap_integrate: bool = False

    def __post_init__(self):
        if not (np.isfinite(self.rim_weight) and self.rim_weight > 0):
            raise ValueError(f"rim_weight must be positive, got {self.rim_weight}")
        if self.rim_anchor not in RIM_ANCHORS:
            raise ValueError(f"rim_anchor must be one of {RIM_ANCHORS}, got {self.rim_anchor!r}")
        if not (np.isfinite(self.localmap_regularization) and self.localmap_regularization >= 0):
            raise ValueError("localmap_regularization must be >= 0")
        if self.localmap_prior not in LOCALMAP_PRIORS:
            raise ValueError(f"localmap_prior must be one of {LOCALMAP_PRIORS}, got {self.localmap_prior!r}")


# ---------------------------------------------------------------------------------------------
# mesh quantities shared by the methods


def directed_edges(triangles, n_vertices: int) -> IntArray:
    """(e, 2) int: every 1-ring pair ``(i, j)``, ``j`` a neighbour of ``i``, both directions.

    triangles : (t, 3) int
    """
    pairs = triangle_edges(as_triangles(triangles, n_vertices, "triangles"))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.concatenate([pairs, pairs[:, ::-1]])


def vertex_normals_batch(positions, triangles, incidence=None) -> FloatArray:
    """(s, n, 3) float: unit area-weighted vertex normals of every pose in ``positions``.

    positions : (s, n, 3) float
    triangles : (t, 3) int
    incidence : (n, t) sparse vertex-triangle incidence (built when None)
    """
    p = np.asarray(positions, dtype=np.float64)
    s, n, _ = p.shape
    f = np.asarray(triangles, dtype=np.int64)
    if incidence is None:
        incidence = _vertex_triangle_incidence(f, n)
    cross = np.cross(p[:, f[:, 1]] - p[:, f[:, 0]], p[:, f[:, 2]] - p[:, f[:, 0]])  # (s, t, 3)
    summed = incidence @ cross.transpose(1, 0, 2).reshape(len(f), 3 * s)          # (n, 3s)
    normals = summed.reshape(n, s, 3).transpose(1, 0, 2)
    length = np.linalg.norm(normals, axis=2, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def _vertex_triangle_incidence(triangles, n_vertices: int):
    t = len(triangles)
    rows = np.asarray(triangles, dtype=np.int64).ravel()
    cols = np.repeat(np.arange(t), 3)
    return sp.csr_matrix((np.ones(3 * t), (rows, cols)), shape=(n_vertices, t))


def _batch(deviations, n_vertices: int) -> tuple[FloatArray, bool]:
    d = np.asarray(deviations)
    single = d.ndim == 2
    if single:
        d = d[None]
    if d.ndim != 3 or d.shape[1:] != (n_vertices, 3):
        raise ValueError(f"source_deviations must have shape (s, {n_vertices}, 3) or ({n_vertices}, 3), got {np.shape(deviations)}")
    d = np.asarray(d, dtype=np.float64)
    if not np.isfinite(d).all():
        raise ValueError("source_deviations has NaN or infinite values")
    return d, single


# ---------------------------------------------------------------------------------------------
# the 1-ring edge system shared by "paper" and the integrated "localmap"


class EdgeSystem:
    """``min sum_(i,j) |(u_i - u_j) - r_ij|^2 + w sum_(k in rim) |u_k - a_k|^2``, factored once.

    edges  : (e, 2) int directed 1-ring pairs (uniform rows)
    rim    : (r,) int anchored vertices
    weight : rim weight ``w``
    """

    def __init__(self, edges, rim, n_vertices: int, weight: float):
        e = len(edges)
        rows = np.repeat(np.arange(e), 2)
        cols = np.asarray(edges, dtype=np.int64).ravel()
        vals = np.tile([1.0, -1.0], e)
        self.difference = sp.csr_matrix((vals, (rows, cols)), shape=(e, n_vertices))
        self.rim = np.asarray(rim, dtype=np.int64)
        self.weight = float(weight)
        anchor = sp.csr_matrix((np.full(len(self.rim), self.weight), (self.rim, self.rim)),
                               shape=(n_vertices, n_vertices))
        self.difference_t = self.difference.T.tocsr()
        self.factor = SparseFactor((self.difference_t @ self.difference + anchor).tocoo())

    def solve(self, edge_rhs, rim_rhs) -> FloatArray:
        """(n, k) float from edge targets (e, k) and rim anchor values (r, k)."""
        b = self.difference_t @ edge_rhs
        np.add.at(b, self.rim, self.weight * np.asarray(rim_rhs))
        return self.factor.solve(b)


# ---------------------------------------------------------------------------------------------
# the transfer object


@dataclass(frozen=True, eq=False)
class Transfer:
    """A transfer prepared for one (source neutral, target neutral) pair; see the module doc.

    method        : one of :data:`METHODS`
    similarity    : the source -> target similarity applied first
    source_neutral: (n, 3) float the source neutral moved into the target frame
    target_neutral: (n, 3) float the conformed target neutral
    triangles     : (t, 3) int
    rim           : (r,) int
    options       : the weights used
    expression_scale : None (deviations scaled by the similarity's scale, with the face) or the
                    source -> target length-unit factor (deviations keep their physical size)
    """

    method: str
    similarity: Similarity
    source_neutral: FloatArray
    target_neutral: FloatArray
    triangles: IntArray
    rim: IntArray
    options: TransferOptions = field(default_factory=TransferOptions)
    expression_scale: float | None = None

    @property
    def n_vertices(self) -> int:
        return int(len(self.target_neutral))

    @property
    def deviation_scale(self) -> float:
        """The factor source deviations are scaled by on their way into the target frame."""
        return self.similarity.scale if self.expression_scale is None else float(self.expression_scale)

    def apply(self, source_deviations) -> FloatArray:
        """Target deviations of every source shape.

        source_deviations : (s, n, 3) float (or (n, 3) for one shape), in the source's frame
        returns           : (s, n, 3) float (or (n, 3)), in the target's frame
        """
        d, single = _batch(source_deviations, self.n_vertices)
        aligned = self.deviation_scale * (d @ self.similarity.rotation.T)   # the deltas in the target frame
        out = getattr(self, f"_apply_{self.method}")(aligned)
        return out[0] if single else out

    # ------------------------------------------------------------------ shared precomputation
    @cached_property
    def _edges(self) -> IntArray:
        return directed_edges(self.triangles, self.n_vertices)

    @cached_property
    def _incidence(self):
        """(n, e) sparse: sums a per-edge quantity into the edge's first vertex."""
        e = self._edges
        return sp.csr_matrix((np.ones(len(e)), (e[:, 0], np.arange(len(e)))), shape=(self.n_vertices, len(e)))

    @cached_property
    def _ring_length(self) -> FloatArray:
        """(n,) float: mean 1-ring edge length on the aligned source neutral."""
        e = self._edges
        lengths = np.linalg.norm(self.source_neutral[e[:, 0]] - self.source_neutral[e[:, 1]], axis=1)
        count = np.bincount(e[:, 0], minlength=self.n_vertices)
        total = np.bincount(e[:, 0], weights=lengths, minlength=self.n_vertices)
        return total / np.maximum(count, 1)

    @cached_property
    def _edge_system(self) -> EdgeSystem:
        return EdgeSystem(self._edges, self.rim, self.n_vertices, self.options.rim_weight)

    def _rim_values(self, deviations) -> FloatArray:
        """(r, 3s) float: rim anchor values (deviations) for a batch (s, n, 3)."""
        s = len(deviations)
        if self.options.rim_anchor == "still":
            return np.zeros((len(self.rim), 3 * s))
        return deviations[:, self.rim].transpose(1, 0, 2).reshape(len(self.rim), 3 * s)

    def _edge_solve(self, edge_rhs, rim_rhs, s: int) -> FloatArray:
        """Solve the edge system for ``s`` shapes: (e, 3s) and (r, 3s) -> (s, n, 3)."""
        u = self._edge_system.solve(edge_rhs, rim_rhs)
        return u.reshape(self.n_vertices, s, 3).transpose(1, 0, 2)

    def prepare(self) -> "Transfer":
        """Build and factor this method's system now (``prepare_transfer`` calls it)."""
        if self.method in ("paper",) or (self.method == "localmap" and self.options.localmap_integrate):
            self._edge_system
        if self.method == "paper":
            self._paper_frames
        if self.method == "localmap":
            self._local_maps
        if self.method == "sumner":
            self._sumner_system
        return self

    # ------------------------------------------------------------------ "copy"
    def _apply_copy(self, aligned) -> FloatArray:
        return aligned

    # ------------------------------------------------------------------ "paper"
    @cached_property
    def _paper_frames(self):
        """Per-vertex source frames: (e, 3) edges, (n, 3) extra column, (n, 3, 3) (V V^T)^-1."""
        e = self._edges
        p = self.source_neutral
        edge_vectors = p[e[:, 0]] - p[e[:, 1]]
        normals = vertex_normals_batch(p[None], self.triangles)[0]
        column = self._ring_length[:, None] * normals
        gram = np.einsum("ea,eb->eab", edge_vectors, edge_vectors).reshape(len(e), 9)
        gram = (self._incidence @ gram).reshape(-1, 3, 3) + np.einsum("na,nb->nab", column, column)
        target_edges = self.target_neutral[e[:, 0]] - self.target_neutral[e[:, 1]]
        return edge_vectors, column, np.linalg.inv(gram), target_edges, _vertex_triangle_incidence(self.triangles, self.n_vertices)

    def source_transforms(self, aligned_deviations) -> FloatArray:
        """(s, n, 3, 3) float: ``T_i - I`` of the paper's method for aligned deviations (s, n, 3)."""
        edge_vectors, column, gram_inv, _, tri_incidence = self._paper_frames
        d = np.asarray(aligned_deviations, dtype=np.float64)
        s, n = d.shape[:2]
        e = self._edges
        d_edges = d[:, e[:, 0]] - d[:, e[:, 1]]                                    # (s, e, 3)
        normals = vertex_normals_batch(self.source_neutral[None] + d, self.triangles, tri_incidence)
        d_column = self._ring_length[None, :, None] * normals - column[None]      # (s, n, 3)
        # M_i = sum_j (dV)_ij V_ij^T + dc_i c_i^T, accumulated one column of V at a time
        flat = d_edges.transpose(1, 0, 2).reshape(len(e), 3 * s)
        m = np.empty((n, s, 3, 3))
        for b in range(3):
            m[:, :, :, b] = (self._incidence @ (flat * edge_vectors[:, b:b + 1])).reshape(n, s, 3)
        m += np.einsum("sna,nb->nsab", d_column, column)
        return np.einsum("nsab,nbc->snac", m, gram_inv)

    def _apply_paper(self, aligned) -> FloatArray:
        _, _, _, target_edges, _ = self._paper_frames
        s = len(aligned)
        transforms = self.source_transforms(aligned)                               # (s, n, 3, 3)
        first = self._edges[:, 0]
        rhs = np.einsum("seab,eb->esa", transforms[:, first], target_edges).reshape(len(first), 3 * s)
        return self._edge_solve(rhs, self._rim_values(aligned), s)

    # ------------------------------------------------------------------ "localmap"
    @cached_property
    def _local_maps(self) -> FloatArray:
        """(n, 3, 3) float: ``K_i`` mapping the source neutral's 1-ring onto the target's."""
        e = self._edges
        p, q = self.source_neutral, self.target_neutral
        es = p[e[:, 0]] - p[e[:, 1]]
        et = q[e[:, 0]] - q[e[:, 1]]
        ss = (self._incidence @ np.einsum("ea,eb->eab", es, es).reshape(len(e), 9)).reshape(-1, 3, 3)
        ts = (self._incidence @ np.einsum("ea,eb->eab", et, es).reshape(len(e), 9)).reshape(-1, 3, 3)
        if self.options.localmap_prior == "affine":
            prior = affine_from_points(p, q).linear
        else:
            prior = np.eye(3)
        lam = self.options.localmap_regularization * self._ring_length ** 2
        eye = np.eye(3)[None]
        # K (ss + lam I) = ts + lam K0   ->   K = (ts + lam K0) (ss + lam I)^-1
        lhs = ss + lam[:, None, None] * eye
        rhs = ts + lam[:, None, None] * prior[None]
        return np.linalg.solve(lhs.transpose(0, 2, 1), rhs.transpose(0, 2, 1)).transpose(0, 2, 1)

    def _apply_localmap(self, aligned) -> FloatArray:
        k = self._local_maps
        if not self.options.localmap_integrate:
            return np.einsum("nab,snb->sna", k, aligned)
        s = len(aligned)
        e = self._edges
        d_edges = aligned[:, e[:, 0]] - aligned[:, e[:, 1]]                        # (s, e, 3)
        rhs = np.einsum("eab,seb->esa", k[e[:, 0]], d_edges).reshape(len(e), 3 * s)
        mapped_rim = np.einsum("rab,srb->sra", k[self.rim], aligned[:, self.rim])
        if self.options.rim_anchor == "still":
            rim_rhs = np.zeros((len(self.rim), 3 * s))
        else:
            rim_rhs = mapped_rim.transpose(1, 0, 2).reshape(len(self.rim), 3 * s)
        return self._edge_solve(rhs, rim_rhs, s)

    # ------------------------------------------------------------------ "sumner"
    @cached_property
    def _sumner_system(self):
        """The gradient operator, its factor and the source frames of Sumner-Popovic transfer."""
        f = self.triangles
        n, t = self.n_vertices, len(f)
        p, q = self.source_neutral, self.target_neutral
        source_frames = _triangle_frames(p, f)                                    # (t, 3, 3)
        source_inv = np.linalg.inv(source_frames)
        target_frames = _triangle_frames(q, f)
        target_inv = np.linalg.inv(target_frames)
        area = 0.5 * np.linalg.norm(np.cross(q[f[:, 1]] - q[f[:, 0]], q[f[:, 2]] - q[f[:, 0]]), axis=1)
        weight = np.sqrt(area)
        # unknowns: n vertices then t fourth vertices. Row k of triangle j (k = 0..2) is
        # sum_m Winv[m, k] (u_{m+1} - u_0), the k-th column of the gradient for one coordinate.
        corners = np.concatenate([f, (n + np.arange(t))[:, None]], axis=1)      # (t, 4)
        edge_op = np.array([[-1.0, 1, 0, 0], [-1, 0, 1, 0], [-1, 0, 0, 1]])       # (3, 4)
        coeff = np.einsum("tmk,mc->tkc", target_inv, edge_op) * weight[:, None, None]  # (t, 3, 4)
        rows = np.repeat(np.arange(3 * t), 4)
        cols = np.repeat(corners[:, None, :], 3, axis=1).ravel()
        gradient = sp.csr_matrix((coeff.ravel(), (rows, cols)), shape=(3 * t, n + t))
        w = self.options.rim_weight        # gradient rows and anchor rows are both lengths
        anchor = sp.csr_matrix((np.full(len(self.rim), w), (self.rim, self.rim)), shape=(n + t, n + t))
        gradient_t = gradient.T.tocsr()
        factor = SparseFactor((gradient_t @ gradient + anchor).tocoo())
        return source_frames, source_inv, weight, gradient_t, factor, w

    def _apply_sumner(self, aligned) -> FloatArray:
        source_frames, source_inv, weight, gradient_t, factor, w = self._sumner_system
        f = self.triangles
        s, n, t = len(aligned), self.n_vertices, len(f)
        deformed = _triangle_frames(self.source_neutral[None] + aligned, f)        # (s, t, 3, 3)
        change = np.einsum("stab,tbc->stac", deformed - source_frames[None], source_inv)  # S - I
        # rhs row (j, k), column (shape, coord c) = weight_j * (S - I)[c, k]
        rhs = (change.transpose(1, 3, 0, 2) * weight[:, None, None, None]).reshape(3 * t, 3 * s)
        b = gradient_t @ rhs
        b[self.rim] += w * self._rim_values(aligned)
        u = factor.solve(b)[:n]
        return u.reshape(n, s, 3).transpose(1, 0, 2)


def _triangle_frames(positions, triangles) -> FloatArray:
    """(..., t, 3, 3) float: columns ``[e1, e2, (e1 x e2) / sqrt|e1 x e2|]`` of every triangle."""
    p = np.asarray(positions, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    e1 = p[..., f[:, 1], :] - p[..., f[:, 0], :]
    e2 = p[..., f[:, 2], :] - p[..., f[:, 0], :]
    cross = np.cross(e1, e2)
    length = np.linalg.norm(cross, axis=-1, keepdims=True)
    fourth = cross / np.sqrt(np.where(length > 0, length, 1.0))
    return np.stack([e1, e2, fourth], axis=-1)


# ---------------------------------------------------------------------------------------------
# public entry points


def prepare_transfer(method: str, source_neutral, target_neutral, triangles, rim,
                     options: TransferOptions | None = None, expression_scale: float | None = None) -> Transfer:
    """Prepare (and factor, once) a transfer from the source template to a conformed target.

    method         : one of :data:`METHODS`
    source_neutral : (n, 3) float the source template's neutral
    target_neutral : (n, 3) float the conformed target neutral (same topology)
    triangles      : (t, 3) int the template's triangles
    rim            : (r,) int the template's outer rim vertices (soft anchors); never openings
    options        : :class:`TransferOptions` (defaults when None)
    expression_scale : None (default: expressions scale with the face) or the factor from source
                     to target length units (expressions keep their physical size); see the module doc
    """
    if method not in METHODS:
        raise ValueError(f"unknown transfer method {method!r}; choose one of {', '.join(METHODS)}")
    p = as_finite_points(source_neutral, "source_neutral")
    q = as_finite_points(target_neutral, "target_neutral")
    if p.shape != q.shape:
        raise ValueError(f"source_neutral and target_neutral must have the same shape, got {p.shape} and {q.shape}")
    f = as_triangles(triangles, len(p), "triangles")
    if len(f) == 0:
        raise ValueError("triangles is empty")
    r = np.unique(np.asarray(rim, dtype=np.int64).ravel())
    if r.size == 0 or r.min() < 0 or r.max() >= len(p):
        raise ValueError(f"rim must hold at least one vertex index in [0, {len(p)})")
    if expression_scale is not None and not (np.isfinite(expression_scale) and expression_scale > 0):
        raise ValueError(f"expression_scale must be a positive number or None, got {expression_scale}")
    options = options or TransferOptions()
    similarity = similarity_from_points(p, q)
    transfer = Transfer(method, similarity, similarity.apply(p), q, f, r, options,
                        None if expression_scale is None else float(expression_scale))
    return transfer.prepare()


def transfer_deviations(method: str, source_neutral, target_neutral, triangles, rim, source_deviations,
                        options: TransferOptions | None = None, expression_scale: float | None = None) -> FloatArray:
    """One-shot :func:`prepare_transfer` + :meth:`Transfer.apply`: (s, n, 3) target deviations."""
    return prepare_transfer(method, source_neutral, target_neutral, triangles, rim, options,
                            expression_scale).apply(source_deviations)
