"""Snapshot undo/redo: the document pushes an immutable snapshot before every change.

Cheap for the session's documents (44 landmarks, a handful of curve parameters), and simpler
than command objects: undo restores the previous snapshot, whatever the change was.
"""

from __future__ import annotations

from typing import Generic, TypeVar

State = TypeVar("State")


class History(Generic[State]):
    """A bounded undo/redo stack of immutable snapshots."""

    def __init__(self, limit: int = 500):
        if limit < 1:
            raise ValueError("history limit must be at least 1")
        self._limit = limit
        self._undo: list[tuple[State, str]] = []
        self._redo: list[tuple[State, str]] = []

    def record(self, before: State, label: str = "") -> None:
        """Remember ``before`` (the state prior to a change); clears the redo stack."""
        self._undo.append((before, label))
        if len(self._undo) > self._limit:
            del self._undo[0]
        self._redo.clear()

    def undo(self, current: State) -> State:
        """Return the state to restore; ``current`` goes onto the redo stack."""
        if not self._undo:
            raise IndexError("nothing to undo")
        state, label = self._undo.pop()
        self._redo.append((current, label))
        return state

    def redo(self, current: State) -> State:
        """Return the state to restore; ``current`` goes back onto the undo stack."""
        if not self._redo:
            raise IndexError("nothing to redo")
        state, label = self._redo.pop()
        self._undo.append((current, label))
        return state

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    @property
    def undo_label(self) -> str:
        """Label of the change an undo would revert ("" when none)."""
        return self._undo[-1][1] if self._undo else ""

    @property
    def redo_label(self) -> str:
        return self._redo[-1][1] if self._redo else ""

    def clear(self) -> None:
        self._undo.clear()
        self._redo.clear()
