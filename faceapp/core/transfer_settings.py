"""The transfer's method names and the user's transfer settings (no scipy: the GUI and the
project file read them at start-up; the methods themselves are in :mod:`faceapp.core.transfer`)."""

from __future__ import annotations

from dataclasses import dataclass

METHODS = ("copy", "paper", "localmap", "sumner")
DEFAULT_METHOD = "localmap"


@dataclass(frozen=True)
class TransferSettings:
    """The user's choices for putting the expressions on one target (the GUI's, saved in its project).

    method       : a :data:`METHODS` name
    unfold       : open the folds the transfer and the mapping add (docs/adr/0010-unfolding-shapes.md)
    cut_openings : cut the target's fused lips and lids open first (scans), so the shapes that
                   open the mouth or the eyes open them
    """

    method: str = DEFAULT_METHOD
    unfold: bool = True
    cut_openings: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown transfer method {self.method!r}: choose one of {', '.join(METHODS)}")
        for name in ("unfold", "cut_openings"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
