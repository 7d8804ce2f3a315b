"""Pipeline stage: source expressions -> the conformed template -> the user's own target.

:func:`transfer_to_target` takes a finished registration (the conformed dense template and the
face size) and the target mesh, transfers every source shape and every AU of the template's AU
table with one :class:`faceapp.core.transfer.Transfer` (factored once), maps them onto the
target with one :class:`faceapp.core.mapping.MovementMap` (one sparse product per batch), and
measures the result (:func:`quality_report`). :func:`write_shapes` writes
``shapes/<name>.ply`` (the full target, its own vertex order) for each of them.

:func:`cut_openings` cuts a target whose lips or lids are fused (a scan) open along the
conformed template's lip/lid line, so that jawOpen opens the mouth and a blink closes the eye.

Expression scale (``expression_scale``): ``"face"`` (the default) scales the expressions with
the face, so a face 10% smaller than the source smiles 10% less far; it is the only correct
choice when the target's units are unknown (they arrive through the same scale factor).
``"absolute"`` keeps the source's physical expression size, converting only the units: the
target's ``units`` must be given (:data:`LENGTH_UNITS` or a number, the length of one target unit
in metres). That is what ICT-FaceKit itself assumes (the same expression in cm on every
identity) and what a researcher building stimuli across faces of different sizes may want.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from faceapp.core.expression_rest import rest_template
from faceapp.core.mesh import Mesh

#: the transfer is done on this template level (the registration's final level)
LEVEL = "dense"
#: AU (FACS number) pairs whose halves mirror each other, and shapes that should be symmetric
BLINK_SHAPES = {"eye_L": "eyeBlink_L", "eye_R": "eyeBlink_R"}
#: a lid or lip gap below this fraction of the face size counts as closed in the neutral
OPEN_GAP = 0.01
#: a fused opening has target edges joining its upper and lower side along this much of its width
FUSED_COVERAGE = 0.5
#: ... and cutting needs at least this many of them
FUSED_EDGES = 3
#: target vertices within this fraction of the face size of an opening's corner are not cut
CORNER_RADIUS = 0.02
#: how expressions are sized on the target (see the module docstring)
EXPRESSION_SCALES = ("face", "absolute")
#: length units by name, in metres
LENGTH_UNITS = {"mm": 0.001, "cm": 0.01, "m": 1.0, "in": 0.0254}


def unit_length(units) -> float:
    """The length of one unit in metres: a :data:`LENGTH_UNITS` name or a positive number (metres).

    JobSettingsError for anything else.
    """
    from faceapp.errors import JobSettingsError

    if isinstance(units, str):
        key = units.strip().lower()
        if key in LENGTH_UNITS:
            return LENGTH_UNITS[key]
        try:
            value = float(key)
        except ValueError:
            raise JobSettingsError(f"unknown units {units!r}: use {', '.join(LENGTH_UNITS)} or the length of one "
                                   "unit in metres (e.g. 0.001)") from None
    else:
        try:
            value = float(units)
        except (TypeError, ValueError):
            raise JobSettingsError(f"units must be {', '.join(LENGTH_UNITS)} or a number, got {units!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise JobSettingsError(f"units must be a positive length in metres, got {units!r}")
    return value


def expression_scale_factor(expression_scale: str, units, template) -> float | None:
    """The source -> target deviation factor for ``expression_scale`` ("face": None, i.e. the
    face's own scale; "absolute": the unit conversion from the template's units to ``units``)."""
    from faceapp.errors import JobSettingsError

    if expression_scale not in EXPRESSION_SCALES:
        raise JobSettingsError(f"expression scale must be one of {', '.join(EXPRESSION_SCALES)}, "
                               f"got {expression_scale!r}")
    if expression_scale == "face":
        return None
    if units is None:
        raise JobSettingsError("the absolute expression scale needs the target's units "
                               f"({', '.join(LENGTH_UNITS)} or the length of one unit in metres)")
    return unit_length(getattr(template, "units", "cm")) / unit_length(units)


@dataclass(frozen=True, eq=False)
class TargetTransfer:
    """Every source shape and AU transferred onto one target.

    method          : the transfer method used
    names           : the 55 source shape names, then the AU keys
    kinds           : "shape" or "au" per name
    template_deltas : (k, n, 3) float32 deviations on the conformed template (target frame)
    target_deltas   : (k, N, 3) float32 deviations of the target, in its own vertex order
    movement        : the :class:`faceapp.core.mapping.MovementMap` used
    conformed       : (n, 3) float the conformed template the deltas were transferred to
    quality         : the quality report (JSON-ready), or {} when not computed
    timings_s       : {"transfer", "unfold" (the template's and the target's), "mapping",
                      "quality"} seconds
    transfer        : the prepared :class:`faceapp.core.transfer.Transfer` (direct animation
                      transfers every frame with it)
    expression      : {"scale": "face" | "absolute", "units", "factor", "face_scale"}
    fused           : {opening: (edges, coverage)} of :func:`fused_openings` (a fused mouth or lid
                      is one surface: opening shapes only stretch it); {} for a point cloud
    weld            : the :class:`WeldedTarget` the map and the unfolding worked on when the target
                      repeats vertices (texture seams), else None
    """

    method: str
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    template_deltas: np.ndarray
    target_deltas: np.ndarray
    movement: object
    conformed: np.ndarray
    quality: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    transfer: object = None
    expression: dict = field(default_factory=dict)
    fused: dict = field(default_factory=dict)
    weld: "WeldedTarget | None" = None

    @property
    def fused_opening_names(self) -> tuple[str, ...]:
        """The openings (mouth, eye_L, eye_R) whose two sides are one surface on the target."""
        return tuple(name for name, (_, coverage) in self.fused.items() if coverage >= FUSED_COVERAGE)

    def delta(self, name: str) -> np.ndarray:
        """(N, 3) float32: the target deviation of one shape or AU."""
        return self.target_deltas[self.names.index(name)]

    def report(self) -> dict:
        """The ``transfer`` section of report.json."""
        return {"method": self.method, "level": LEVEL, "shape_count": len(self.names),
                "source_shapes": self.kinds.count("shape"), "aus": self.kinds.count("au"),
                "target_vertices": int(self.target_deltas.shape[1]),
                "expression_scale": dict(self.expression)}

    def folds_summary(self) -> str:
        """One line on the folds the unfolding opened and left (``quality.folds_removed``), or ""."""
        folds = self.quality.get("folds_removed", {})
        if not folds:
            return ""
        found, left = folds_totals(self.quality)
        shapes = {name for entry in folds.values() for name in entry["per_shape"]}
        if found == 0:
            return "No shape turns a triangle over beyond the source's own."
        kept = sorted({name for entry in folds.values() for name in entry.get("partly_left_as_transferred", ())})
        line = f"Opened {found - left} of {found} folds in {len(shapes)} shapes"
        if left:
            line += f"; {left} left"
        if kept:
            line += f" (in {', '.join(kept)}, opening them would change the shape too much)"
        return line + "."

    def frame_transfer(self, template=None, target: Mesh | None = None):
        """``source (n, 3) -> target (N, 3)``: one source frame transferred and mapped (direct
        animation). The lid-closure correction of the blinks is not applied to it. Given the
        template (and the target mesh), a frame is unfolded as the stored shapes were, when they
        were (:func:`unfold_shapes`, :func:`unfold_target`): each frame then turns over no more
        than the source frame does."""
        if self.transfer is None:
            raise ValueError("this TargetTransfer holds no prepared transfer")
        unfold = template is not None and "folds_removed" in self.quality
        names = ("frame",)

        def transfer_frame(source_frame):
            deltas = self.transfer.apply(source_frame)
            if not unfold:
                return self.movement.apply(deltas)
            source = np.asarray(source_frame, dtype=np.float64)[None]
            deltas, _ = unfold_shapes(deltas[None], names, self.conformed, template, source)
            if target is None or target.is_points:
                return self.movement.apply(deltas, dtype=np.float32)[0]
            surface, movement = (target, self.movement) if self.weld is None else (self.weld.mesh, self.weld.movement)
            mapped = movement.apply(deltas, dtype=np.float32)
            mapped, _ = unfold_target(surface, mapped, movement, self.conformed, deltas,
                                      template.level(LEVEL).triangles, names)
            return (mapped if self.weld is None else self.weld.expand(mapped))[0]

        return transfer_frame


@dataclass(frozen=True, eq=False)
class WeldedTarget:
    """A target whose coincident vertices were merged for the mapping (:meth:`Mesh.welded`).

    mesh     : the welded mesh (M vertices)
    movement : the movement map of its vertices (M rows)
    index    : (N,) int  the welded vertex of every target vertex
    """

    mesh: Mesh
    movement: object
    index: np.ndarray

    def expand(self, deltas) -> np.ndarray:
        """(k, N, 3): per-welded-vertex deltas (k, M, 3) given to every target vertex."""
        return np.take(deltas, self.index, axis=1)


def folds_totals(quality: dict) -> tuple[int, int]:
    """(found, left): the folds the unfolding found and left, template and target together, from
    a quality report's ``folds_removed`` ((0, 0) without one)."""
    folds = quality.get("folds_removed", {})
    return (sum(entry.get("triangles", 0) for entry in folds.values()),
            sum(entry.get("remaining", 0) for entry in folds.values()))


