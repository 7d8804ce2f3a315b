"""Running step generators (the registration yields one step per iteration and returns its result)."""

from __future__ import annotations

from typing import Any, Callable, Generator


def drain(generator: Generator[Any, None, Any], on_step: Callable[[Any], None] | None = None):
    """Run ``generator`` to its end, calling ``on_step(step)`` for every yielded step; its return value.

    If ``on_step`` raises (e.g. to cancel), the generator is closed first, then the error propagates.
    """
    while True:
        try:
            step = next(generator)
        except StopIteration as stop:
            return stop.value
        if on_step is not None:
            try:
                on_step(step)
            except BaseException:
                generator.close()
                raise


def restepped(steps: Generator[Any, None, Any], change: Callable[[Any], Any]):
    """Re-yield a step generator's steps as ``change(step)``; returns its return value."""
    while True:
        try:
            step = next(steps)
        except StopIteration as done:
            return done.value
        yield change(step)
