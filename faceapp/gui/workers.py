"""Background work for the window: superqt workers kept alive until their thread ends.

Every long job (describing a target, proposing landmarks, a registration, the expression
transfer, an export) runs in a worker thread through :func:`start_worker`; its results arrive
on the GUI thread through Qt signals, and only the GUI thread touches widgets and VTK. A
generator function gives a :class:`superqt.utils.GeneratorWorker`: each ``yield`` reaches
``on_yield`` on the GUI thread and ``worker.quit()`` stops it at the next ``yield`` (how a
registration is cancelled).
"""

from __future__ import annotations

import inspect
from typing import Callable

import faceapp.gui  # noqa: F401  (QT_API=pyside6 before superqt/qtpy)
from PySide6.QtCore import QObject, Signal
from superqt.utils import create_worker

# Workers still running, kept referenced here so a worker outlives a closed window (its results
# are then dropped) instead of being deleted while its thread runs.
RUNNING_WORKERS: set = set()


def start_worker(function: Callable, *args, on_return=None, on_error=None, on_yield=None, on_finish=None,
                 on_abort=None, **kwargs):
    """Run ``function(*args, **kwargs)`` in a worker thread; returns the started worker.

    on_return(value) / on_error(exception) / on_yield(value) / on_abort() / on_finish() are
    called on the GUI thread. A generator function yields to ``on_yield`` and can be stopped
    with ``worker.quit()`` (then ``on_abort``, not ``on_return``, is called).
    """
    # with an error handler, superqt must not also re-raise the error in the GUI thread
    worker = create_worker(function, *args, _start_thread=False, _ignore_errors=on_error is not None, **kwargs)
    if on_return is not None:
        worker.returned.connect(on_return)
    if on_error is not None:
        worker.errored.connect(on_error)
    if on_yield is not None and inspect.isgeneratorfunction(function):
        worker.yielded.connect(on_yield)
    if on_abort is not None and hasattr(worker, "aborted"):
        worker.aborted.connect(on_abort)
    if on_finish is not None:
        worker.finished.connect(on_finish)
    worker.finished.connect(lambda: RUNNING_WORKERS.discard(worker))
    RUNNING_WORKERS.add(worker)
    worker.start()
    return worker


class ProgressRelay(QObject):
    """Carries ``progress(fraction, message)`` calls from a worker thread to the GUI thread.

    Pass :meth:`report` as the pipeline's progress callback; connect :attr:`progressed`.
    """

    progressed = Signal(float, str)

    def report(self, fraction: float, message: str = "") -> None:
        self.progressed.emit(float(fraction), str(message))


def error_text(error: BaseException) -> str:
    """A one-line message for any error: a FaceappError's own reason, else the type and message."""
    from faceapp.errors import FaceappError

    text = " ".join(str(error).split())
    if isinstance(error, FaceappError):
        return text
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def wait_until(predicate: Callable[[], bool], timeout: float, poll_ms: int = 20) -> bool:
    """Process events in a real event loop (as the application's own) until ``predicate()`` or
    ``timeout`` seconds; returns ``predicate()``. For scripts and tests that drive the window.

    Waiting with ``QTest.qWait`` in a loop instead starves the worker threads (measured: a fit
    of 3 s took 44-74 s, the expression transfer after it 54-73 s instead of 1.2 s).
    """
    import time

    from PySide6.QtCore import QEventLoop, QTimer

    if predicate():
        return True
    deadline = time.perf_counter() + timeout
    loop = QEventLoop()
    timer = QTimer()
    timer.setInterval(poll_ms)

    def check():
        if predicate() or time.perf_counter() > deadline:
            loop.quit()

    timer.timeout.connect(check)
    timer.start()
    loop.exec()
    timer.stop()
    return bool(predicate())