def source_deviations(template, level: str = LEVEL, aus: bool = True) -> tuple[tuple[str, ...], tuple[str, ...], np.ndarray]:
    """(names, kinds, (k, n, 3) float64): every source shape, then every AU of the AU table."""
    lvl = template.level(level)
    names = list(lvl.shape_names)
    kinds = ["shape"] * len(names)
    deviations = [np.asarray(lvl.deviations, dtype=np.float64)]
    if aus:
        names += [entry.key for entry in template.aus]
        kinds += ["au"] * len(template.aus)
        deviations.append(np.stack([template.au_deviation(lvl, entry.key) for entry in template.aus]))
    return tuple(names), tuple(kinds), np.concatenate(deviations)


#: the source shapes that move one side of each kind of opening far more than the other
OPENING_SHAPES = {"mouth": ("jawOpen",), "eye": ("eyeBlink_L", "eyeBlink_R")}


def opening_motion(template) -> dict:
    """{opening: (n, 3) float}: for each of the template's openings, the deviation of the
    :data:`OPENING_SHAPES` candidate that moves its loop farthest (a blink: the eye it closes),
    on the transfer level (:func:`faceapp.core.mapping.movement_map`'s ``opening_motion``)."""
    lvl = template.level(LEVEL)
    names = list(lvl.shape_names)
    out = {}
    for opening in lvl.openings:
        candidates = [n for n in OPENING_SHAPES.get(opening.split("_")[0], ()) if n in names]
        if not candidates:
            continue
        loop = np.union1d(lvl.opening_sides[f"{opening}_upper"], lvl.opening_sides[f"{opening}_lower"])
        motions = [np.asarray(lvl.deviations[names.index(n)], dtype=np.float64) for n in candidates]
        out[opening] = max(motions, key=lambda d: float(np.linalg.norm(d[loop], axis=1).mean()))
    return out


