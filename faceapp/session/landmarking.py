"""The landmarking document: which of the template's landmarks are placed where on a target.

Evented (psygnal signals, no Qt) and undoable (snapshot history). The GUI's landmark panel
and viewport listen to the signals and call the methods; nothing about landmark state lives
in widgets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from psygnal import Signal

from faceapp.errors import LandmarkError
from faceapp.session.history import History


def mirror_name(name: str) -> str | None:
    """The left/right partner of a landmark name (``eye_outer_L`` <-> ``eye_outer_R``), or None."""
    if name.endswith("_L"):
        return name[:-2] + "_R"
    if name.endswith("_R"):
        return name[:-2] + "_L"
    return None


@dataclass(frozen=True)
class LandmarkState:
    """An immutable snapshot: placed positions (name -> (x, y, z)), confidences, current name."""

    positions: tuple[tuple[str, tuple[float, float, float]], ...]
    confidence: tuple[tuple[str, float], ...]
    current: str | None

    def as_dict(self) -> dict[str, np.ndarray]:
        return {name: np.array(xyz) for name, xyz in self.positions}


class LandmarkEditor:
    """Place, move and remove the ``names`` landmarks on one target, with undo/redo.

    Signals: ``changed()`` after any change of positions; ``current_changed(name)`` when the
    landmark to place next changes (``""`` when all are placed).
    """

    changed = Signal()
    current_changed = Signal(str)

    def __init__(self, names, history_limit: int = 500):
        self.names: tuple[str, ...] = tuple(names)
        if len(set(self.names)) != len(self.names):
            raise ValueError("landmark names must be unique")
        self._positions: dict[str, np.ndarray] = {}
        self._confidence: dict[str, float] = {}
        self._current: str | None = self.names[0] if self.names else None
        self._history: History[LandmarkState] = History(history_limit)
        self.dirty = False

    # ------------------------------------------------------------------ queries
    @property
    def current(self) -> str | None:
        """The landmark the next click places (None when every landmark is placed)."""
        return self._current

    def position(self, name: str) -> np.ndarray | None:
        """(3,) float position of ``name``, or None when it is not placed."""
        xyz = self._positions.get(name)
        return None if xyz is None else xyz.copy()

    def confidence(self, name: str) -> float | None:
        """The proposal confidence of ``name`` (None for hand-placed landmarks)."""
        return self._confidence.get(name)

    def placed(self) -> list[str]:
        return [n for n in self.names if n in self._positions]

    def missing(self) -> list[str]:
        return [n for n in self.names if n not in self._positions]

    @property
    def complete(self) -> bool:
        return not self.missing()

    def positions_array(self) -> np.ndarray:
        """(len(names), 3) float with NaN rows for missing landmarks."""
        out = np.full((len(self.names), 3), np.nan)
        for i, name in enumerate(self.names):
            if name in self._positions:
                out[i] = self._positions[name]
        return out

    # ------------------------------------------------------------------ history
    def snapshot(self) -> LandmarkState:
        return LandmarkState(
            positions=tuple((n, tuple(float(c) for c in self._positions[n])) for n in self.placed()),
            confidence=tuple((n, float(c)) for n, c in self._confidence.items()),
            current=self._current,
        )

    def _restore(self, state: LandmarkState) -> None:
        self._positions = state.as_dict()
        self._confidence = dict(state.confidence)
        self._set_current(state.current, force=True)
        self.dirty = True
        self.changed.emit()

    def _record(self, label: str) -> None:
        self._history.record(self.snapshot(), label)

    @property
    def can_undo(self) -> bool:
        return self._history.can_undo

    @property
    def can_redo(self) -> bool:
        return self._history.can_redo

    def clear_history(self) -> None:
        """Forget every undo/redo step (after loading a document)."""
        self._history.clear()

    @property
    def undo_label(self) -> str:
        return self._history.undo_label

    @property
    def redo_label(self) -> str:
        return self._history.redo_label

    def undo(self) -> None:
        if self._history.can_undo:
            self._restore(self._history.undo(self.snapshot()))

    def redo(self) -> None:
        if self._history.can_redo:
            self._restore(self._history.redo(self.snapshot()))

    # ------------------------------------------------------------------ edits
    def _check_name(self, name: str) -> str:
        if name not in self.names:
            raise LandmarkError(f"unknown landmark {name!r}")
        return name

    @staticmethod
    def _check_xyz(xyz) -> np.ndarray:
        point = np.asarray(xyz, dtype=np.float64).reshape(-1)
        if point.shape != (3,) or not np.isfinite(point).all():
            raise LandmarkError(f"a landmark position needs 3 finite coordinates, got {xyz!r}")
        return point

    def _set_current(self, name: str | None, force: bool = False) -> None:
        if name != self._current or force:
            self._current = name
            self.current_changed.emit(name or "")

    def select(self, name: str | None) -> None:
        """Make ``name`` the landmark the next placement sets (not an undoable edit)."""
        self._set_current(None if name is None else self._check_name(name))

    def next_missing(self, after: str | None = None) -> str | None:
        """The first missing landmark after ``after`` in list order (wrapping), or None."""
        missing = self.missing()
        if not missing:
            return None
        if after is None or after not in self.names:
            return missing[0]
        start = self.names.index(after)
        order = self.names[start + 1:] + self.names[:start + 1]
        return next(n for n in order if n in missing)

    def place(self, xyz, name: str | None = None) -> str:
        """Place ``name`` (default: the current landmark) at ``xyz``; the next missing becomes current.

        Returns the name placed. Raises LandmarkError when nothing is left to place.
        """
        name = self._check_name(name) if name is not None else self._current
        if name is None:
            raise LandmarkError("every landmark is placed; select one to move it")
        point = self._check_xyz(xyz)
        self._record(f"place {name}")
        self._positions[name] = point
        self._confidence.pop(name, None)
        self.dirty = True
        self.changed.emit()
        self._set_current(self.next_missing(after=name))
        return name

    def move(self, name: str, xyz) -> None:
        """Move a placed landmark (one undo step per call; the GUI calls it once per drag)."""
        self._check_name(name)
        if name not in self._positions:
            raise LandmarkError(f"landmark {name!r} is not placed")
        point = self._check_xyz(xyz)
        self._record(f"move {name}")
        self._positions[name] = point
        self._confidence.pop(name, None)
        self.dirty = True
        self.changed.emit()

    def remove(self, name: str) -> None:
        """Remove a placed landmark; it becomes the current one."""
        self._check_name(name)
        if name not in self._positions:
            return
        self._record(f"remove {name}")
        del self._positions[name]
        self._confidence.pop(name, None)
        self.dirty = True
        self.changed.emit()
        self._set_current(name)

    def clear(self) -> None:
        """Remove every landmark (undoable)."""
        if not self._positions:
            return
        self._record("clear landmarks")
        self._positions.clear()
        self._confidence.clear()
        self.dirty = True
        self.changed.emit()
        self._set_current(self.names[0] if self.names else None)

    def set_all(self, positions: dict[str, np.ndarray], confidence: dict[str, float] | None = None,
                label: str = "load landmarks", record: bool = True) -> None:
        """Replace every landmark at once (a load or an automatic proposal); one undo step.

        Names not in ``self.names`` raise LandmarkError naming them.
        """
        unknown = sorted(set(positions) - set(self.names))
        if unknown:
            raise LandmarkError(f"unknown landmark name(s): {', '.join(unknown)}")
        checked = {name: self._check_xyz(xyz) for name, xyz in positions.items()}
        if record:
            self._record(label)
        self._positions = checked
        self._confidence = {n: float(c) for n, c in (confidence or {}).items() if n in checked}
        self.dirty = record
        self.changed.emit()
        self._set_current(self.next_missing())

    def mark_saved(self) -> None:
        self.dirty = False

    # ------------------------------------------------------------------ mirror aid
    def mirror_proposal(self, name: str) -> np.ndarray | None:
        """Where ``name`` would be by mirroring its placed left/right partner, or None.

        The mirror plane is fitted to the placed landmark pairs (the perpendicular bisector
        planes of each placed L/R pair, averaged) and the unpaired midline landmarks; with
        fewer than two pairs placed there is no reliable plane and the answer is None. The
        caller snaps the point to the surface.
        """
        partner = mirror_name(self._check_name(name))
        if partner is None or partner not in self._positions:
            return None
        plane = self.symmetry_plane()
        if plane is None:
            return None
        normal, offset = plane
        p = self._positions[partner]
        return p - 2.0 * (p @ normal - offset) * normal

    def symmetry_plane(self) -> tuple[np.ndarray, float] | None:
        """((3,) unit normal, offset) of the left/right symmetry plane of the placed landmarks."""
        pairs = [(self._positions[n], self._positions[mirror_name(n)]) for n in self.placed()
                 if n.endswith("_L") and mirror_name(n) in self._positions]
        if len(pairs) < 2:
            return None
        left = np.array([a for a, _ in pairs])
        right = np.array([b for _, b in pairs])
        directions = left - right
        normal = directions.sum(axis=0)
        length = np.linalg.norm(normal)
        if length == 0:
            return None
        normal /= length
        midpoints = 0.5 * (left + right)
        midline = [self._positions[n] for n in self.placed() if mirror_name(n) is None]
        on_plane = np.vstack([midpoints] + ([np.array(midline)] if midline else []))
        return normal, float(np.median(on_plane @ normal))
