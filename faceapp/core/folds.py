"""Folds of a deformed template: find flipped triangles and remove them by a local fold-free projection.

A registration can leave a few triangles turned over where the target has no counterpart of
the template's shape (the tight roll of the lips into the mouth corners of a sculpted bust,
the outer eye corners of a stylised head). :func:`untangle` moves only the vertices around
those triangles: it minimises

    E(y) = stay * sum_v |y_v - x_v|^2 + plane * sum_v (n_v . (y_v - x_v))^2
           + smooth * |L (y - x)|^2 + barrier * sum_t max(0, 1 - s_t(y) / (eps a_t))^2

over the free vertices ``y`` (everything else stays at ``x``): ``s_t`` is the signed area of
triangle t measured along its *reference normal* (its rest normal turned by the global
rotation of the deformation, the same reference :func:`faceapp.core.metrics.flipped_triangle_mask`
counts against), ``a_t`` its rest area times the deformation's median area ratio, ``eps`` the
smallest area ratio accepted, ``n_v`` the target's normal under vertex v (optional: a strong
``plane`` weight lets the correction slide along the target's surface instead of leaving it)
and ``L`` the uniform graph Laplacian (the correction spreads smoothly). Lengths are divided by
the mean edge length, so nothing depends on units. The free region is the flipped triangles'
vertices and ``rings`` rings around them; when folds remain it grows and the solve repeats.
"""

from __future__ import annotations

import numpy as np

from faceapp.core.types import FloatArray, as_finite_points, as_triangles


def reference_normals(rest_vertices, vertices, triangles) -> tuple[FloatArray, FloatArray]:
    """((t, 3) unit reference normals, (t,) reference areas) of a deformed mesh's triangles.

    The reference normal is the rest normal turned by the rotation of the Umeyama similarity
    from rest to deformed; the reference area is the rest area times the median ratio of
    deformed to rest area (the deformation's overall scale squared, robust to a few folds).
    """
    from faceapp.core.geometry import triangle_normals
    from faceapp.core.rigid import similarity_from_points

    rest = as_finite_points(rest_vertices, "rest vertices")
    v = as_finite_points(vertices, "vertices")
    f = as_triangles(triangles, len(v), "triangles")
    rotation = similarity_from_points(rest, v).rotation
    rest_cross = triangle_normals(rest, f, unit=False)
    rest_area = 0.5 * np.linalg.norm(rest_cross, axis=1)
    normals = (rest_cross / np.where(rest_area > 0, 2 * rest_area, 1.0)[:, None]) @ rotation.T
    area = 0.5 * np.linalg.norm(triangle_normals(v, f, unit=False), axis=1)
    ratio = float(np.median(area / np.where(rest_area > 0, rest_area, np.inf)))
    return normals, rest_area * ratio


