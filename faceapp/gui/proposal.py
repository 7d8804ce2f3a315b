"""The automatic landmark proposal for the window, run in a separate process.

:func:`faceapp.pipeline.propose.propose_landmarks` renders the target off-screen with VTK to
detect the face. VTK objects are touched only on the GUI thread of the window (its on-screen
renders share OpenGL state with the process), so the proposal runs in a child process of its
own (``spawn``: a fresh interpreter, no Qt, its own off-screen context) that reads the target
file with :func:`faceapp.pipeline.target.load_target`, exactly as ``faceapp landmarks`` does, and
sends back plain arrays. The window's worker thread only waits for it. This module imports no Qt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ProposedLandmarks:
    """What the child process sends back (picklable plain values)."""

    names: tuple[str, ...]
    positions: np.ndarray  # (44, 3) float, the target's frame
    confidence: np.ndarray  # (44,) float in [0, 1]
    flagged: tuple[str, ...]
    seconds: float


def propose_file(path: str):
    """In the child: load the target and propose its landmarks; ("ok", ProposedLandmarks) or
    ("error", one-line reason) for bad input (FaceappError messages travel as text)."""
    from faceapp.errors import FaceappError
    from faceapp.pipeline.propose import propose_landmarks
    from faceapp.pipeline.target import load_target

    try:
        proposal = propose_landmarks(load_target(path).mesh)
    except FaceappError as error:
        return "error", " ".join(str(error).split())
    return "ok", ProposedLandmarks(tuple(proposal.names), np.asarray(proposal.positions),
                                   np.asarray(proposal.confidence), tuple(proposal.flagged), float(proposal.seconds))


def propose_in_child_process(path) -> ProposedLandmarks:
    """Run :func:`propose_file` in a fresh process and wait for it (call from a worker thread).

    Raises :class:`faceapp.errors.LandmarkError` with the child's reason for bad input.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from faceapp.errors import LandmarkError

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        status, value = pool.submit(propose_file, str(path)).result()
    if status == "error":
        raise LandmarkError(value)
    return value