def template_movement_map(target: Mesh, conformed, template, *, face_size: float, **options):
    """:func:`faceapp.core.mapping.mesh_movement_map` from the template's transfer level onto a
    target: its lip and lid loops, its own neutral, and the motion of the shapes that open them
    (:func:`opening_motion`). ``options``: the map's other keywords (``options``, ``target_sides``)."""
    from faceapp.core.mapping import mesh_movement_map

    lvl = template.level(LEVEL)
    return mesh_movement_map(target, conformed, lvl.triangles, opening_sides=lvl.opening_sides,
                             template_neutral=lvl.neutral, face_size=face_size,
                             opening_motion=opening_motion(template), **options)


def transfer_to_target(target: Mesh, conformed, template, *, face_size: float, method: str | None = None,
                       options=None, mapping_options=None, aus: bool = True, quality: bool = True,
                       close_lids: bool = True, unfold: bool = True, expression_scale: str = "face", units=None,
                       cancel=None, target_sides=None, apart=None, rest=None) -> TargetTransfer:
    """Transfer every source shape (and AU) onto the target.

    The mapping and the target's unfolding run on the target with its coincident vertices
    merged (a glTF's texture seams; :meth:`Mesh.welded`), so a seam cannot tear: both copies of
    a vertex move alike; a cut's two rims stay apart (``apart``).
    The deltas are given back in the target's own vertex order.

    target      : the user's target mesh or point cloud (its own topology and order)
    conformed   : (n, 3) float the conformed dense template (registration result, target frame)
    template    : faceapp.io.template.Template
    face_size   : the target's face size (landmark bounding-box diagonal)
    method      : a :data:`faceapp.core.transfer.METHODS` name (default: the benchmark's choice)
    close_lids  : make each blink close its eye on this face (:func:`lid_closure`)
    unfold      : remove the triangles a shape turns over on this face beyond what the source
                  shape itself turns (:func:`unfold_shapes`)
    expression_scale : "face" (default) or "absolute" with ``units`` (see the module docstring)
    units       : the target's length unit (:func:`unit_length`), needed by "absolute"
    cancel      : ``cancel() -> bool``, polled between the steps (raises faceapp.errors.Cancelled)
    target_sides : lip/lid sides known from a cut (:class:`OpeningCut` ``sides``)
    apart       : (N,) int: coincident vertices with different labels are not welded (a cut's
                  :attr:`OpeningCut.rims`); default with ``target_sides``: the side of each vertex
    rest        : the target's own expression the registration posed the template with
                  (``RegistrationResult.rest_expression`` or the report's; None: neutral): the
                  source shapes are then taken from the template posed the same way, so the
                  expressions go onto the target's own pose (measured on a face with its jaw
                  turned 8 degrees open: relative error 0.099 -> 0.072, as for the same face
                  neutral, 0.069)
    """
    from faceapp.core.transfer import prepare_transfer
    from faceapp.core.transfer_settings import DEFAULT_METHOD

    method = method or DEFAULT_METHOD
    template = rest_template(template, rest)
    factor = expression_scale_factor(expression_scale, units, template)
    lvl = template.level(LEVEL)
    conformed = np.asarray(conformed, dtype=np.float64)
    names, kinds, source = source_deviations(template, LEVEL, aus)
    _check_cancelled(cancel)
    t0 = time.perf_counter()
    transfer = prepare_transfer(method, lvl.neutral, conformed, lvl.triangles, lvl.rim, options, factor)
    template_deltas = transfer.apply(source)
    _check_cancelled(cancel)
    closure = lid_closure(template_deltas, names, conformed, template, face_size) if close_lids else {}
    t_unfold = time.perf_counter()
    folds = {}
    if unfold:
        _check_cancelled(cancel)
        template_deltas, folds["template"] = unfold_shapes(template_deltas, names, conformed, template, source)
    t1 = time.perf_counter()
    _check_cancelled(cancel)
    check_transfer_memory(len(names), target.n_vertices)
    surface, welded_index = target.welded(_side_labels(target_sides, target.n_vertices) if apart is None else apart)
    if welded_index is not None and target_sides:
        target_sides = {name: np.unique(welded_index[np.asarray(ids, dtype=np.int64)])
                        for name, ids in target_sides.items()}
    movement = template_movement_map(surface, conformed, template, face_size=face_size, options=mapping_options,
                                     target_sides=target_sides)
    target_deltas = movement.apply(template_deltas, dtype=np.float32)
    fused = fused_openings(surface, movement, conformed, template, face_size)
    t_target = time.perf_counter()
    if unfold and not target.is_points:
        _check_cancelled(cancel)
        target_deltas, folds["target"] = unfold_target(surface, target_deltas, movement, conformed, template_deltas,
                                                       lvl.triangles, names)
    weld = None
    if welded_index is not None:
        weld = WeldedTarget(surface, movement, welded_index)
        target_deltas = weld.expand(target_deltas)
        movement = movement.take(welded_index)
    t2 = time.perf_counter()
    expression = {"scale": expression_scale, "units": None if units is None else units,
                  "factor": transfer.deviation_scale, "face_scale": transfer.similarity.scale}
    result = TargetTransfer(method, names, kinds, template_deltas.astype(np.float32), target_deltas, movement,
                            conformed, timings_s={"transfer": t_unfold - t0, "mapping": t_target - t1,
                                                  **({"unfold": t1 - t_unfold + t2 - t_target} if unfold else {})},
                            transfer=transfer, expression=expression, fused=fused, weld=weld)
    if quality:
        _check_cancelled(cancel)
        report = quality_report(target, conformed, template, result, face_size)
        result.quality.update(report)
        result.timings_s["quality"] = time.perf_counter() - t2
    if closure:
        result.quality["lid_closure"] = closure
    if folds:
        result.quality["folds_removed"] = folds
    return result


