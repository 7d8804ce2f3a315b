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

:func:`unfold_deviations` applies the same energy to expression shapes (deviations from a
neutral, no plane term): every shape's folds beyond a reference's (:func:`area_ratio_lookup`
of the source shapes, or :func:`landed_area_ratio_lookup` for a mesh mapped from a template)
are opened together, many shapes in one sparse solve per Gauss-Newton step
(docs/adr/0010-unfolding-shapes.md).
"""

from __future__ import annotations

import numpy as np

from faceapp.core.types import FloatArray, IntArray, as_finite_points, as_triangles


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
    crop = _rings_around(f, len(x), np.unique(f[(areas <= target_area) | flipped]), _reach(rings, rounds))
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
    region = np.zeros(n_vertices, bool)
    region[seeds] = True
    return _grow_mask(_vertex_adjacency(triangles, n_vertices), region, rings)


def _vertex_adjacency(triangles, n_vertices: int):
    """(n, n) csr: nonzero where two vertices share an edge (duplicates summed)."""
    import scipy.sparse as sp

    a = np.concatenate([triangles[:, 0], triangles[:, 1], triangles[:, 2]])
    b = np.concatenate([triangles[:, 1], triangles[:, 2], triangles[:, 0]])
    return sp.coo_matrix((np.ones(2 * len(a)), (np.r_[a, b], np.r_[b, a])), shape=(n_vertices, n_vertices)).tocsr()


def _grow(adjacency, region, rings: int):
    """(m, p) float: ``region`` (m, p) (one column per pose, nonzero inside) grown by ``rings`` rings."""
    for _ in range(max(int(rings), 0)):
        region = adjacency @ region
    return region


def _untangle_patch(x, f, ref_normals, target_area, normals, rings, rounds, stay, plane, smooth, barrier,
                    max_iterations) -> tuple[FloatArray, int]:
    """:func:`untangle` on a patch (its vertices ``x`` (m, 3), triangles ``f`` and their reference
    normals and target areas); (the patch's new vertices, solves run)."""
    out, rounds_run, _ = _untangle_batch(x[None], f, ref_normals, target_area[None], normals, rings, rounds, stay,
                                         plane, smooth, barrier, max_iterations)
    return out[0], int(rounds_run[0])


def _untangle_batch(x, f, ref_normals, target_area, normals, rings, rounds, stay, plane, smooth, barrier,
                    max_iterations, settle=None, pinned=None, seeds=None, max_move=None,
                    adjacency=None) -> tuple[FloatArray, IntArray, IntArray]:
    """Untangle ``k`` poses of one mesh at once, each in its own free region (one sparse solve per step).

    x           : (k, m, 3) float  the poses
    f           : (t, 3) int       their triangles
    ref_normals : (t, 3) float     unit reference normals
    target_area : (k, t) float     smallest signed area accepted per pose and triangle (-inf: any,
                                   e.g. a fold the pose is meant to have)
    normals     : (m, 3) float or None  plane-term normals (one set for every pose)
    settle      : None: a pose stops when no triangle is below its target area and its energy no
                  longer falls; a fraction: as soon as none is turned over and its energy falls by
                  less than this fraction in a step (the soft barrier leaves triangles a little
                  below target, so the first rule often runs to ``max_iterations``)
    pinned      : (m,) bool vertices that never move, or None
    seeds       : (k, t) bool the triangles to open per pose (default: those turned over or below
                  their target area, measured here)
    max_move    : (k,) float, optional: a pose that has moved a vertex farther gets no more rounds
    adjacency   : (m, m) sparse :func:`_vertex_adjacency` of ``f``, when the caller has it
    returns     : ((k, m, 3) untangled poses, (k,) solves run per pose, (k,) checked triangles
                  still turned over per pose)
    """
    from faceapp.core.nonrigid import edge_operator, uniform_laplacian

    x = np.array(x, dtype=np.float64)
    k, m = x.shape[:2]
    g, pairs = edge_operator(f, m)
    h = float(np.linalg.norm(x[0, pairs[:, 0]] - x[0, pairs[:, 1]], axis=1).mean())   # the first pose's
    adjacency = _vertex_adjacency(f, m) if adjacency is None else adjacency
    laplacian = uniform_laplacian(f, m).tocoo()
    original = x.copy()
    # the areas of every pose are measured once; after that only the triangles a solve could
    # move (those with a free corner, which the problem measures) can change
    if seeds is None:
        areas = _signed_areas_batch(x, f, ref_normals)
        flipped = (areas <= 0) & np.isfinite(target_area)
        seeds = (areas <= target_area) | flipped
        seeds[~flipped.any(axis=1)] = False
        del areas
    poses = np.flatnonzero(np.asarray(seeds).any(axis=1))
    seeds = np.asarray(seeds, dtype=bool)[poses]                        # (p, t) triangles to open
    free_rings = max(int(rings), 0)
    rounds_run = np.zeros(k, np.int64)
    left = np.zeros(k, np.int64)
    for _ in range(rounds):
        if len(poses) == 0:
            break
        region = np.zeros((m, len(poses)))
        seed_pose, seed_triangle = np.nonzero(seeds)
        region[f[seed_triangle].ravel(), np.repeat(seed_pose, 3)] = 1.0
        free_mask = _grow(adjacency, region, free_rings).T > 0             # (p, m)
        if pinned is not None:
            free_mask &= ~pinned
        problem = _FoldProblem.for_regions(x[poses], free_mask, original[poses], normals, laplacian, f,
                                           ref_normals, target_area[poses], h, stay, plane, smooth, barrier,
                                           settle)
        x[poses] = problem.solve(x[poses], max_iterations)
        rounds_run[poses] += 1
        area, tri_pose, tri_index = problem.final_areas, problem.pose_of_tri, problem.tri_index
        left[poses] = np.bincount(tri_pose[area <= 0], minlength=len(poses))
        still = left[poses] > 0
        if max_move is not None:
            still &= np.linalg.norm(x[poses] - original[poses], axis=2).max(axis=1) <= max_move[poses]
        low = area <= problem.tri_target
        seeds = np.zeros((len(poses), len(f)), bool)
        seeds[tri_pose[low], tri_index[low]] = True
        poses, seeds = poses[still], seeds[still]
        free_rings = max(2 * free_rings, 1)
    return x, rounds_run, left


def _signed_areas_batch(x, f, normals) -> FloatArray:
    """(k, t) float: :func:`signed_areas` of each of the poses ``x`` (k, m, 3)."""
    cross = np.cross(x[:, f[:, 1]] - x[:, f[:, 0]], x[:, f[:, 2]] - x[:, f[:, 0]])
    return 0.5 * np.einsum("ktj,tj->kt", cross, normals)


class _FoldProblem:
    """The nonlinear least-squares problem of :func:`untangle` on the free regions of ``p`` poses
    (Gauss-Newton; one sparse solve per step for all poses, a line search per pose).

    Residuals (lengths in mean edge lengths ``h``): ``sqrt(stay) d``, ``sqrt(plane) n . d``,
    ``sqrt(smooth) L d`` with ``d = (y - anchor) / h``, and ``sqrt(barrier) max(0, 1 - s_t / a_t)``.
    The poses share no unknown, so each one's energy is its own and each gets its own step length.
    """

    def __init__(self, base, free, pose_of_free, anchor, normals, lap, pose_of_lap_row, tri, pose_of_tri,
                 tri_normals, tri_target, h, stay, plane, smooth, barrier, n_poses, settle=None):
        import scipy.sparse as sp

        # only the vertices the free ones and the checked triangles touch are kept (compact rows)
        used, compact = np.unique(np.concatenate([free, tri.ravel()]), return_inverse=True)
        self.base = base[used]
        self.free = compact[:len(free)]
        self.tri = compact[len(free):].reshape(-1, 3)
        self.pose_of_free = pose_of_free
        self.anchor_flat = anchor.ravel()
        self.pose_of_tri = pose_of_tri
        self.tri_normals = tri_normals
        self.tri_target = tri_target
        self.barrier = barrier
        self.n_poses = n_poses
        self.settle = settle
        self.rows = used                      # rows of ``base`` the compact rows are
        m = len(free)
        self.m = m
        self.position = np.full(len(self.base), -1, np.int64)
        self.position[self.free] = np.arange(m)
        # the linear residuals' Jacobian (unknowns: y flattened, x y z per vertex), built once
        blocks = [np.sqrt(stay) / h * sp.identity(3 * m, format="csr")]
        owners = [np.repeat(pose_of_free, 3)]
        if normals is not None:
            rows = np.repeat(np.arange(m), 3)
            blocks.append(sp.csr_matrix((np.sqrt(plane) / h * normals.ravel(), (rows, np.arange(3 * m))),
                                        shape=(m, 3 * m)))
            owners.append(pose_of_free)
        blocks.append(np.sqrt(smooth) / h * sp.kron(lap, sp.identity(3), format="csr"))
        owners.append(np.repeat(pose_of_lap_row, 3))
        self.linear = sp.vstack(blocks).tocsr()
        self.pose_of_linear_row = np.concatenate(owners)
        self.linear_gram = (self.linear.T @ self.linear).tocsr()

    @classmethod
    def for_regions(cls, x, free_mask, anchor, normals, laplacian, f, ref_normals, target_area, h, stay, plane,
                    smooth, barrier, settle=None) -> "_FoldProblem":
        """The problem of poses ``x`` (p, m, 3) with free vertices ``free_mask`` (p, m) bool, their
        anchors (p, m, 3), the mesh's (m, m) COO uniform Laplacian and triangles ``f`` (t, 3)."""
        import scipy.sparse as sp

        p, m = free_mask.shape
        pose_of_free, vertex_of_free = np.nonzero(free_mask)
        unknown = np.full((p, m), -1, np.int64)
        unknown[pose_of_free, vertex_of_free] = np.arange(len(vertex_of_free))
        # the Laplacian rows that touch a free vertex, restricted to the free columns, pose by pose
        entry_pose, entry = np.nonzero(free_mask[:, laplacian.col])
        row_key = entry_pose * m + laplacian.row[entry]
        row_keys, row_of_entry = np.unique(row_key, return_inverse=True)
        lap = sp.csr_matrix((laplacian.data[entry], (row_of_entry, unknown[entry_pose, laplacian.col[entry]])),
                            shape=(len(row_keys), len(vertex_of_free)))
        # the triangles with a free corner whose area is checked
        tri_pose, tri_index = np.nonzero(free_mask[:, f].any(axis=2) & np.isfinite(target_area))
        problem = cls(x.reshape(-1, 3), pose_of_free * m + vertex_of_free, pose_of_free,
                   anchor[pose_of_free, vertex_of_free],
                   None if normals is None else normals[vertex_of_free], lap, row_keys // m,
                   tri_pose[:, None] * m + f[tri_index], tri_pose, ref_normals[tri_index],
                   target_area[tri_pose, tri_index], h, stay, plane, smooth, barrier, p, settle)
        problem.tri_index = tri_index                 # (q,) the checked triangles, indices into ``f``
        return problem

    def _areas(self, y):
        full = self.base.copy()
        full[self.free] = y
        e1 = full[self.tri[:, 1]] - full[self.tri[:, 0]]
        e2 = full[self.tri[:, 2]] - full[self.tri[:, 0]]
        n = self.tri_normals
        s = 0.5 * ((e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]) * n[:, 0]
                   + (e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]) * n[:, 1]
                   + (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) * n[:, 2])
        return s, e1, e2

    def energies(self, y) -> FloatArray:
        """(p,) float: each pose's energy at free positions ``y`` (j, 3)."""
        r = self.linear @ (y.ravel() - self.anchor_flat)
        s, _, _ = self._areas(y)
        short = np.maximum(0.0, 1.0 - s / self.tri_target)
        return (np.bincount(self.pose_of_linear_row, r * r, self.n_poses)
                + self.barrier * np.bincount(self.pose_of_tri, short * short, self.n_poses))

    def solve(self, base, iterations: int) -> FloatArray:
        """(p, m, 3) float: the poses ``base`` (p, m, 3) with their free vertices moved to the energy's minimum."""
        import scipy.sparse as sp

        from faceapp.core.sparse_factor import RefactorableFactor

        y = self.base[self.free].copy()
        current = self.energies(y)
        running = np.ones(self.n_poses, bool)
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
            # the step of the poses still running (the others' rows are left out of the solve)
            unknowns = np.flatnonzero(np.repeat(running[self.pose_of_free], 3))
            sub = gram[unknowns][:, unknowns] + 1e-9 * sp.identity(len(unknowns))
            step = np.zeros(3 * self.m)
            step[unknowns] = -RefactorableFactor(sub).solve(gradient[unknowns])
            step = step.reshape(-1, 3)
            # a backtracking line search per pose (their energies are independent)
            length = np.where(running, 1.0, 0.0)
            value = current.copy()
            searching = running.copy()
            while searching.any():
                value = self.energies(y + length[self.pose_of_free, None] * step)
                searching &= ~(value < current)
                length[searching] *= 0.5
                stuck = searching & (length < 1e-4)
                length[stuck], searching[stuck] = 0.0, False
            value = np.where(length > 0, value, current)
            decrease = current - value
            y = y + length[self.pose_of_free, None] * step
            if self.settle is None:
                left = np.bincount(self.pose_of_tri[active], minlength=self.n_poses) > 0
                settled = decrease <= 1e-10 * np.maximum(value, 1e-300)
            else:
                left = np.bincount(self.pose_of_tri[self._areas(y)[0] <= 0], minlength=self.n_poses) > 0
                settled = decrease <= self.settle * np.maximum(value, 1e-300)
            running &= (length > 0) & ~(settled & ~left)
            current = value
            if not running.any():
                break
        self.final_areas = self._areas(y)[0]          # (q,) signed areas of the checked triangles
        out = np.array(base, dtype=np.float64).reshape(-1, 3)
        out[self.rows[self.free]] = y
        return out.reshape(np.shape(base))