def signed_areas(vertices, triangles, normals) -> FloatArray:
    """(t,) float: area of each triangle measured along ``normals`` (t, 3) (negative: turned over)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return 0.5 * np.einsum("ij,ij->i", cross, normals)


def folded_triangles(rest_vertices, vertices, triangles, min_area_ratio: float = 0.0) -> np.ndarray:
    """(t,) bool: triangles whose signed area along the reference normal is at most
    ``min_area_ratio`` times their reference area (0: turned over or collapsed)."""
    normals, area = reference_normals(rest_vertices, vertices, triangles)
    return signed_areas(vertices, triangles, normals) <= min_area_ratio * area


def untangle(vertices, rest_vertices, triangles, *, normals=None, min_area_ratio: float = 0.1, rings: int = 2,
             rounds: int = 3, stay: float = 0.01, plane: float = 1.0, smooth: float = 1.0,
             barrier: float = 100.0, max_iterations: int = 50) -> tuple[FloatArray, dict]:
    """Remove the folds of a deformed mesh by moving the vertices around them (see the module docstring).

    vertices      : (n, 3) float  deformed mesh (e.g. a conformed template)
    rest_vertices : (n, 3) float  its undeformed shape (any placement)
    triangles     : (t, 3) int
    normals       : (n, 3) float  unit target normals under the vertices, or None (no plane term)
    min_area_ratio: triangles below this fraction of their reference area are pushed open
    rings         : edge rings around the folded triangles' vertices that may move (doubled per round)
    rounds        : solves at most (each with a larger region while folds remain)
    returns       : ((n, 3) float untangled vertices, {"before", "after": flipped counts,
                    "moved": vertices moved, "rounds": solves run})
    """
    x = as_finite_points(vertices, "vertices").copy()
    rest = as_finite_points(rest_vertices, "rest vertices")
    f = as_triangles(triangles, len(x), "triangles")
    if rest.shape != x.shape:
        raise ValueError(f"rest and deformed vertices differ in shape: {rest.shape} vs {x.shape}")
    if normals is not None:
        normals = as_finite_points(normals, "normals")
        if normals.shape != x.shape:
            raise ValueError("normals must have one row per vertex")
    ref_normals, ref_area = reference_normals(rest, x, f)
    target_area = max(min_area_ratio, 1e-6) * ref_area
    areas = signed_areas(x, f, ref_normals)
    flipped = areas <= 0
    info = {"before": int(flipped.sum()), "after": int(flipped.sum()), "moved": 0, "rounds": 0}
    if not flipped.any():
        return x, info
    # work on the part of the mesh the growing free region can reach (plus a ring for the
    # Laplacian rows): a 50k-vertex scan with one fold costs what a small patch costs
    rounds = max(int(rounds), 1)
    # each round frees the folds' vertices (which may lie one ring beyond the last free region)
    # plus its rings; two more rings hold the Laplacian rows and the triangles touching them
    reach = sum(max(int(rings), 1) * 2 ** k + 1 for k in range(rounds)) + 2
    crop = _rings_around(f, len(x), np.unique(f[(areas <= target_area) | flipped]), reach)
    inside = crop[f].all(axis=1)
    remap = np.full(len(x), -1, np.int64)
    remap[crop] = np.arange(np.count_nonzero(crop))
    sub_x, rounds_run = _untangle_patch(x[crop], remap[f[inside]], ref_normals[inside], target_area[inside],
                                        None if normals is None else normals[crop], rings, rounds, stay, plane,
                                        smooth, barrier, max_iterations)
    original = x.copy()
    x[crop] = sub_x
    info["rounds"] = rounds_run
    info["after"] = int((signed_areas(x, f, ref_normals) <= 0).sum())
    scale = float(np.linalg.norm(np.ptp(x, axis=0))) or 1.0
    info["moved"] = int(np.count_nonzero(np.linalg.norm(x - original, axis=1) > 1e-12 * scale))
    return x, info


def _rings_around(triangles, n_vertices: int, seeds, rings: int) -> np.ndarray:
    """(n,) bool: the vertices within ``rings`` edge rings of ``seeds`` (vertex indices)."""
    import scipy.sparse as sp

    a = np.concatenate([triangles[:, 0], triangles[:, 1], triangles[:, 2]])
    b = np.concatenate([triangles[:, 1], triangles[:, 2], triangles[:, 0]])
    adjacency = sp.coo_matrix((np.ones(2 * len(a)), (np.r_[a, b], np.r_[b, a])),
                              shape=(n_vertices, n_vertices)).tocsr()
    region = np.zeros(n_vertices, bool)
    region[seeds] = True
    for _ in range(rings):
        grown = region | (adjacency @ region.astype(np.float64) > 0)
        if grown.sum() == region.sum():
            break
        region = grown
    return region


def _untangle_patch(x, f, ref_normals, target_area, normals, rings, rounds, stay, plane, smooth, barrier,
                    max_iterations) -> tuple[FloatArray, int]:
    """:func:`untangle` on a patch (its vertices ``x`` (m, 3), triangles ``f`` and their reference
    normals and target areas); (the patch's new vertices, solves run)."""
    from faceapp.core.nonrigid import edge_operator, uniform_laplacian

    x = x.copy()
    g, pairs = edge_operator(f, len(x))
    h = float(np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1).mean())
    adjacency = (abs(g.T) @ abs(g)).tocsr()
    laplacian = uniform_laplacian(f, len(x))
    original = x.copy()
    flipped = signed_areas(x, f, ref_normals) <= 0
    free_rings = max(int(rings), 0)
    rounds_run = 0
    for round_index in range(rounds):
        low = signed_areas(x, f, ref_normals) <= target_area
        region = np.zeros(len(x))
        region[np.unique(f[low | flipped])] = 1.0
        for _ in range(free_rings):
            region = adjacency @ region
        free = np.flatnonzero(region > 0)
        if len(free) == 0:
            break
        touching = np.flatnonzero(np.isin(f, free).any(axis=1))
        rows = np.flatnonzero((abs(laplacian) @ (region > 0).astype(np.float64)) > 0)
        lap = laplacian[rows][:, free].tocsr()
        problem = _FoldProblem(x, free, original[free], None if normals is None else normals[free], lap, f[touching],
                               ref_normals[touching], target_area[touching], h, stay, plane, smooth, barrier)
        x[free] = problem.solve(x[free], max_iterations)
        rounds_run = round_index + 1
        flipped = signed_areas(x, f, ref_normals) <= 0
        if not flipped.any():
            break
        free_rings = max(2 * free_rings, 1)
    return x, rounds_run