def _side_labels(target_sides, n_vertices: int) -> np.ndarray | None:
    """(N,) int: which of ``target_sides`` each vertex is on (0: none), or None without sides:
    coincident vertices of different sides (a cut's rims) are not welded back together."""
    if not target_sides:
        return None
    labels = np.zeros(n_vertices, np.int64)
    for label, name in enumerate(sorted(target_sides), start=1):
        labels[np.asarray(target_sides[name], dtype=np.int64)] = label
    return labels


#: folds within this many template triangle rings of a source shape's own fold are left be
#: (:func:`faceapp.core.folds.area_ratio_lookup`'s ``near_folds``)
NEAR_FOLDS = 2


def unfold_shapes(template_deltas, names, conformed, template, source) -> tuple[np.ndarray, dict]:
    """Remove the folds the transfer added: ((k, n, 3) deviations, the report's ``folds_removed.template``).

    Where the fit crumples the template (mouth corners, lids of a bust), a transferred shape can
    turn triangles over that the source shape keeps the right way up. Those are opened by the
    smallest smooth local change of the deviation (:func:`faceapp.core.folds.unfold_deviations`);
    what the source shape itself turns over (lips pressed into each other by mouthClose) stays.
    template_deltas : (k, n, 3) float on the conformed template (n, 3); source : (k, n, 3) float
    """
    from faceapp.core.folds import area_ratio_lookup, unfold_deviations

    lvl = template.level(LEVEL)
    names = tuple(names)
    shapes = tuple(lvl.shape_names)
    standard = names in (shapes, shapes + tuple(entry.key for entry in template.aus))
    reference = (_source_fold_reference(template, names) if standard
                 else area_ratio_lookup(lvl.neutral, source, lvl.triangles, NEAR_FOLDS))
    unfolded, info = unfold_deviations(conformed, template_deltas, lvl.triangles, reference)
    return unfolded, _folds_report(info, names, "conformed template", "the source shape's own")


@lru_cache(maxsize=4)
def _source_fold_reference(template, names: tuple):
    """The :func:`faceapp.core.folds.area_ratio_lookup` of the template's own source shapes and AUs
    (``names``, as :func:`source_deviations` lists them): the same for every target, so computed
    once per process."""
    from faceapp.core.folds import area_ratio_lookup

    lvl = template.level(LEVEL)
    aus = len(names) > len(lvl.shape_names)
    return area_ratio_lookup(lvl.neutral, source_deviations(template, LEVEL, aus)[2], lvl.triangles, NEAR_FOLDS)


def unfold_target(target: Mesh, target_deltas, movement, conformed, template_deltas, template_triangles,
                  names) -> tuple[np.ndarray, dict]:
    """Remove the folds the mapping added on the target's own triangles: ((k, N, 3) float32
    deviations, the report's ``folds_removed.target``).

    A fold-free template shape can still turn a target triangle over where the target's surface
    folds away from the template's (a nostril, a mouth-corner crease: its corners land on
    template points far apart). A target triangle may turn over where the template shape turns
    one over under it (:func:`faceapp.core.folds.landed_area_ratio_lookup`); still parts stay still.
    ``target_deltas`` (k, N, 3) is changed in place (a big scan's deltas are not copied).
    """
    from faceapp.core.folds import area_ratio_lookup, landed_area_ratio_lookup, unfold_deviations

    reference = landed_area_ratio_lookup(area_ratio_lookup(conformed, template_deltas, template_triangles,
                                                           NEAR_FOLDS), movement.triangles, target.triangles)
    moving = movement.falloff > 0
    unfolded, info = unfold_deviations(target.vertices, target_deltas, target.triangles, reference,
                                       moving=moving, still=~moving, overwrite=True)
    return unfolded, _folds_report(info, names, "target", "the template shape's under it")


def _folds_report(info, names, mesh: str, allowed: str) -> dict:
    """One ``folds_removed`` entry of the report from :func:`faceapp.core.folds.unfold_deviations`'s info."""
    before, after = info["before"], info["after"]
    return {"shapes": int((before > 0).sum()), "triangles": int(before.sum()), "remaining": int(after.sum()),
            "vertices_moved": int(info["moved"].sum()),
            "per_shape": {n: int(c) for n, c in zip(names, before) if c},
            "partly_left_as_transferred": [n for n, kept in zip(names, info["kept"]) if kept],
            "about": f"triangles of the {mesh} a shape turned over beyond {allowed}, opened by a local "
                     "change of the shape (slivers not counted; remaining: not opened; partly_left_as_transferred: "
                     "shapes with a region whose unfolding would have moved a vertex by more than half the "
                     "shape's largest motion, left as transferred)"}


#: bytes per target vertex and shape of the whole job after registration: the float32 deviations
#: (12) and as much again for the quality checks and exports (measured: a 3.2M-vertex scan with
#: 123 shapes and AUs peaks at 9.6 GB, ``benchmarks/large_target.py``)
JOB_BYTES_PER_VERTEX_SHAPE = 24


def check_transfer_memory(n_shapes: int, n_vertices: int) -> None:
    """Raise OutOfMemoryError before mapping ``n_shapes`` onto a target this machine cannot hold."""
    from faceapp.errors import OutOfMemoryError
    from faceapp.io.memory import memory_shortfall

    reason = memory_shortfall(JOB_BYTES_PER_VERTEX_SHAPE * n_shapes * n_vertices,
                              f"{n_shapes} shapes and AUs on {n_vertices} target vertices")
    if reason:
        raise OutOfMemoryError(f"{reason}; decimate the target (or use fewer shapes) and run again")