def area_ratios(neutral, deviations, triangles, shapes=None) -> FloatArray:
    """(s, t) float32: each triangle's signed area in each shape, measured along its neutral normal,
    over its neutral area (1: unchanged, 0: collapsed, negative: turned over; 1 for a degenerate one).

    neutral    : (n, 3) float
    deviations : (s, n, 3) float, the shapes' displacements from ``neutral``
    triangles  : (t, 3) int (any subset of the mesh's triangles)
    shapes     : (t,) int, optional: then triangle ``i`` is measured in shape ``shapes[i]`` only
                 and the result is (t,)
    """
    v = as_finite_points(neutral, "neutral")
    f = as_triangles(triangles, len(v), "triangles")
    d = np.asarray(deviations)
    if d.ndim != 3 or d.shape[1:] != v.shape:
        raise ValueError(f"deviations must have shape (s, {len(v)}, 3), got {d.shape}")
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    rest = np.cross(e1, e2)
    rest_squared = np.einsum("tj,tj->t", rest, rest)
    scaled = (rest / np.where(rest_squared > 0, rest_squared, np.inf)[:, None]).astype(np.float32)
    e1, e2 = e1.astype(np.float32), e2.astype(np.float32)
    if shapes is not None:
        shapes = np.asarray(shapes, dtype=np.int64).reshape(len(f))
        dd = d[shapes[:, None], f].astype(np.float32)                 # (t, 3 corners, 3)
        out = _ratio_rows(e1, e2, scaled, dd[:, 1] - dd[:, 0], dd[:, 2] - dd[:, 0])
        return np.where(rest_squared > 0, out, 1.0).astype(np.float32)
    out = np.ones((len(d), len(f)), np.float32)
    for k, shape in enumerate(d):                                   # one shape at a time: (t, 3) temporaries
        dd = shape.astype(np.float32, copy=False)
        out[k] = _ratio_rows(e1, e2, scaled, dd[f[:, 1]] - dd[f[:, 0]], dd[f[:, 2]] - dd[f[:, 0]])
    out[:, rest_squared == 0] = 1.0
    return out


