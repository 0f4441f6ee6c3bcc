"""Export a network and its per-vessel results to VTK (via meshio) and CSV.

Host-side I/O (numpy), outside jitted code. Every vessel becomes a polyline of
2-point VTK line cells along its centreline (or the straight segment between its
3D end points when the network has no centrelines); each vessel owns its points,
so the points of a junction are repeated once per vessel. meshio writes this as a
VTK unstructured grid of `VTK_LINE` cells (`.vtu` XML or legacy `.vtk`), which
ParaView treats like PolyData lines.

Data on the mesh:

- cell data `vessel` (index) and `terminal` (0/1) on every segment, plus any
  per-vessel array [V] (repeated on the vessel's segments);
- point data `s` (normalised arc length 0…1 along the vessel), plus any
  per-location array [3, V] (inlet, mid, outlet), interpolated linearly in arc
  length between x/L = 0, ½, 1 (or the given fractions).

Units at this edge: coordinates in cm (or scaled), pressure in mmHg (inputs are
cgs, converted here; the convention's print offset is *not* added), flow in
ml/s, area in cm², wall shear stress in dyn/cm². Files are written to a
temporary name in the same folder and renamed, so a failed export leaves no
partial file.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .analysis.shear import wall_shear_stress
from .network import Network, NetworkError
from .units import MMHG

LOCATION_NAMES = ("inlet", "mid", "outlet")


def _atomic_target(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(path.suffixes) or ".tmp"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def network_lines(
    network: Network, *, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Polyline geometry of a network.

    Arguments:
        network: A network with centrelines or 3D end points.
        scale: Factor applied to the coordinates (cm → output units, e.g. 10 for mm).

    Returns:
        (points [M, 3], segments [S, 2] (point indices), point_vessel [M],
        point_s [M] (normalised arc length 0…1 within the vessel), segment_vessel [S]).

    Raises:
        NetworkError: if the network has neither centrelines nor end points.
    """
    if network.centerlines is not None:
        lines = [np.asarray(c, dtype=np.float64) for c in network.centerlines]
    elif network.proximal is not None and network.distal is not None:
        prox, dist = np.asarray(network.proximal), np.asarray(network.distal)
        lines = [np.stack([prox[v], dist[v]]) for v in range(network.n_vessels)]
    else:
        raise NetworkError(
            "the network has no 3D geometry to export; attach centrelines or end points "
            "(cte_jax.io.attach_centerlines)"
        )
    points, segs, pv, ps, sv = [], [], [], [], []
    start = 0
    for v, line in enumerate(lines):
        n = line.shape[0]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        s = arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, n)
        points.append(line * scale)
        pv.append(np.full(n, v))
        ps.append(s)
        idx = start + np.arange(n)
        segs.append(np.stack([idx[:-1], idx[1:]], axis=1))
        sv.append(np.full(n - 1, v))
        start += n
    return (
        np.concatenate(points),
        np.concatenate(segs).astype(np.int64),
        np.concatenate(pv).astype(np.int64),
        np.concatenate(ps),
        np.concatenate(sv).astype(np.int64),
    )


def _interp_locations(
    values: np.ndarray, point_vessel: np.ndarray, point_s: np.ndarray, fractions: np.ndarray
) -> np.ndarray:
    """Interpolate [3, V] location values to the points, piecewise linear in s."""
    v = values[:, point_vessel]  # [3, M]
    f0, f1, f2 = fractions
    w_lo = np.clip((point_s - f0) / (f1 - f0), 0.0, 1.0)
    w_hi = np.clip((point_s - f1) / (f2 - f1), 0.0, 1.0)
    return np.where(point_s <= f1, v[0] + w_lo * (v[1] - v[0]), v[1] + w_hi * (v[2] - v[1]))