def _check_cancelled(cancel) -> None:
    from faceapp.errors import Cancelled

    if cancel is not None and cancel():
        raise Cancelled("cancelled")


#: the blink of each eye, and how far (fraction of the eye's width) its closure correction reaches
EYE_BLINKS = (("eye_L", "eyeBlink_L"), ("eye_R", "eyeBlink_R"))
CLOSURE_REACH = 0.6
#: the closure correction scales a blink by at most this much, in at most this many rounds
CLOSURE_MAX = 2.0
CLOSURE_ROUNDS = 3


def lid_closure(template_deltas, names, conformed, template, face_size: float) -> dict:
    """Make every blink close its eye on the conformed template; changes ``template_deltas`` in place.

    A transferred blink moves the lids by the source's amount (scaled by the local map), which
    leaves a gap on eyes more open than the source's (or on faces whose proportions the source
    model's own blink does not close). Where the blink leaves more than 5% of the neutral lid
    gap, its deviation is scaled slice by slice along the eye by ``k = gap / (gap - remaining
    gap)`` (the motion that just closes that slice, 1 where it already closes, at most
    :data:`CLOSURE_MAX`, interpolated along the eye down to 1 at the corners), fading smoothly
    (smoothstep) to no change at :data:`CLOSURE_REACH` eye widths from the lid line; every AU
    holding that blink gets the same change, weighted as in the AU.
    Returns {eye: {"scale" (the largest), "remaining_before"}}.
    """
    from faceapp.core import quality
    from faceapp.core.mapping import smoothstep_falloff

    lvl = template.level(LEVEL)
    index = {n: i for i, n in enumerate(names)}
    sets = _opening_sets(conformed, template)
    out = {}
    for eye, blink in EYE_BLINKS:
        if blink not in index or eye not in sets:
            continue
        upper, lower, corners = sets[eye]
        gap = quality.opening_gap(conformed, lvl.triangles, upper, lower, corners)
        if not np.isfinite(gap) or gap <= OPEN_GAP * face_size:
            continue
        d = template_deltas[index[blink]].copy()
        centres, before = quality.opening_gap_profile(conformed, lvl.triangles, upper, lower, corners, central=0.8)
        start, end = conformed[corners[0]], conformed[corners[1]]
        width = float(np.linalg.norm(end - start))
        along = (conformed - start) @ ((end - start) / width) / width
        from scipy.spatial import cKDTree

        distance, _ = cKDTree(conformed[np.asarray(lvl.openings[eye])]).query(conformed, k=1)
        weight = smoothstep_falloff(distance, 0.0, CLOSURE_REACH * width)
        first = None
        factor = np.ones(len(conformed))
        for _ in range(CLOSURE_ROUNDS):
            blinked = conformed + factor[:, None] * d
            left = quality.opening_gap(blinked, lvl.triangles, upper, lower, corners, reference=conformed)
            first = left if first is None else first
            if not np.isfinite(left) or left <= 0.05 * gap:
                break
            _, after = quality.opening_gap_profile(blinked, lvl.triangles, upper, lower, corners, central=0.8,
                                                   reference=conformed)
            # per slice along the eye: the scale that just closes it (1 where it already does)
            ok = np.isfinite(before) & np.isfinite(after) & (before > 0.05 * gap)
            need = np.ones_like(centres)
            need[ok] = np.clip(before[ok] / np.maximum(before[ok] - after[ok], 1e-12 * gap), 1.0, CLOSURE_MAX)
            need = np.convolve(np.pad(need, 2, mode="edge"), np.ones(5) / 5, mode="valid")  # no steps
            at = np.interp(along, np.concatenate([[0.0], centres, [1.0]]), np.concatenate([[1.0], need, [1.0]]))
            factor = np.minimum(factor * (1.0 + (at - 1.0) * weight), CLOSURE_MAX)
        change = (factor - 1.0)[:, None] * d
        scale = float(factor.max())
        for name, row in index.items():
            if name == blink:
                template_deltas[row] += change
            elif name in {e.key for e in template.aus}:
                w = template.au(name).shapes.get(blink, 0.0)
                if w:
                    template_deltas[row] += w * change
        left = first
        out[eye] = {"scale": scale, "remaining_before": float(left / gap)}
    return out


# ---------------------------------------------------------------------------------------------
# quality


def _opening_sets(conformed, template, zone=None):
    """{opening: (upper triangles, lower triangles, corner vertices)} of the template's lips and lids."""
    from faceapp.core.mapping import MappingOptions, opening_regions

    lvl = template.level(LEVEL)
    zone = MappingOptions().opening_zone if zone is None else zone
    regions = opening_regions(np.asarray(lvl.neutral), lvl.triangles, lvl.opening_sides, zone)
    out = {}
    for opening in lvl.openings:
        side = np.asarray(lvl.opening_sides[f"{opening}_upper"])
        out[opening] = (regions[f"{opening}_upper"], regions[f"{opening}_lower"], np.array([side[0], side[-1]]))
    return out