def _ratio_rows(e1, e2, scaled, de1, de2) -> FloatArray:
    """(t,) ``((e1 + de1) x (e2 + de2)) . scaled`` for (t, 3) rows (the cross product by components)."""
    a, b = e1 + de1, e2 + de2
    return ((a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]) * scaled[:, 0]
            + (a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]) * scaled[:, 1]
            + (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) * scaled[:, 2])


def area_ratio_lookup(neutral, deviations, triangles, near_folds: int = 0):
    """``lookup(shapes (q,) int, triangles (q,) int) -> (q,) float32``: the :func:`area_ratios` of a
    mesh's shapes (the ``reference`` of :func:`unfold_deviations`: e.g. the source shapes the
    deviations were transferred from), computed once.

    neutral    : (n, 3) float; deviations : (s, n, 3) float; triangles : (t, 3) int
    near_folds : triangles within this many rings (sharing a corner) of a triangle a shape turns
                 over count as turned over too (ratio 0): next to a fold of the shape's own,
                 whether a fold is the shape's or another's cannot be told
    """
    ratios = area_ratios(neutral, deviations, triangles)
    f = np.asarray(triangles, dtype=np.int64)
    folded = ratios <= 0
    if near_folds > 0 and folded.any():
        import scipy.sparse as sp

        corner = sp.csr_matrix((np.ones(f.size), (np.repeat(np.arange(len(f)), 3), f.ravel())),
                               shape=(len(f), int(f.max()) + 1))
        touching = (corner @ corner.T).tocsr()                         # triangles sharing a corner
        shapes = np.flatnonzero(folded.any(axis=1))
        grown = folded[shapes].T.astype(np.float32)                  # (t, shapes with folds)
        for _ in range(int(near_folds)):
            grown = touching @ grown
        near = (grown.T > 0) & ~folded[shapes]
        ratios[shapes] = np.where(near, 0.0, ratios[shapes])

    def lookup(shapes, triangle_index):
        return ratios[np.asarray(shapes, dtype=np.int64), np.asarray(triangle_index, dtype=np.int64)]

    lookup.n_shapes = len(ratios)
    return lookup