class _FoldProblem:
    """The nonlinear least-squares problem of :func:`untangle` on one free region (Gauss-Newton).

    Residuals (lengths in mean edge lengths ``h``): ``sqrt(stay) d``, ``sqrt(plane) n . d``,
    ``sqrt(smooth) L d`` with ``d = (y - anchor) / h``, and ``sqrt(barrier) max(0, 1 - s_t / a_t)``.
    """

    def __init__(self, x, free, anchor, normals, lap, tri, tri_normals, tri_target, h, stay, plane, smooth,
                 barrier):
        import scipy.sparse as sp

        self.base = x.copy()
        self.free = free
        self.anchor = anchor
        self.h = h
        self.tri = tri
        self.tri_normals = tri_normals
        self.tri_target = tri_target
        self.barrier = barrier
        m = len(free)
        self.m = m
        self.position = np.full(len(x), -1, np.int64)
        self.position[free] = np.arange(m)
        # the linear residuals' Jacobian (unknowns: y flattened, x y z per vertex), built once
        blocks = [np.sqrt(stay) / h * sp.identity(3 * m, format="csr")]
        if normals is not None:
            rows = np.repeat(np.arange(m), 3)
            blocks.append(sp.csr_matrix((np.sqrt(plane) / h * normals.ravel(), (rows, np.arange(3 * m))),
                                        shape=(m, 3 * m)))
        blocks.append(np.sqrt(smooth) / h * sp.kron(lap, sp.identity(3), format="csr"))
        self.linear = sp.vstack(blocks).tocsr()
        self.linear_gram = (self.linear.T @ self.linear).tocsr()
        self.anchor_flat = anchor.ravel()

    def _areas(self, y):
        full = self.base.copy()
        full[self.free] = y
        corners = full[self.tri]
        e1 = corners[:, 1] - corners[:, 0]
        e2 = corners[:, 2] - corners[:, 0]
        s = 0.5 * np.einsum("ij,ij->i", np.cross(e1, e2), self.tri_normals)
        return s, e1, e2

    def energy(self, y) -> float:
        r = self.linear @ (y.ravel() - self.anchor_flat)
        s, _, _ = self._areas(y)
        short = np.maximum(0.0, 1.0 - s / self.tri_target)
        return float(r @ r + self.barrier * short @ short)

    def solve(self, y, iterations: int):
        import scipy.sparse as sp
        from scipy.sparse.linalg import spsolve

        y = y.copy()
        current = self.energy(y)
        for _ in range(iterations):
            s, e1, e2 = self._areas(y)
            short = np.maximum(0.0, 1.0 - s / self.tri_target)
            active = np.flatnonzero(short > 0)
            lin_r = self.linear @ (y.ravel() - self.anchor_flat)
            gradient = self.linear.T @ lin_r
            gram = self.linear_gram
            if len(active):
                scale = -np.sqrt(self.barrier) / self.tri_target[active]          # d short / d s
                n = self.tri_normals[active]
                gb = 0.5 * np.cross(e2[active], n)
                gc = 0.5 * np.cross(n, e1[active])
                ga = -(gb + gc)
                rows, cols, vals = [], [], []
                for k, gk in enumerate((ga, gb, gc)):
                    where = self.position[self.tri[active, k]]
                    ok = where >= 0
                    for c in range(3):
                        rows.append(np.flatnonzero(ok))
                        cols.append(3 * where[ok] + c)
                        vals.append(scale[ok] * gk[ok, c])
                jac = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                    shape=(len(active), 3 * self.m))
                bar_r = np.sqrt(self.barrier) * short[active]
                gradient = gradient + jac.T @ bar_r
                gram = gram + jac.T @ jac
            step = -spsolve((gram + 1e-9 * sp.identity(3 * self.m)).tocsc(), gradient).reshape(-1, 3)
            t = 1.0
            while t > 1e-4:
                trial = y + t * step
                value = self.energy(trial)
                if value < current:
                    break
                t *= 0.5
            else:
                break
            decrease = current - value
            y, current = trial, value
            if decrease <= 1e-10 * max(current, 1e-300) and not len(active):
                break
        return y