def quality_report(target: Mesh, conformed, template, result: TargetTransfer, face_size: float) -> dict:
    """The quality section of report.json (see :mod:`faceapp.core.quality`)."""
    from faceapp.core import quality
    from faceapp.core.rigid import similarity_from_points

    lvl = template.level(LEVEL)
    names = result.names
    deltas = result.target_deltas
    report: dict = {}
    moving = result.movement.falloff > 0                  # every other target vertex stays still
    # flipped triangles on the target's own triangulation (the conformed template for a cloud)
    if target.is_points:
        flipped = quality.flipped_triangles(conformed, result.template_deltas, lvl.triangles)
        on_face = flipped
        report["flipped_triangles_on"] = "conformed template"
    else:
        on_face_triangle = result.movement.on_face[target.triangles].all(axis=1)
        flipped, on_face = quality.flipped_triangles(target.vertices, deltas, target.triangles,
                                                     within=on_face_triangle, moving=moving)
        report["flipped_triangles_on"] = "target"
    report["flipped_triangles"] = {
        "total": int(flipped.sum()), "shapes_with_flips": int((flipped > 0).sum()),
        "on_face_total": int(on_face.sum()),
        "per_shape": {n: int(c) for n, c in zip(names, flipped) if c},
        "on_face_per_shape": {n: int(c) for n, c in zip(names, on_face) if c},
        "about": "triangles a shape turns over, the source shape's own folds and those next to them "
                 "included (folds_removed says which the unfolding opened and left; slivers not "
                 "counted); on_face: all corners on the face region"}
    outside = quality.largest_displacement_outside(deltas, result.movement.on_face, face_size, moving)
    worst = int(np.argmax(outside))
    report["displacement_outside_face"] = {"max": float(outside[worst]), "shape": names[worst],
                                           "units": "fraction of face size"}
    # symmetry, on the conformed template (mirror partners from the symmetric source)
    pairs = quality.mirror_pairs(lvl.neutral)
    rotation = similarity_from_points(lvl.neutral, conformed).rotation
    target_mirror = quality.reflection(rotation)
    source_mirror = quality.reflection(np.eye(3))
    _, _, source = source_deviations(template, LEVEL, aus=True)
    index = {n: i for i, n in enumerate(names)}
    symmetry = {}
    for entry in template.aus:
        if entry.side == "both":
            a = b = entry.key
        elif entry.side == "L" and entry.key.replace("L", "R", 1) in index:
            a, b = entry.key, entry.key.replace("L", "R", 1)
        else:
            continue
        symmetry[entry.key if a == b else f"{a}/{b}"] = {
            "target": quality.asymmetry(result.template_deltas[index[a]], result.template_deltas[index[b]], pairs,
                                        target_mirror),
            "source": quality.asymmetry(source[index[a]], source[index[b]], pairs, source_mirror)}
    report["asymmetry"] = {"about": "mean |d - mirrored d| / mean |d| on the face; 'source' is the "
                                    "template's own", "aus": symmetry}
    # lids and lips
    sets = _opening_sets(conformed, template)
    openings = {}
    for opening, (upper, lower, corners) in sets.items():
        gap = quality.opening_gap(conformed, lvl.triangles, upper, lower, corners) / face_size
        entry = {"neutral_gap": gap, "open": bool(gap > OPEN_GAP)}
        if opening in BLINK_SHAPES and BLINK_SHAPES[opening] in index:
            shape = BLINK_SHAPES[opening]
            closed = quality.opening_gap(conformed + result.template_deltas[index[shape]], lvl.triangles,
                                         upper, lower, corners, reference=conformed) / face_size
            entry[shape] = {"gap": closed, "remaining": closed / gap if gap > 0 else None}
        if opening == "mouth" and "jawOpen" in index:
            jaw = conformed + result.template_deltas[index["jawOpen"]]
            opened = quality.opening_gap(jaw, lvl.triangles, upper, lower, corners, reference=conformed) / face_size
            entry["jawOpen"] = {"gap": opened}
            if "mouthClose" in index:
                shut = quality.opening_gap(jaw + result.template_deltas[index["mouthClose"]], lvl.triangles,
                                           upper, lower, corners, reference=conformed) / face_size
                entry["jawOpen+mouthClose"] = {"gap": shut, "remaining": shut / opened if opened > 0 else None}
        openings[opening] = entry
    for opening, (count, coverage) in result.fused.items():
        openings[opening]["fused_edges"] = count
        openings[opening]["fused_coverage"] = coverage
        openings[opening]["fused"] = bool(coverage >= FUSED_COVERAGE)
    report["openings"] = openings
    return report


def fused_openings(target: Mesh, movement, conformed, template, face_size: float) -> dict:
    """{opening: (edges, coverage)}: target edges on the face joining the opening's upper and lower
    side between its corners, and the fraction of the opening's width they span.

    A target whose lips (or lids) are one continuous surface, as scans have them, has a row of
    such edges all along the lip line (coverage near 1); a target with a real opening has none,
    or a few at the corners or behind (a mouth or eye socket joins the lips or lids there, but
    off the face surface). Point clouds: {}.
    """
    if target.is_points:
        return {}
    lvl = template.level(LEVEL)
    out = {}
    for opening in lvl.openings:
        upper = movement.sides.get(f"{opening}_upper", np.zeros(0, np.int64))
        lower = movement.sides.get(f"{opening}_lower", np.zeros(0, np.int64))
        crossing = _crossing_edges(target, upper, lower, conformed, lvl, opening, face_size)
        crossing = crossing[movement.on_face[crossing].all(axis=1)] if len(crossing) else crossing
        out[opening] = (int(len(crossing)), _coverage(target.vertices[crossing].mean(axis=1) if len(crossing)
                                                      else np.zeros((0, 3)), conformed, lvl, opening))
    return out


def _coverage(points, conformed, lvl, opening, bins: int = 20) -> float:
    """Fraction of the central 80% of an opening's width with a point (projected on its axis)."""
    ends = np.asarray(lvl.opening_sides[f"{opening}_upper"])[[0, -1]]
    start, end = np.asarray(conformed)[ends]
    width = float(np.linalg.norm(end - start))
    along = (np.asarray(points) - start) @ ((end - start) / width) / width
    hit = np.unique(np.floor((along[(along >= 0.1) & (along < 0.9)] - 0.1) / 0.8 * bins).astype(int))
    return float(len(hit) / bins)