def landed_area_ratio_lookup(template_lookup, landing, triangles):
    """The reference of a mesh mapped from a template (:class:`faceapp.core.mapping.MovementMap`):
    each of its triangles gets the smallest template area ratio among the template triangles its
    corners landed on (1 where none landed), so a triangle may turn over where the template shape
    turns one over under it.

    template_lookup : an :func:`area_ratio_lookup` of the template shapes
    landing         : (N,) int template triangle each mesh vertex landed on (-1: none)
    triangles       : (T, 3) int the mesh's triangles
    """
    landing = np.asarray(landing, dtype=np.int64)
    f = np.asarray(triangles, dtype=np.int64)

    def lookup(shapes, triangle_index):
        under = landing[f[np.asarray(triangle_index, dtype=np.int64)]]            # (q, 3)
        ratios = np.ones(under.shape, np.float32)
        landed = under >= 0
        pair = np.broadcast_to(np.asarray(shapes, dtype=np.int64)[:, None], under.shape)
        if landed.any():
            ratios[landed] = template_lookup(pair[landed], under[landed])
        return ratios.min(axis=1)

    lookup.n_shapes = getattr(template_lookup, "n_shapes", None)
    return lookup


#: :func:`unfold_deviations` unfolds this many (shape x vertex) rows at a time at most
UNFOLD_ROWS = 2_000_000


