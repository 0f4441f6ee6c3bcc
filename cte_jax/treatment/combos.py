"""Treatments as lesion subsets and as weight vectors.

A virtual BPA treats `k` of the `n` lesions of a scenario (paper, "BPA therapy":
k = 3 of the n = 20 lesions of case d, C(20, 3) = 1140 treatments). A treatment is
represented two ways:

- as its **lesion indices**, a sorted row of `k` distinct integers in `[0, n)`
  (0-based positions in the scenario's lesion list, i.e. the `lesion_index` column of
  `lesions.csv`); all treatments are an int array `[C, k]`;
- as a **weight vector** `w ∈ [0, 1]^n` with `w_i = 1` for a treated lesion and 0
  otherwise; all treatments are a float array `[C, n]`, the batch a physics model
  `batch_metrics(w[B, n])` consumes. Fractional weights interpolate each lesion between
  untreated and treated (DESIGN.md §8), which the gradient-based selection uses.

Everything here is host-side numpy (the combinatorics are static); the weight matrix is
what crosses into JAX.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "ComboError",
    "atomic_write_bytes",
    "combo_header",
    "combination_weights",
    "lesion_combinations",
    "n_combinations",
    "read_combos_csv",
    "validate_combos",
    "weights_to_combos",
    "write_combos_csv",
]


class ComboError(ValueError):
    """Invalid treatment combinations; the message names the file and line where known."""


def n_combinations(n: int, k: int) -> int:
    """Number of k-subsets of n lesions, C(n, k).

    Arguments:
        n: Number of lesions (≥ 0).
        k: Lesions treated per treatment (0 ≤ k ≤ n).

    Returns:
        C(n, k), e.g. 1140 for (20, 3).

    Raises:
        ComboError: for negative `n` or `k` outside [0, n].
    """
    _check_nk(n, k)
    return math.comb(n, k)


def _check_nk(n: int, k: int) -> None:
    if int(n) != n or n < 0:
        raise ComboError(f"number of lesions n={n!r} must be a non-negative integer")
    if int(k) != k or not 0 <= k <= n:
        raise ComboError(f"lesions per treatment k={k!r} must be an integer in [0, n={n}]")


def lesion_combinations(n: int, k: int) -> np.ndarray:
    """All k-subsets of `range(n)` in lexicographic order.

    Row `c` is the c-th subset in lexicographic order of its sorted indices:
    `(0, 1, 2), (0, 1, 3), …, (n−3, n−2, n−1)` for k = 3.

    Arguments:
        n: Number of lesions.
        k: Lesions treated per treatment.

    Returns:
        Int64 array `[C(n, k), k]`; each row strictly increasing.

    Raises:
        ComboError: for invalid `n`, `k`.
    """
    count = n_combinations(n, k)
    flat = np.fromiter(
        itertools.chain.from_iterable(itertools.combinations(range(n), k)),
        dtype=np.int64,
        count=count * k,
    )
    return flat.reshape(count, k)


def validate_combos(combos: np.ndarray, n: int, k: int | None = None) -> np.ndarray:
    """Check an array of lesion-index rows and return it sorted within each row.

    Arguments:
        combos: Integer array `[C, k]` of lesion indices.
        n: Number of lesions; every index must lie in `[0, n)`.
        k: Expected lesions per treatment (default: `combos.shape[1]`).

    Returns:
        Int64 array `[C, k]`, each row sorted ascending (row order kept).

    Raises:
        ComboError: for a wrong shape or k, a non-integer entry, an index out of range,
            a lesion repeated within a row, or the same treatment in two rows.
    """
    arr = np.asarray(combos)
    if arr.ndim != 2:
        raise ComboError(f"combinations must be a 2-D array [C, k], got shape {arr.shape}")
    if k is not None and arr.shape[1] != k:
        raise ComboError(f"combinations have {arr.shape[1]} lesions per row, expected k={k}")
    _check_nk(n, arr.shape[1])
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise ComboError("combinations must hold integer lesion indices")
    arr = arr.astype(np.int64)
    seen: dict[tuple[int, ...], int] = {}
    for r, row in enumerate(arr):
        _check_row(row.tolist(), n, f"row {r}")
        key = tuple(sorted(row.tolist()))
        if key in seen:
            raise ComboError(f"row {r} repeats the treatment of row {seen[key]}: {list(key)}")
        seen[key] = r
    return np.sort(arr, axis=1)


def _check_row(row: list[int], n: int, where: str) -> None:
    bad = [i for i in row if not 0 <= i < n]
    if bad:
        raise ComboError(f"{where}: lesion index {bad[0]} out of range [0, {n})")
    if len(set(row)) != len(row):
        dup = next(i for i in row if row.count(i) > 1)
        raise ComboError(f"{where}: lesion {dup} appears more than once in {row}")


def combination_weights(combos: np.ndarray, n: int, *, weight: float = 1.0) -> np.ndarray:
    """The weight matrix of a set of treatments.

    Arguments:
        combos: Int array `[C, k]` of lesion indices (validated).
        n: Number of lesions.
        weight: Value given to treated lesions (1 = fully treated; a fraction
            interpolates between untreated and treated).

    Returns:
        Float64 array `[C, n]`: `weight` at the treated lesions, 0 elsewhere.

    Raises:
        ComboError: for invalid combinations (see
            [`validate_combos`][cte_jax.treatment.combos.validate_combos]).
    """
    arr = validate_combos(combos, n)
    w = np.zeros((arr.shape[0], n), dtype=np.float64)
    np.put_along_axis(w, arr, float(weight), axis=1)
    return w


def weights_to_combos(weights: np.ndarray) -> np.ndarray | None:
    """Recover lesion indices from a 0/1 weight matrix.

    Arguments:
        weights: Array `[C, n]`.

    Returns:
        Int64 array `[C, k]` of the indices with weight 1, sorted, when every entry is
        0 or 1 and every row treats the same number k of lesions; otherwise `None`
        (fractional or ragged weights have no fixed-width index form).
    """
    w = np.asarray(weights)
    if w.ndim != 2:
        return None
    if not np.all((w == 0) | (w == 1)):
        return None
    counts = (w == 1).sum(axis=1)
    if w.shape[0] == 0 or np.any(counts != counts[0]):
        return None if w.shape[0] else np.zeros((0, 0), dtype=np.int64)
    _, cols = np.nonzero(w == 1)
    return cols.reshape(w.shape[0], int(counts[0])).astype(np.int64)


def combo_header(k: int) -> list[str]:
    """Column names `lesion_1 … lesion_k` of a combinations CSV."""
    return [f"lesion_{j + 1}" for j in range(k)]


def write_combos_csv(path: str | os.PathLike, combos: np.ndarray, n: int) -> Path:
    """Write treatments as a CSV, one treatment per row (atomically).

    The file has a header `lesion_1,…,lesion_k` and one row of 0-based lesion indices
    per treatment.

    Arguments:
        path: Output file.
        combos: Int array `[C, k]` (validated against `n`).
        n: Number of lesions.

    Returns:
        The path written.

    Raises:
        ComboError: for invalid combinations.
    """
    arr = validate_combos(combos, n)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(combo_header(arr.shape[1]))
    writer.writerows(arr.tolist())
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue().encode())
    return path


def read_combos_csv(path: str | os.PathLike, n: int, k: int | None = None) -> np.ndarray:
    """Read a combinations CSV.

    One treatment per row, as comma-separated 0-based lesion indices. A header row
    (any non-numeric first row, e.g. `lesion_1,lesion_2,lesion_3`) is optional; blank
    lines and lines starting with `#` are skipped. Rows are sorted within themselves;
    their order is kept.

    Arguments:
        path: CSV file.
        n: Number of lesions of the scenario (indices must lie in `[0, n)`).
        k: Expected lesions per treatment (default: the width of the first row).

    Returns:
        Int64 array `[C, k]`.

    Raises:
        ComboError: naming the file and line, for a missing or empty file, a
            non-integer entry, a row of the wrong width (≠ k), an index out of range,
            a lesion repeated in a row, or a treatment repeated across rows.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ComboError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ComboError(f"{p}: cannot read ({exc})") from None
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        rows.append((lineno, [t.strip() for t in next(csv.reader([line]))]))
    if rows and not all(_is_int_token(t) for t in rows[0][1]):
        header_line, header = rows.pop(0)
        if k is None:
            k = len(header)
        elif len(header) != k:
            raise ComboError(f"{p}:{header_line}: header has {len(header)} columns, expected k={k}")
    if not rows:
        raise ComboError(f"{p}: no treatments in file")
    if k is None:
        k = len(rows[0][1])
    _check_nk(n, k)
    out = np.empty((len(rows), k), dtype=np.int64)
    seen: dict[tuple[int, ...], int] = {}
    for r, (lineno, tokens) in enumerate(rows):
        where = f"{p}:{lineno}"
        if len(tokens) != k:
            raise ComboError(f"{where}: expected k={k} lesion indices, found {len(tokens)}")
        bad = [t for t in tokens if not _is_int_token(t)]
        if bad:
            raise ComboError(f"{where}: {bad[0]!r} is not an integer lesion index")
        row = [int(t) for t in tokens]
        _check_row(row, n, where)
        key = tuple(sorted(row))
        if key in seen:
            raise ComboError(f"{where}: repeats the treatment of line {seen[key]}: {list(key)}")
        seen[key] = lineno
        out[r] = key
    return out


def _is_int_token(token: str) -> bool:
    try:
        int(token)
    except ValueError:
        return False
    return True


@contextlib.contextmanager
def _temp_sibling(path: Path) -> Iterator[Path]:
    """A temporary file next to `path` (same filesystem), removed unless renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are ordinary files
    try:
        yield tmp
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically.

    The bytes go to a temporary sibling file, which is flushed to disk and then
    renamed onto `path` with `os.replace`; a reader never sees a partial file under the
    final name, and on any error the temporary file is removed.

    Arguments:
        path: Final file name.
        data: File contents.
    """
    path = Path(path)
    with _temp_sibling(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