def _crossing_edges(target: Mesh, upper, lower, conformed, lvl, opening, face_size) -> np.ndarray:
    """(c, 2) int target edges with one end on each side of ``opening``, away from its corners."""
    side = np.zeros(target.n_vertices, np.int8)
    side[upper] = 1
    side[lower] = 2
    e = target.edges
    crossing = e[((side[e[:, 0]] == 1) & (side[e[:, 1]] == 2)) | ((side[e[:, 0]] == 2) & (side[e[:, 1]] == 1))]
    mid = target.vertices[crossing].mean(axis=1)
    return crossing[_between_corners(mid, conformed, lvl, opening, face_size)]


def _height_over_line(points, conformed, lvl, opening) -> np.ndarray:
    """(m,) float: signed height of points over an opening's line (the midline between its upper and
    lower loop on the conformed template, nearest loop vertices), along the opening's up direction."""
    from scipy.spatial import cKDTree

    upper = np.asarray(conformed)[np.asarray(lvl.opening_sides[f"{opening}_upper"])]
    lower = np.asarray(conformed)[np.asarray(lvl.opening_sides[f"{opening}_lower"])]
    rise = upper.mean(axis=0) - lower.mean(axis=0)
    rise /= max(float(np.linalg.norm(rise)), 1e-300)
    _, iu = cKDTree(upper).query(points)
    _, il = cKDTree(lower).query(points)
    middle = 0.5 * (upper[iu] + lower[il])
    return (np.asarray(points) - middle) @ rise


def _between_corners(points, conformed, lvl, opening, face_size) -> np.ndarray:
    """(m,) bool: points between an opening's two corners (along its axis) and not near them."""
    ends = np.asarray(lvl.opening_sides[f"{opening}_upper"])[[0, -1]]
    start, end = np.asarray(conformed)[ends]
    width = float(np.linalg.norm(end - start))
    along = (np.asarray(points) - start) @ ((end - start) / width) / width
    near = np.minimum(np.linalg.norm(points - start, axis=1), np.linalg.norm(points - end, axis=1))
    return (along > 0) & (along < 1) & (near > CORNER_RADIUS * face_size)


# ---------------------------------------------------------------------------------------------
# closed mouths and eyes


@dataclass(frozen=True, eq=False)
class OpeningCut:
    """A target cut open along its fused lips/lids (:func:`cut_target_openings`).

    mesh  : the cut mesh (the target's vertices first, unchanged, then the copies)
    info  : {opening: {"fused_edges", "cut_vertices"}} (JSON-ready)
    sides : {"mouth_upper": (k,) int, ...} vertices of the cut mesh used only by polygons of that
            side: the movement map must keep them there (``transfer_to_target(target_sides=)``),
            else a vertex of an upper-lip polygon that the geometry calls lower stretches it across
            the cut
    copied_from : (c,) int  the target vertex each appended copy duplicates
    """

    mesh: Mesh
    info: dict
    sides: dict = field(default_factory=dict)
    copied_from: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def rims(self) -> np.ndarray | None:
        """(N + c,) int: 1 for the copies, 0 for the target's own vertices (the two rims of the cut
        lie on each other and must never be welded back), or None when nothing was cut."""
        if len(self.copied_from) == 0:
            return None
        return (np.arange(self.mesh.n_vertices) >= self.mesh.n_vertices - len(self.copied_from)).astype(np.int64)

    @property
    def vertex_source(self) -> np.ndarray:
        """(N + c,) int: the target vertex of every vertex of the cut mesh (per-vertex values of
        the target, e.g. its fitting errors, shown on the cut mesh are ``values[vertex_source]``)."""
        n = self.mesh.n_vertices - len(self.copied_from)
        return np.concatenate([np.arange(n, dtype=np.int64), np.asarray(self.copied_from, np.int64)])


def cut_openings(target: Mesh, conformed, template, *, face_size: float, openings=None,
                 mapping_options=None) -> tuple[Mesh, dict]:
    """:func:`cut_target_openings` as ``(cut mesh, info)``; map the cut mesh with the cut's
    ``sides`` (``cut_target_openings``) to keep each rim on its own lip or lid."""
    cut = cut_target_openings(target, conformed, template, face_size=face_size, openings=openings,
                              mapping_options=mapping_options)
    return cut.mesh, cut.info