def unfold_deviations(neutral, deviations, triangles, reference=None, *, moving=None, still=None,
                      overwrite: bool = False, min_area_ratio: float = 0.1, max_change: float = 0.5,
                      rings: int = 2, rounds: int = 1, stay: float = 0.01, smooth: float = 1.0,
                      barrier: float = 100.0, max_iterations: int = 12,
                      settle: float = 1e-3) -> tuple[FloatArray, dict]:
    """Remove the triangles that shapes turn over on a mesh, by the smallest smooth local change.

    For every shape that turns a triangle over (its signed area along the neutral normal drops to
    0 or below), the vertices around the folds move (:func:`untangle`'s energy, no plane term):
    the deviation changes only there, smoothly, as little as it takes to give every checked
    triangle at least ``min_area_ratio`` of its neutral area. ``reference`` gives the area ratios
    the shapes may follow (the source shapes they were transferred from): a triangle whose
    reference ratio is 0 or below may turn over (the source's own fold, e.g. lips pressed into
    each other), one with a small ratio ``r`` has ``min(min_area_ratio, r / 2)`` as its floor.
    The unfolding corrects a shape, it does not make a new one: where it would move a vertex by
    more than ``max_change`` times the shape's own largest displacement, that connected region
    of the change is put back as it was (its folds count as remaining). Slivers
    (:data:`faceapp.core.quality.SLIVER_AREA`) are left be. The shapes are solved together, in
    batches of about :data:`UNFOLD_ROWS` rows (one sparse solve per Gauss-Newton step and batch).

    neutral    : (n, 3) float  the mesh the deviations move (e.g. a conformed template, a scan)
    deviations : (s, n, 3) float (float32 stays float32)
    triangles  : (t, 3) int
    reference  : an :func:`area_ratio_lookup` (or :func:`landed_area_ratio_lookup`) of ``s``
                 shapes, or None (no fold is allowed)
    moving     : (n,) bool the vertices any deviation moves, optional (a triangle with none
                 cannot turn and is not looked at: a scan's head and shoulders)
    still      : (n,) bool vertices that must not move, optional (parts meant to stay still)
    overwrite  : write into ``deviations`` (an array) instead of a copy: a 3M-vertex scan's 123
                 shapes are 4.7 GB in float32
    returns    : ((s, n, 3) deviations, {"before": (s,) int, "after": (s,) int triangles turned
                 over that the reference does not turn, "moved": (s,) int vertices moved,
                 "kept": (s,) bool shapes with a region put back for ``max_change``})
    """
    v = as_finite_points(neutral, "neutral")
    f = as_triangles(triangles, len(v), "triangles")
    d = np.asarray(deviations)
    if d.ndim != 3 or d.shape[1:] != v.shape:
        raise ValueError(f"deviations must have shape (s, {len(v)}, 3), got {d.shape}")
    if reference is not None and getattr(reference, "n_shapes", len(d)) not in (None, len(d)):
        raise ValueError(f"the reference has {reference.n_shapes} shapes, the deviations {len(d)}")

    def reference_ratios(shape_index, triangle_index):
        if reference is None:
            return np.ones(len(shape_index), np.float32)
        return np.asarray(reference(shape_index, triangle_index), dtype=np.float32)

    from faceapp.core.quality import SLIVER_AREA

    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    looked = area >= SLIVER_AREA * (np.median(area) if len(area) else 0.0)
    if moving is not None:
        looked &= np.asarray(moving, dtype=bool).reshape(len(v))[f].any(axis=1)
    looked = np.flatnonzero(looked)
    turned_shape, turned_triangle = _turned(v, d, f, looked)
    beyond = reference_ratios(turned_shape, turned_triangle) > 0          # not the reference's own fold
    turned_shape, turned_triangle = turned_shape[beyond], turned_triangle[beyond]
    before = np.bincount(turned_shape, minlength=len(d)).astype(np.int64)
    out = d if overwrite else d.copy()
    info = {"before": before, "after": before.copy(), "moved": np.zeros(len(d), np.int64),
            "kept": np.zeros(len(d), bool)}
    shapes = np.flatnonzero(before)
    if len(shapes) == 0:
        return out, info
    checked = np.zeros(len(f), bool)
    checked[looked] = True
    adjacency = _vertex_adjacency(f, len(v))
    scale = float(np.linalg.norm(np.ptp(v, axis=0))) or 1.0
    for group, crop in _batches(adjacency, f, shapes, turned_shape, turned_triangle, _reach(rings, rounds)):
        # the part of the mesh this batch's free regions can reach (as :func:`untangle` does)
        inside = np.flatnonzero(crop[f].all(axis=1))
        remap = np.full(len(v), -1, np.int64)
        crop_index = np.flatnonzero(crop)
        remap[crop_index] = np.arange(len(crop_index))
        sub_v, sub_f = v[crop_index], remap[f[inside]]
        pinned = None if still is None else np.asarray(still, dtype=bool).reshape(len(v))[crop_index]
        rest = np.cross(sub_v[sub_f[:, 1]] - sub_v[sub_f[:, 0]], sub_v[sub_f[:, 2]] - sub_v[sub_f[:, 0]])
        rest_area = 0.5 * np.linalg.norm(rest, axis=1)
        normals = rest / np.where(rest_area > 0, 2 * rest_area, 1.0)[:, None]
        position = np.full(len(f), -1, np.int64)
        position[inside] = np.arange(len(inside))
        row_of_shape = np.full(len(d), -1, np.int64)
        row_of_shape[group] = np.arange(len(group))
        mine = row_of_shape[turned_shape] >= 0
        seeds = np.zeros((len(group), len(inside)), bool)
        seeds[row_of_shape[turned_shape[mine]], position[turned_triangle[mine]]] = True
        # each shape's triangles its free region can reach: only there is the reference asked for
        reach = np.zeros((len(sub_v), len(group)))
        seed_row, seed_triangle = np.nonzero(seeds)
        reach[sub_f[seed_triangle].ravel(), np.repeat(seed_row, 3)] = 1.0
        sub_adjacency = _vertex_adjacency(sub_f, len(sub_v))
        within = (_grow(sub_adjacency, reach, _reach(rings, rounds)) > 0)[sub_f].any(axis=1).T     # (g, t)
        pair_row, pair_triangle = np.nonzero(within)
        allowed = np.ones(within.shape, np.float32)
        allowed[pair_row, pair_triangle] = reference_ratios(group[pair_row], inside[pair_triangle])
        floor = np.minimum(max(min_area_ratio, 1e-6), 0.5 * allowed)
        watched = (allowed > 0) & checked[inside] & within
        target_area = np.where(watched, floor * rest_area, -np.inf)
        poses = sub_v + d[group[:, None], crop_index[None, :]].astype(np.float64)
        largest = np.array([np.sqrt(np.einsum("ij,ij->i", d[k], d[k]).max()) for k in group], dtype=np.float64)
        fixed, _, after = _untangle_batch(poses, sub_f, normals, target_area, None, rings, rounds, stay, 0.0,
                                          smooth, barrier, max_iterations, settle, pinned, seeds,
                                          max_move=max_change * largest, adjacency=sub_adjacency)
        kept = _revert_far_regions(fixed, poses, sub_adjacency, max_change * largest, 1e-9 * scale)
        if kept.any():                                     # the folds of the regions put back are left
            ratios = area_ratios(sub_v, fixed[kept] - sub_v, sub_f)
            after[kept] = ((ratios <= 0) & watched[kept]).sum(axis=1)
        for row, shape in enumerate(group):
            out[shape, crop_index] = (fixed[row] - sub_v).astype(out.dtype)
        info["after"][group] = after
        info["moved"][group] = np.count_nonzero(np.linalg.norm(fixed - poses, axis=2) > 1e-9 * scale, axis=1)
        info["kept"][group] = kept
    return out, info