def _mesh(
    network: Network,
    cell_data: Mapping[str, np.ndarray] | None,
    point_data: Mapping[str, np.ndarray] | None,
    scale: float,
    location_fractions: Sequence[float],
):
    import meshio

    points, segs, pv, ps, sv = network_lines(network, scale=scale)
    V = network.n_vessels
    term = np.zeros(V, dtype=np.int64)
    term[np.asarray(network.terminals, dtype=np.int64)] = 1
    cd: dict[str, list[np.ndarray]] = {"vessel": [sv], "terminal": [term[sv]]}
    for name, arr in (cell_data or {}).items():
        a = np.asarray(arr)
        if a.shape[0] != V:
            raise ValueError(f"cell data {name!r} has leading size {a.shape[0]}, expected {V}")
        cd[name] = [a[sv]]
    pd: dict[str, np.ndarray] = {"s": ps}
    fr = np.asarray(location_fractions, dtype=np.float64)
    for name, arr in (point_data or {}).items():
        a = np.asarray(arr, dtype=np.float64)
        if a.shape == (points.shape[0],):
            pd[name] = a
        elif a.shape == (3, V):
            pd[name] = _interp_locations(a, pv, ps, fr)
        else:
            raise ValueError(
                f"point data {name!r} must be [3, {V}] (inlet, mid, outlet) or "
                f"[{points.shape[0]}] (per point), got {a.shape}"
            )
    return meshio.Mesh(points, [("line", segs)], point_data=pd, cell_data=cd)


def write_vtk(
    path: str | os.PathLike,
    network: Network,
    *,
    cell_data: Mapping[str, np.ndarray] | None = None,
    point_data: Mapping[str, np.ndarray] | None = None,
    scale: float = 1.0,
    location_fractions: Sequence[float] = (0.0, 0.5, 1.0),
    binary: bool = True,
) -> Path:
    """Write the network as VTK lines with data (meshio; `.vtu` or legacy `.vtk`).

    Arguments:
        path: Output file; the extension picks the format (`.vtu`, `.vtk`, …).
        network: A network with 3D geometry.
        cell_data: Per-vessel arrays [V] (any units; name them).
        point_data: Per-location arrays [3, V] (inlet, mid, outlet), interpolated
            along each vessel, or per-point arrays [M].
        scale: Coordinate factor (cm → output units).
        location_fractions: x/L of the three locations (the reference's mid-point is
            at N//2·h, not exactly L/2; pass its fraction for exactness).
        binary: Binary (True) or ASCII data.

    Returns:
        The written path.

    Raises:
        NetworkError: for a network without 3D geometry.
        ValueError: for data of the wrong shape.
    """
    import meshio

    out = Path(path)
    mesh = _mesh(network, cell_data, point_data, scale, location_fractions)
    tmp = _atomic_target(out)
    try:
        meshio.write(tmp, mesh, binary=binary)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def _waveform_fields(
    p: np.ndarray, q: np.ndarray, area: np.ndarray, wss: np.ndarray | None
) -> dict[str, np.ndarray]:
    fields = {"p_mmHg": p / MMHG, "q_mls": q, "A_cm2": area}
    fields["wss_dyn_cm2"] = np.asarray(wall_shear_stress(q, area)) if wss is None else wss
    return fields


def _check_waveforms(network: Network, *arrays: np.ndarray) -> None:
    shape = arrays[0].shape
    if len(shape) != 3 or shape[1] != 3 or shape[2] != network.n_vessels:
        raise ValueError(
            f"waveforms must be [time, 3, {network.n_vessels}] (inlet, mid, outlet), got {shape}"
        )
    for a in arrays[1:]:
        if a.shape != shape:
            raise ValueError(f"waveform shapes differ: {shape} and {a.shape}")