def cut_target_openings(target: Mesh, conformed, template, *, face_size: float, openings=None,
                        mapping_options=None) -> OpeningCut:
    """Cut fused lips and lids of a target open along the conformed template's lip/lid lines.

    A scan's lips are one continuous surface, so jawOpen could only stretch them. Where a row
    of target edges joins the upper and the lower side of an opening (:func:`fused_openings`),
    every polygon is given the side of most of its vertices, and each vertex used by polygons
    of both sides (between the corners, not at them: there the lips really meet) is duplicated: the lower
    side's polygons use the copy. The result has a new boundary along the lip (lid) line; its
    two rims map to their own lip or lid. Vertex order: the target's vertices first (unchanged),
    then the copies. Per-vertex colours and normals are copied with them; per-corner UVs stay.

    openings : the openings to consider (default all: "mouth", "eye_L", "eye_R")
    returns  : :class:`OpeningCut` (the cut mesh, {opening: {"fused_edges", "cut_vertices"}}, sides)
    """
    from dataclasses import replace

    if target.is_points:
        return OpeningCut(target, {})
    lvl = template.level(LEVEL)
    conformed = np.asarray(conformed, dtype=np.float64)
    surface, welded_index = target.welded()
    movement = template_movement_map(surface, conformed, template, face_size=face_size, options=mapping_options)
    if welded_index is not None:        # the sides of a seam's copies decided together
        movement = movement.take(welded_index)
    fv = target.face_vertices.copy()
    face_of_corner = np.repeat(np.arange(target.n_faces), target.face_sizes)
    copies = []
    info = {}
    polygon_sides = {}
    n = target.n_vertices
    for opening in openings or lvl.openings:
        upper = movement.sides.get(f"{opening}_upper", np.zeros(0, np.int64))
        lower = movement.sides.get(f"{opening}_lower", np.zeros(0, np.int64))
        crossing = _crossing_edges(target, upper, lower, conformed, lvl, opening, face_size)
        info[opening] = {"fused_edges": int(len(crossing)), "cut_vertices": 0}
        if len(crossing) < FUSED_EDGES:
            continue
        side = np.zeros(n, np.int8)
        side[upper] = 1
        side[lower] = 2
        corner_side = side[target.face_vertices]
        ups = np.bincount(face_of_corner, weights=corner_side == 1, minlength=target.n_faces)
        lows = np.bincount(face_of_corner, weights=corner_side == 2, minlength=target.n_faces)
        face_side = np.where(lows > ups, 2, np.where(ups > 0, 1, 0))
        # a polygon spanning the line (a fused lip's strip) goes to the side whose vertices are
        # farther from the line: the cut then runs along the nearer row of vertices, not in a zigzag
        # through the strip (which leaves teeth hanging from both lips)
        strip = (ups > 0) & (lows > 0)
        if strip.any():
            height = _height_over_line(target.vertices, conformed, lvl, opening)
            upper_height = np.bincount(face_of_corner, weights=np.where(corner_side == 1, height[target.face_vertices], 0),
                                       minlength=target.n_faces) / np.maximum(ups, 1)
            lower_depth = -np.bincount(face_of_corner, weights=np.where(corner_side == 2, height[target.face_vertices], 0),
                                       minlength=target.n_faces) / np.maximum(lows, 1)
            face_side[strip] = np.where(lower_depth[strip] < upper_height[strip], 1, 2)
        # vertices used by polygons of both sides, away from the corners
        corner_face_side = face_side[face_of_corner]
        on_upper = np.zeros(n, bool)
        on_lower = np.zeros(n, bool)
        on_upper[target.face_vertices[corner_face_side == 1]] = True
        on_lower[target.face_vertices[corner_face_side == 2]] = True
        candidates = np.flatnonzero(on_upper & on_lower)
        split = candidates[_between_corners(target.vertices[candidates], conformed, lvl, opening, face_size)]
        if len(split) == 0:
            continue
        polygon_sides[opening] = face_side
        new_index = np.full(n, -1, np.int64)
        new_index[split] = n + sum(len(c) for c in copies) + np.arange(len(split))
        use_copy = (corner_face_side == 2) & (new_index[target.face_vertices] >= 0)
        fv[use_copy] = new_index[target.face_vertices[use_copy]]
        copies.append(split)
        info[opening]["cut_vertices"] = int(len(split))
    if not copies:
        return OpeningCut(target, info)
    source = np.concatenate(copies)
    vertices = np.concatenate([target.vertices, target.vertices[source]])
    colors = None if target.colors is None else np.concatenate([target.colors, target.colors[source]])
    normals = None if target.vertex_normals is None else np.concatenate([target.vertex_normals,
                                                                         target.vertex_normals[source]])
    cut = replace(target, vertices=vertices, face_vertices=fv, colors=colors, vertex_normals=normals)
    # after the cut, a vertex near the line is used by polygons of one side only: that is its side
    sides = {}
    for opening, face_side in polygon_sides.items():
        corner_face_side = face_side[face_of_corner]
        used = {}
        for code, name in ((1, "upper"), (2, "lower")):
            flags = np.zeros(len(vertices), bool)
            flags[fv[corner_face_side == code]] = True
            used[name] = flags
        sides[f"{opening}_upper"] = np.flatnonzero(used["upper"] & ~used["lower"])
        sides[f"{opening}_lower"] = np.flatnonzero(used["lower"] & ~used["upper"])
    return OpeningCut(cut, info, sides, source)


def transfer_to_opened_target(target: Mesh, conformed, template, *, face_size: float, cut_openings: bool,
                              rest=None, **transfer_options) -> tuple[TargetTransfer, OpeningCut]:
    """:func:`transfer_to_target` onto ``target``, first cut open along its fused lips and lids
    when ``cut_openings`` (:func:`cut_target_openings`; the expressions are then on the cut mesh,
    ``OpeningCut.mesh``). Without the cut, or when nothing is fused, the OpeningCut holds the
    target itself. ``rest`` and ``transfer_options``: the keywords of :func:`transfer_to_target`."""
    template = rest_template(template, rest)
    opened = (cut_target_openings(target, conformed, template, face_size=face_size) if cut_openings
              else OpeningCut(target, {}))
    transfer = transfer_to_target(opened.mesh, conformed, template, face_size=face_size,
                                  target_sides=opened.sides or None, apart=opened.rims, **transfer_options)
    return transfer, opened


# ---------------------------------------------------------------------------------------------
# writing


def write_shapes(out_dir, target: Mesh, result: TargetTransfer, formats=("ply",), progress=None, cancel=None):
    """Write ``out_dir/shapes/<name>.ply`` for every shape and AU (atomic folder); returns paths."""
    from pathlib import Path

    from faceapp.io.export_frames import write_shapes as write

    return write(Path(out_dir) / "shapes", target, result.names, result.target_deltas, formats,
                 progress=progress, cancel=cancel)
