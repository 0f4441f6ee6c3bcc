"""Readers for the CT-frame CSV files of the Colebank 2021 data set (mm → cm).

- `centerlines.csv`: `vessel_0based, point_index, x_mm, y_mm, z_mm, r_mm`, point 0 at
  the vessel's proximal end (the solver's x = 0).
- `lung_points.csv`: `x_mm, y_mm, z_mm` lung tissue points in the same frame.

Both are returned in cm, the unit used everywhere inside cte_jax.
"""

from __future__ import annotations

import csv
import os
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
