"""A persistent cache of the structured-tree outlets' setup (issue 21 item 7).

Building a model's outlets is the largest part of every command's setup: the
structured-tree impedance of each distinct tree at all K/2 + 1 harmonics (~3 s for
the reference network's 18 trees, 8193 harmonics) and, for the fast outlet, the
vector-fitting pole placement (~1.5 s). The result is a pure function of concrete
numbers (root radii, k1, k2, k3, Z_trm, α, β, r_min, T, K, the convention, the fit's
options) and of this code, so a run that builds the same trees again — the next
`select`, `bpa`, `sensitivity` or `infer` on the same case — can read it back.

The same directory holds traced programs whose tracing is a large part of a run
([`exported_program`][cte_jax.setup_cache.exported_program]: `sensitivity`'s Jacobian),
keyed by the exact content of what they close over.

Off unless a directory is set ([`set_tree_cache`][cte_jax.setup_cache.set_tree_cache]);
the command line sets `$XDG_CACHE_HOME/cte-jax/trees` next to JAX's compilation
cache and `--no-compile-cache` turns both off. Entries are keyed by a SHA-256 of the
inputs (their exact bytes), of the source of the modules that compute them and of
the numpy/JAX versions and the CPU, so an edit of the code or a different machine
never reads a stale entry; values round-trip bit for bit (`.npz` of float64 and
complex128). Writes go to a temporary file renamed into place (no half-written
entry is ever read); an unreadable entry is recomputed and replaced; the directory is
kept under `MAX_BYTES` (least recently used entries removed first); a directory
that cannot be written leaves the cache off for the process with one warning.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import os
import platform
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

_DIR: Path | None = None
_WARNED = False
MAX_BYTES = 256 * 2**20
"""Default size bound of the cache directory: beyond it the least recently used
entries are removed (a fast-outlet entry is ~20 kB, an exact-kernel one ~2.4 MB for
the reference network's 18 trees at K = 16384)."""
_MAX = MAX_BYTES

# The modules whose code determines an entry's values (any edit changes every key).
_SOURCES = ("tree.py", "poles.py", "conventions.py", "model.py", "setup_cache.py", "_host.py")


def set_tree_cache(path: str | os.PathLike | None, *, max_bytes: int = MAX_BYTES) -> Path | None:
    """Use `path` for the structured-tree cache of this process (None: off).

    Arguments:
        path: A directory (created if missing) or None.
        max_bytes: Size bound of the directory's entries; a write beyond it removes the
            least recently used entries (read or written) down to 3/4 of it.

    Returns:
        The directory in use, or None when off (also when it cannot be created or
        written: one warning line on stderr, and the outlets are computed as usual).
    """
    global _DIR, _MAX
    _MAX = int(max_bytes)
    if path is None:
        _DIR = None
        return None
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as exc:
        print(f"cte-jax: warning: tree cache off ({p} is not writable: {exc})", file=sys.stderr)
        _DIR = None
        return None
    _DIR = p
    return p


def tree_cache_dir() -> Path | None:
    """The structured-tree cache directory of this process, or None when off."""
    return _DIR


@functools.cache
def _code_tag() -> bytes:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in _SOURCES:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    import jax

    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(("model name", "flags")):
                    cpu += line
                if line.strip() == "":
                    break
    except OSError:
        pass
    for part in (np.__version__, jax.__version__, platform.machine(), platform.system(), cpu):
        h.update(str(part).encode())
    return h.digest()


class Unfingerprintable(TypeError):
    """A value whose content cannot be hashed exactly (a function, an open object)."""


def _fingerprint(h: Any, x: Any) -> None:
    """Feed the full content of `x` into `h`: arrays by their bytes, dataclasses (and
    `equinox.Module`s) field by field, containers element by element; anything else
    that is not a plain scalar or string raises `Unfingerprintable`."""
    if isinstance(x, enum.Enum):
        h.update(f"enum:{type(x).__qualname__}.{x.name};".encode())
    elif x is None or isinstance(x, (bool, int, float, str, complex, np.generic)):
        h.update(f"{type(x).__name__}:{x!r};".encode())
    elif isinstance(x, np.ndarray) or (hasattr(x, "__array__") and hasattr(x, "dtype")
                                       and hasattr(x, "shape")):
        a = np.asarray(x)
        if a.dtype == object:
            raise Unfingerprintable("an object array")
        h.update(f"nd{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    elif isinstance(x, (tuple, list)):
        h.update(f"{type(x).__name__}{len(x)}(".encode())
        for y in x:
            _fingerprint(h, y)
        h.update(b")")
    elif isinstance(x, dict):
        h.update(f"dict{len(x)}(".encode())
        for k in sorted(x, key=repr):
            h.update(repr(k).encode())
            _fingerprint(h, x[k])
        h.update(b")")
    elif dataclasses.is_dataclass(x) and not isinstance(x, type):
        h.update(f"dc:{type(x).__module__}.{type(x).__qualname__}(".encode())
        for f in dataclasses.fields(x):
            h.update(f.name.encode())
            _fingerprint(h, getattr(x, f.name))
        h.update(b")")
    else:
        raise Unfingerprintable(f"cannot fingerprint a {type(x).__qualname__}")


@functools.cache
def _package_tag() -> bytes:
    """Every source file of the package, the JAX/jaxlib versions, x64 and the CPU."""
    import jax
    import jaxlib

    h = hashlib.sha256(_code_tag())
    root = Path(__file__).resolve().parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    h.update(f"{jaxlib.__version__};{jax.config.jax_enable_x64};{jax.device_count()}".encode())
    return h.digest()


def exported_program(name: str, fn: Any, args: tuple, content: Any) -> Any | None:
    """`jax.export` of `jax.jit(fn)` at `args`' shapes, read from the cache when present.

    For programs whose tracing (not compiling: that is JAX's persistent cache) is a
    large part of a run, e.g. the forward-mode Jacobian through the solver (~8 s). The
    entry is keyed by `content` — everything `fn` closes over, fingerprinted exactly
    (arrays by bytes, dataclasses field by field) — the argument shapes and dtypes,
    every source file of the package, the JAX/jaxlib versions and the CPU.

    Returns:
        The `jax.export.Exported`, or None when the cache is off, `content` holds
        something that cannot be fingerprinted, or export serialization is unavailable
        (the caller then traces as usual).
    """
    if _DIR is None:
        return None
    try:
        import flatbuffers  # noqa: F401 - what jax.export's serialization needs
        from jax import export

        h = hashlib.sha256(_package_tag())
        h.update(name.encode())
        _fingerprint(h, content)
        for a in _leaves(args):
            h.update(f"{np.dtype(a.dtype).str}{tuple(a.shape)};".encode())
        key = f"program-{name}-{h.hexdigest()[:40]}"
    except (Unfingerprintable, ImportError):
        return None
    hit = load(key)
    if hit is not None and "blob" in hit:
        try:
            return export.deserialize(bytearray(hit["blob"].tobytes()))
        except Exception:  # noqa: BLE001 - a damaged entry: export again and replace it
            pass
    import jax

    specs = tuple(jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype) for a in args)
    exp = export.export(jax.jit(fn))(*specs)
    store(key, {"blob": np.frombuffer(bytes(exp.serialize()), dtype=np.uint8)})
    return exp


def _leaves(x: Any) -> list:
    import jax

    return jax.tree_util.tree_leaves(x)


def cache_key(kind: str, **parts: Any) -> str:
    """The entry name for `parts` (arrays by their bytes, the rest by value).

    Raises:
        Unfingerprintable: for a part whose content cannot be hashed exactly.
    """
    h = hashlib.sha256(_code_tag())
    h.update(kind.encode())
    _fingerprint(h, parts)
    return f"{kind}-{h.hexdigest()[:40]}"


def load(key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored under `key`, or None (off, absent or unreadable)."""
    if _DIR is None:
        return None
    path = _DIR / f"{key}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except FileNotFoundError:
        return None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError):
        return None  # a damaged entry: recomputed and replaced by `store`
    try:
        os.utime(path)  # recently used: the last to go when the directory is trimmed
    except OSError:
        pass
    return out


def store(key: str, arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` under `key` (atomically; a failure only warns, once)."""
    global _WARNED
    if _DIR is None:
        return
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{key}.", suffix=".npz.tmp", dir=_DIR)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, _DIR / f"{key}.npz")
        tmp = None
        _trim(keep=f"{key}.npz")
    except OSError as exc:
        if not _WARNED:
            print(f"cte-jax: warning: could not write the tree cache ({exc})", file=sys.stderr)
            _WARNED = True
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _trim(keep: str) -> None:
    """Remove the least recently used entries while the directory exceeds the bound."""
    assert _DIR is not None
    now = time.time()
    for f in _DIR.glob(".*.npz.tmp"):  # left by a process killed while writing
        try:
            if now - f.stat().st_mtime > 3600:
                f.unlink()
        except OSError:
            pass
    entries = []
    for f in _DIR.glob("*.npz"):
        try:
            st = f.stat()
        except OSError:
            continue  # removed by another process meanwhile
        entries.append((st.st_mtime, st.st_size, f))
    total = sum(e[1] for e in entries)
    if total <= _MAX:
        return
    for _mtime, size, f in sorted(entries, key=lambda e: e[0]):
        if total <= 0.75 * _MAX:
            break
        if f.name == keep:
            continue
        try:
            f.unlink()
            total -= size
        except OSError:
            pass


__all__ = [
    "Unfingerprintable",
    "cache_key",
    "exported_program",
    "load",
    "set_tree_cache",
    "store",
    "tree_cache_dir",
]