def _revert_far_regions(fixed, poses, adjacency, limit, tiny) -> np.ndarray:
    """Put back, in ``fixed`` (g, m, 3), every connected region of moved vertices in which a vertex
    moved farther than ``limit`` (g,) from ``poses`` (g, m, 3): the unfolding corrects a shape,
    it does not make a new one. Returns (g,) bool: the poses with a region put back."""
    from scipy.sparse.csgraph import connected_components

    change = np.linalg.norm(fixed - poses, axis=2)
    kept = (change > limit[:, None]).any(axis=1)
    for row in np.flatnonzero(kept):
        moved = np.flatnonzero(change[row] > tiny)
        _, label = connected_components(adjacency[moved][:, moved], directed=False)
        far = np.unique(label[change[row, moved] > limit[row]])
        back = moved[np.isin(label, far)]
        fixed[row, back] = poses[row, back]
    return kept


def _batches(adjacency, f, shapes, turned_shape, turned_triangle, reach: int):
    """Yield (shapes (g,) int, crop (n,) bool): batches of the shapes to unfold, each with the
    vertices within ``reach`` rings of its folds, split in halves until a batch's shapes times
    its crop's vertices are at most :data:`UNFOLD_ROWS` (or it is one shape)."""
    pending = [np.asarray(shapes, dtype=np.int64)]
    while pending:
        group = pending.pop(0)
        seeds = np.zeros(adjacency.shape[0], bool)
        seeds[f[turned_triangle[np.isin(turned_shape, group)]].ravel()] = True
        crop = _grow_mask(adjacency, seeds, reach)
        if len(group) > 1 and len(group) * np.count_nonzero(crop) > UNFOLD_ROWS:
            half = len(group) // 2
            pending[:0] = [group[:half], group[half:]]
            continue
        yield group, crop