def write_vtk_series(
    directory: str | os.PathLike,
    network: Network,
    times: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    area: np.ndarray,
    *,
    wss: np.ndarray | None = None,
    stride: int = 1,
    prefix: str = "network",
    scale: float = 1.0,
    location_fractions: Sequence[float] = (0.0, 0.5, 1.0),
) -> Path:
    """Write per-vessel time series as one `.vtu` per time sample plus a `.vtu.series` index.

    Each file carries point data `p_mmHg`, `q_mls`, `A_cm2`, `wss_dyn_cm2` (eq. 6)
    interpolated from the three locations. ParaView opens `<prefix>.vtu.series` as
    one time-dependent data set.

    Arguments:
        directory: Output folder (created).
        network: A network with 3D geometry.
        times: Sample times (s), [T].
        p: Pressure (dyn/cm²), [T, 3, V].
        q: Flow (cm³/s), [T, 3, V].
        area: Area (cm²), [T, 3, V].
        wss: Wall shear stress (dyn/cm²), [T, 3, V]; default eq. 6 from q, A.
        stride: Write every `stride`-th sample.
        prefix: File name prefix.
        scale: Coordinate factor.
        location_fractions: x/L of the three locations.

    Returns:
        Path of the `.vtu.series` file.

    Raises:
        ValueError: for waveforms of the wrong shape.
    """
    p, q, area = (np.asarray(x, dtype=np.float64) for x in (p, q, area))
    _check_waveforms(network, p, q, area)
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (p.shape[0],):
        raise ValueError(f"times must be [{p.shape[0]}], got {t.shape}")
    fields = _waveform_fields(p, q, area, None if wss is None else np.asarray(wss))
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for k in range(0, p.shape[0], max(1, int(stride))):
        name = f"{prefix}_{k:05d}.vtu"
        write_vtk(
            out / name,
            network,
            point_data={f: v[k] for f, v in fields.items()},
            scale=scale,
            location_fractions=location_fractions,
        )
        files.append({"name": name, "time": float(t[k])})
    index = out / f"{prefix}.vtu.series"
    tmp = _atomic_target(index)
    tmp.write_text(json.dumps({"file-series-version": "1.0", "files": files}, indent=1))
    os.replace(tmp, index)
    return index


def write_waveforms_csv(
    path: str | os.PathLike,
    network: Network,
    times: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    area: np.ndarray,
    *,
    wss: np.ndarray | None = None,
    stride: int = 1,
) -> Path:
    """Write per-vessel time series as a long CSV table.

    Columns: `t_s, vessel, label, location, p_mmHg, q_mls, A_cm2, wss_dyn_cm2`, one
    row per (time, vessel, location).

    Arguments:
        path: Output file.
        network: The network (for labels and the vessel count).
        times: Sample times (s), [T].
        p: Pressure (dyn/cm²), [T, 3, V].
        q: Flow (cm³/s), [T, 3, V].
        area: Area (cm²), [T, 3, V].
        wss: Wall shear stress (dyn/cm²); default eq. 6.
        stride: Write every `stride`-th sample.

    Returns:
        The written path.

    Raises:
        ValueError: for waveforms of the wrong shape.
    """
    p, q, area = (np.asarray(x, dtype=np.float64) for x in (p, q, area))
    _check_waveforms(network, p, q, area)
    t = np.asarray(times, dtype=np.float64)
    fields = _waveform_fields(p, q, area, None if wss is None else np.asarray(wss))
    labels = network.topology.labels
    out = Path(path)
    tmp = _atomic_target(out)
    try:
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t_s", "vessel", "label", "location", *fields])
            cols = list(fields.values())
            for k in range(0, p.shape[0], max(1, int(stride))):
                for v in range(network.n_vessels):
                    for loc in range(3):
                        w.writerow(
                            [repr(float(t[k])), v, labels[v], LOCATION_NAMES[loc]]
                            + [repr(float(c[k, loc, v])) for c in cols]
                        )
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def write_vessel_csv(
    path: str | os.PathLike, network: Network, columns: Mapping[str, np.ndarray]
) -> Path:
    """Write a per-vessel table: `vessel, label, terminal, length_cm, radius_cm, <columns>`.

    Arguments:
        path: Output file.
        network: The network.
        columns: Name → per-vessel array [V] (name the unit in the column name).

    Returns:
        The written path.

    Raises:
        ValueError: for a column that is not [V].
    """
    V = network.n_vessels
    cols = {k: np.asarray(v) for k, v in columns.items()}
    for k, v in cols.items():
        if v.shape != (V,):
            raise ValueError(f"column {k!r} must be [{V}], got {v.shape}")
    term = set(network.terminals)
    L, r = np.asarray(network.length), np.asarray(network.radius)
    out = Path(path)
    tmp = _atomic_target(out)
    try:
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["vessel", "label", "terminal", "length_cm", "radius_cm", *cols])
            for v in range(V):
                w.writerow(
                    [
                        v,
                        network.topology.labels[v],
                        int(v in term),
                        repr(float(L[v])),
                        repr(float(r[v])),
                    ]
                    + [repr(c[v].item()) for c in cols.values()]
                )
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out
