"""How much memory this machine can still give, to refuse files that would not fit before reading them.

Readers estimate the bytes a file will need from its header or size and call
:func:`check_memory` before allocating; it raises :class:`~faceapp.errors.MeshTooLargeError`.
Later stages that allocate in proportion to the target (every shape on every target vertex)
ask :func:`memory_shortfall` and raise their own error.
"""

from __future__ import annotations

import os
from pathlib import Path

from faceapp.errors import MeshTooLargeError

#: Use at most this fraction of the available memory for one file.
USABLE_FRACTION = 0.8

_CGROUP_LIMITS = ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes")
_CGROUP_USAGE = ("/sys/fs/cgroup/memory.current", "/sys/fs/cgroup/memory/memory.usage_in_bytes")


def _read_int(path: str) -> int | None:
    try:
        text = Path(path).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as stream:
            for line in stream:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def available_memory() -> int:
    """Bytes this process can still allocate: the least of MemAvailable, free pages and a cgroup limit."""
    candidates = []
    meminfo = _meminfo_available()
    if meminfo is not None:
        candidates.append(meminfo)
    else:
        try:
            candidates.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    for limit_path, usage_path in zip(_CGROUP_LIMITS, _CGROUP_USAGE):
        limit = _read_int(limit_path)
        if limit is not None and limit < 1 << 60:
            usage = _read_int(usage_path) or 0
            candidates.append(max(limit - usage, 0))
    return min(candidates) if candidates else 1 << 62


def format_bytes(n: float) -> str:
    """'1.5 GB' style size."""
    for unit in ("bytes", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} PB"


def memory_shortfall(needed: float, what: str) -> str | None:
    """The reason ``needed`` bytes (for ``what``) exceed the usable memory, or None when they fit."""
    available = available_memory()
    if needed > USABLE_FRACTION * available:
        return (f"{what} would need about {format_bytes(needed)} of memory, "
                f"only {format_bytes(available)} is available")
    return None


def check_memory(path, needed: float, what: str) -> None:
    """Raise MeshTooLargeError when ``needed`` bytes (for ``what``) exceed the usable memory."""
    reason = memory_shortfall(needed, what)
    if reason:
        raise MeshTooLargeError(path, reason)