def _grow_mask(adjacency, region, rings: int) -> np.ndarray:
    """(n,) bool: ``region`` (n,) bool grown by ``rings`` rings of ``adjacency``."""
    region = np.asarray(region, dtype=bool).copy()
    for _ in range(max(int(rings), 0)):
        grown = region | (adjacency @ region.astype(np.float64) > 0)
        if grown.sum() == region.sum():
            break
        region = grown
    return region


def _turned(v, d, f, looked) -> tuple[IntArray, IntArray]:
    """(shape, triangle) index pairs of the ``looked`` triangles (indices into ``f``) that the
    deviations ``d`` (s, n, 3) turn over, worked out a few shapes at a time."""
    step = max(1, UNFOLD_ROWS // max(len(looked), 1))
    shape_parts, triangle_parts = [], []
    for start in range(0, len(d), step):
        shape, at = np.nonzero(area_ratios(v, d[start:start + step], f[looked]) <= 0)
        shape_parts.append(shape + start)
        triangle_parts.append(looked[at])
    return np.concatenate(shape_parts), np.concatenate(triangle_parts)


def _reach(rings: int, rounds: int) -> int:
    """Edge rings around a fold that :func:`_untangle_batch` may touch: each round frees the folds'
    vertices (which may lie one ring beyond the last free region) plus its rings, doubled per
    round; two more rings hold the Laplacian rows and the triangles touching them."""
    return sum(max(int(rings), 1) * 2 ** k + 1 for k in range(max(int(rounds), 1))) + 2
