"""Host-process housekeeping: handing the compiler's freed memory back to the OS.

XLA's CPU compiler allocates and frees a great deal of small heap memory while it
builds a large program (a gradient through the full simulation: ~1 GB on the
reference network). glibc keeps those freed pages in the process, so the resident
size stays at the compiler's peak and the run's own buffers come on top of it.
`malloc_trim(0)` returns the free pages; the library calls it between compiling and
running its large gradient programs.

Also: keeping OpenBLAS to one thread for the setup's many small host solves
(`single_threaded_blas`).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
from collections.abc import Iterator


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


# OpenBLAS builds name their thread setters differently: plain, 64-bit-integer
# (`…64_`) and the prefixed builds that numpy and scipy wheels ship (`scipy_openblas…`).
_OPENBLAS_SETTERS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


@functools.cache
def _openblas_controls() -> tuple[tuple[object, object], ...]:
    """(set, get) thread-count functions of every OpenBLAS loaded in this process.

    Found through `/proc/self/maps` (Linux): the libraries numpy and scipy have
    already loaded, opened again by path (the same handle, nothing new is loaded).
    Empty elsewhere or for other BLAS builds (then nothing is changed).
    """
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower()
                            and ln.split()[-1].startswith("/")})
    except OSError:
        return ()
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _OPENBLAS_SETTERS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                found.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return tuple(found)


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block with OpenBLAS limited to one thread, then restore its count.

    The host linear algebra of the setup (vector fitting's 2561×70 normal equations
    and 70×70 eigenproblems, hundreds of them) is far too small to gain from
    threads, and on a busy machine OpenBLAS's spinning worker threads make each
    call ~15× slower (measured: 16 ms vs 1 ms per product + `eigh` on a 2-core CPU
    at load 2). The results are bitwise the same (OpenBLAS splits the output, not
    the sums). A no-op where no OpenBLAS is found.
    """
    controls = _openblas_controls()
    before = [get() for _, get in controls]
    for set_threads, _ in controls:
        set_threads(1)
    try:
        yield
    finally:
        for (set_threads, _), n in zip(controls, before):
            set_threads(int(n))


def device_array(x) -> object:
    """A JAX array holding the concrete host value `x` (numpy array or Python number).

    `jnp.asarray` of a numpy array compiles a small XLA conversion for every new
    shape (~50 ms each on a 2-core CPU); building a network's centrelines that way
    cost 126 compilations. `jax.device_put` copies the buffer without compiling and
    gives the same values and dtype (float64 with `jax_enable_x64`).
    """
    import jax
    import numpy as np

    return jax.device_put(np.asarray(x))
