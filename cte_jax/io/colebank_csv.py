"""Readers for the CT-frame CSV files of the Colebank 2021 data set (mm → cm).

- `centerlines.csv`: `vessel_0based, point_index, x_mm, y_mm, z_mm, r_mm`, point 0 at
  the vessel's proximal end (the solver's x = 0).
- `lung_points.csv`: `x_mm, y_mm, z_mm` lung tissue points in the same frame.

Both are returned in cm, the unit used everywhere inside cte_jax.
"""

from __future__ import annotations

import csv
import io
import os
import warnings
from pathlib import Path

import numpy as np

from ..network import Network, NetworkError
from ._errors import ReaderError, parse_float, parse_int, read_text

MM_TO_CM = 0.1
CENTERLINE_COLUMNS = ("vessel_0based", "point_index", "x_mm", "y_mm", "z_mm", "r_mm")
LUNG_COLUMNS = ("x_mm", "y_mm", "z_mm")


def _table(path: Path, columns: tuple[str, ...]) -> list[tuple[list[str], int]]:
    lines = read_text(path).splitlines()
    if not lines:
        raise ReaderError(f"{path}: empty file")
    header = [h.strip() for h in next(csv.reader([lines[0]]))]
    if tuple(header) != columns:
        raise ReaderError(f"{path}:1: expected header {','.join(columns)}, found {lines[0]!r}")
    rows = []
    for lineno, row in enumerate(csv.reader(lines[1:]), start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(columns):
            raise ReaderError(f"{path}:{lineno}: expected {len(columns)} columns, found {len(row)}")
        rows.append(([c.strip() for c in row], lineno))
    if not rows:
        raise ReaderError(f"{path}: no data rows")
    return rows


def _fast_numeric(path: Path, columns: tuple[str, ...]) -> np.ndarray | None:
    """The table as a float array by numpy's C parser, or None to take the checked path.

    Valid files (the common case) parse ~20× faster than row by row; anything the fast
    parser does not accept as a clean, finite table (or that a reader's own checks
    reject) goes through `_table`, which names the offending line.
    """
    text = read_text(path)
    head, _, body = text.partition("\n")
    if tuple(h.strip() for h in next(csv.reader([head]), [])) != columns:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": checked path
            arr = np.loadtxt(io.StringIO(body), delimiter=",", dtype=np.float64, ndmin=2,
                             comments=None)
    except ValueError:
        return None
    if arr.shape[0] == 0 or arr.shape[1] != len(columns) or not np.all(np.isfinite(arr)):
        return None
    return arr


def _centerlines_fast(p: Path) -> dict[int, tuple[np.ndarray, np.ndarray]] | None:
    arr = _fast_numeric(p, CENTERLINE_COLUMNS)
    if arr is None:
        return None
    v, k, r = arr[:, 0], arr[:, 1], arr[:, 5]
    if np.any(v != np.floor(v)) or np.any(k != np.floor(k)) or np.any(v < 0) or np.any(r < 0):
        return None
    # rows of one vessel are contiguous and numbered 0, 1, 2, … (else: checked path)
    start = np.r_[True, v[1:] != v[:-1]]
    if np.any(k[start] != 0) or np.any(k[~start] != k[np.flatnonzero(~start) - 1] + 1):
        return None
    ids = v[start].astype(np.int64)
    if np.unique(ids).size != ids.size:
        return None
    bounds = np.r_[np.flatnonzero(start), v.size]
    if np.any(np.diff(bounds) < 2):
        return None
    out = {int(i): (arr[a:b, 2:5] * MM_TO_CM, arr[a:b, 5] * MM_TO_CM)
           for i, a, b in zip(ids, bounds[:-1], bounds[1:])}
    return dict(sorted(out.items()))


def read_centerlines(path: str | os.PathLike) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Read `centerlines.csv`.

    Returns:
        Vessel index → (points [n, 3] in cm, radii [n] in cm), proximal first.

    Raises:
        ReaderError: for a wrong header, non-numeric or non-finite values, negative
            radii, point indices that are not 0, 1, 2, … per vessel, or a vessel with a
            single point.
    """
    p = Path(path)
    fast = _centerlines_fast(p)
    if fast is not None:
        return fast
    data: dict[int, list[tuple[int, float, float, float, float]]] = {}
    for row, lineno in _table(p, CENTERLINE_COLUMNS):
        where = f"{p}:{lineno}"
        v, k = parse_int(row[0], where), parse_int(row[1], where)
        if v < 0:
            raise ReaderError(f"{where}: negative vessel id {v}")
        x, y, z, r = (parse_float(c, where) for c in row[2:])
        if r < 0:
            raise ReaderError(f"{where}: negative radius {r} mm for vessel {v}")
        pts = data.setdefault(v, [])
        if k != len(pts):
            raise ReaderError(
                f"{where}: vessel {v} point_index {k}, expected {len(pts)} (points must be "
                "listed in order from 0)"
            )
        pts.append((k, x, y, z, r))
    out = {}
    for v, pts in data.items():
        if len(pts) < 2:
            raise ReaderError(f"{p}: vessel {v} has a single centreline point")
        arr = np.asarray(pts, dtype=np.float64)
        out[v] = (arr[:, 1:4] * MM_TO_CM, arr[:, 4] * MM_TO_CM)
    return dict(sorted(out.items()))


def read_lung_points(path: str | os.PathLike) -> np.ndarray:
    """Read `lung_points.csv` and return the tissue points in cm, shape [n, 3].

    Raises:
        ReaderError: for a wrong header or non-numeric / non-finite values.
    """
    p = Path(path)
    fast = _fast_numeric(p, LUNG_COLUMNS)
    if fast is not None:
        return fast * MM_TO_CM
    rows = _table(p, LUNG_COLUMNS)
    return (
        np.asarray(
            [[parse_float(c, f"{p}:{ln}") for c in row] for row, ln in rows], dtype=np.float64
        )
        * MM_TO_CM
    )


def attach_centerlines(
    network: Network, centerlines: dict[int, tuple[np.ndarray, np.ndarray]]
) -> Network:
    """Return `network` with 3D end points and centrelines from `read_centerlines`.

    Vessel `i` of the network takes the centreline stored under index `i`.

    Raises:
        NetworkError: if a vessel has no centreline, or the mapping names vessels the
            network does not have.
    """
    n = network.n_vessels
    extra = sorted(set(centerlines) - set(range(n)))
    if extra:
        raise NetworkError(
            f"centrelines given for vessel {extra[0]}, not in the {n}-vessel network"
        )
    missing = sorted(set(range(n)) - set(centerlines))
    if missing:
        raise NetworkError(f"vessel {missing[0]} has no centreline")
    lines = [centerlines[v][0] for v in range(n)]
    topo = network.topology
    return Network.build(
        np.asarray(network.length),
        np.asarray(network.radius),
        topo.daughters,
        terminals=topo.terminals,
        labels=topo.labels,
        points_per_cm=topo.points_per_cm,
        proximal=np.stack([c[0] for c in lines]),
        distal=np.stack([c[-1] for c in lines]),
        centerlines=lines,
    )
