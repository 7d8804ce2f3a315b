"""Named landmark positions on a mesh: the 44 template landmarks, or any subset of them.

A :class:`LandmarkSet` is immutable; editing returns a new set (cheap undo snapshots).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from faceapp.core.types import FloatArray
from faceapp.errors import LandmarkError

#: the source of a landmark the user placed, moved or confirmed (the registration weighs it fully)
SOURCE_USER = "user"


@dataclass(frozen=True, eq=False)
class LandmarkSet:
    """Landmarks by name, in a fixed order.

    names      : (k,) unique names (template landmark names such as ``eye_outer_L``)
    positions  : (k, 3) float  finite coordinates in the mesh's own frame
    confidence : (k,) float in [0, 1], or None (e.g. from automatic detection)
    sources    : (k,) which path proposed each one ("user", "detector", "template"...), or None
    extras     : anything else read from a file, kept for writing back
    """

    names: tuple[str, ...] = ()
    positions: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    confidence: FloatArray | None = None
    sources: tuple[str, ...] | None = None
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        names = tuple(str(n) for n in self.names)
        positions = np.array(self.positions, dtype=np.float64).reshape(-1, 3) if len(names) else np.zeros((0, 3))
        if positions.shape != (len(names), 3):
            raise ValueError(f"positions must have shape ({len(names)}, 3), got {positions.shape}")
        if len(set(names)) != len(names):
            duplicated = sorted({n for n in names if names.count(n) > 1})
            raise LandmarkError(f"duplicated landmark name(s): {', '.join(duplicated)}")
        if not np.isfinite(positions).all():
            bad = [n for n, row in zip(names, positions) if not np.isfinite(row).all()]
            raise LandmarkError(f"landmark(s) with NaN or infinite positions: {', '.join(bad)}")
        positions.setflags(write=False)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "positions", positions)
        if self.confidence is not None:
            confidence = np.array(self.confidence, dtype=np.float64).reshape(-1)
            if confidence.shape != (len(names),):
                raise ValueError(f"confidence must have shape ({len(names)},)")
            confidence.setflags(write=False)
            object.__setattr__(self, "confidence", confidence)
        if self.sources is not None:
            sources = tuple(str(s) for s in self.sources)
            if len(sources) != len(names):
                raise ValueError(f"sources must have {len(names)} entries")
            object.__setattr__(self, "sources", sources)

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return len(self.names)

    def __contains__(self, name) -> bool:
        return name in self.names

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise LandmarkError(f"no landmark named {name!r}") from None

    def missing(self, names) -> tuple[str, ...]:
        """The ones of ``names`` this set does not have, in the order given."""
        present = set(self.names)
        return tuple(n for n in names if n not in present)

    def position(self, name: str) -> FloatArray:
        """(3,) float position of ``name`` (LandmarkError if it is not placed)."""
        return self.positions[self.index(name)].copy()

    def as_array(self, names) -> FloatArray:
        """(len(names), 3) float positions in the order of ``names``; LandmarkError names any missing."""
        names = tuple(names)
        missing = self.missing(names)
        if missing:
            raise LandmarkError(f"{len(missing)} landmark(s) missing: {', '.join(missing)}")
        lookup = {n: i for i, n in enumerate(self.names)}
        return self.positions[[lookup[n] for n in names]].reshape(len(names), 3).copy()

    def as_dict(self) -> dict[str, FloatArray]:
        return {n: self.positions[i].copy() for i, n in enumerate(self.names)}

    def proposed_confidence(self) -> dict[str, float] | None:
        """{name: confidence} of the landmarks still as proposed (not the user's), or None when
        the set carries no confidence (every landmark placed by hand)."""
        if self.confidence is None:
            return None
        sources = self.sources or ("",) * len(self.names)
        return {n: float(c) for n, c, s in zip(self.names, self.confidence, sources) if s != SOURCE_USER}

    # ------------------------------------------------------------------ edits (new sets)
    def with_position(self, name: str, xyz, confidence: float | None = None, source: str | None = None) -> "LandmarkSet":
        """A set with ``name`` placed at ``xyz`` (added at the end if new)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1)
        if xyz.shape != (3,):
            raise ValueError(f"a landmark position has 3 coordinates, got {xyz.shape[0]}")
        names = list(self.names)
        positions = self.positions.copy()
        conf = None if self.confidence is None else self.confidence.copy()
        sources = None if self.sources is None else list(self.sources)
        if name in names:
            i = names.index(name)
            positions[i] = xyz
            if conf is not None:
                conf[i] = 1.0 if confidence is None else confidence
            if sources is not None:
                sources[i] = source or SOURCE_USER
        else:
            names.append(name)
            positions = np.vstack([positions, xyz])
            if conf is not None or confidence is not None:
                base = conf if conf is not None else np.ones(len(self.names))
                conf = np.append(base, 1.0 if confidence is None else confidence)
            if sources is not None or source is not None:
                base_sources = sources if sources is not None else [SOURCE_USER] * len(self.names)
                sources = base_sources + [source or SOURCE_USER]
        return replace(self, names=tuple(names), positions=positions, confidence=conf,
                       sources=None if sources is None else tuple(sources))

    def without(self, name: str) -> "LandmarkSet":
        """A set without ``name`` (unchanged if it was not there)."""
        if name not in self.names:
            return self
        keep = [i for i, n in enumerate(self.names) if n != name]
        return replace(self, names=tuple(self.names[i] for i in keep), positions=self.positions[keep],
                       confidence=None if self.confidence is None else self.confidence[keep],
                       sources=None if self.sources is None else tuple(self.sources[i] for i in keep))

    def transformed(self, matrix) -> "LandmarkSet":
        """Positions mapped by a (4, 4) homogeneous transform."""
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise ValueError("matrix must have shape (4, 4)")
        moved = self.positions @ matrix[:3, :3].T + matrix[:3, 3]
        return replace(self, positions=moved)
