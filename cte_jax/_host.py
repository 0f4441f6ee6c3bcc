"""Host-process housekeeping: handing the compiler's freed memory back to the OS.

XLA's CPU compiler allocates and frees a great deal of small heap memory while it
builds a large program (a gradient through the full simulation: ~1 GB on the
reference network). glibc keeps those freed pages in the process, so the resident
size stays at the compiler's peak and the run's own buffers come on top of it.
`malloc_trim(0)` returns the free pages; the library calls it between compiling and
running its large gradient programs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _libc():
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        lib = ctypes.CDLL(name)
        lib.malloc_trim  # noqa: B018 - glibc only
    except (OSError, AttributeError):
        return None
    return lib


def release_host_memory() -> bool:
    """Return the heap's free pages to the operating system (glibc `malloc_trim`).

    Returns:
        True if the C library offers `malloc_trim` (glibc) and it released memory,
        False elsewhere (musl, macOS, Windows: nothing to do).
    """
    lib = _libc()
    if lib is None:
        return False
    return bool(lib.malloc_trim(0))
