"""The text input format of the authors' reference solver (Colebank et al. 2021).

A case directory holds (see `../shared/data/colebank2021/README.md`):

- `Dimensions.txt`: one row per vessel, `L r_top r_bottom` (cm). Vessels are
  untapered (r_top = r_bottom); a tapered vessel is rejected.
- `connectivity.txt`: one row per junction, `parent d1 d2 d3`, 0-based ids; 0 in
  d2/d3 means absent (vessel 0 is the inlet, never a daughter); d3 = −1 marks a ring
  lesion at the parent's outlet; a row `p p+1 0 0` is the 1-to-1 joint between the
  two halves of a webbed vessel.
- `terminal_vessels.txt`: the 0-based terminal ids.
- optional `Sten.txt` (ring lesions: `vessel severity length_cm`), `Screen.txt`
  (web lesions: `vessel K_perm length_cm`), `stiff.txt` (`vessel r_min alpha beta`),
  `pars.txt` (the solver's 18 parameters on one line).

Vessel labels of the resulting [`Network`][cte_jax.Network] are the 0-based ids.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from ..network import Network, NetworkError
from ._errors import ReaderError, numeric_rows, parse_float, parse_int, read_text

PARAMETER_NAMES: tuple[str, ...] = (
    "f1", "f2", "f3", "fs1", "fs2", "fs3", "alpha", "beta", "lrr", "rm", "Z0",
    "tot_stiff", "tot_ves", "tot_term", "tot_sten", "tot_screen", "num_pts", "Zc_flag",
)  # fmt: skip
"""Names of the 18 values in `pars.txt`, in order (k^la, k^sa, α, β, l_rr, r_min, Z_trm, counts…)."""

TAPER_TOLERANCE = 1e-12


@dataclasses.dataclass(frozen=True)
class RingLesionRecord:
    """A row of `Sten.txt`: ring lesion at the outlet of `vessel`.

    Attributes:
        vessel: 0-based vessel index.
        severity: Area reduction 1 − A_s/A_p, in [0, 1).
        length: Lesion length L_s (cm).
    """

    vessel: int
    severity: float
    length: float


@dataclasses.dataclass(frozen=True)
class WebLesionRecord:
    """A row of `Screen.txt`: web lesion in `vessel` (the first half of a split vessel).

    Attributes:
        vessel: 0-based vessel index.
        k_perm: Permeability K_perm (cm²), positive.
        length: Lesion length L_w (cm).
    """

    vessel: int
    k_perm: float
    length: float


@dataclasses.dataclass(frozen=True)
class StiffRecord:
    """A row of `stiff.txt`: a vessel downstream of a lesion with its tree parameters.

    Attributes:
        vessel: 0-based vessel index.
        r_min: Minimum radius of its structured tree (cm).
        alpha, beta: Radius scaling factors of its structured tree.
    """

    vessel: int
    r_min: float
    alpha: float
    beta: float


@dataclasses.dataclass(frozen=True)
class ReferenceInputs:
    """Everything in a reference case directory.

    Attributes:
        network: The validated network (labels = 0-based ids).
        ring_junctions: Parents whose connectivity row carries the ring marker d3 = −1.
        ring_lesions, web_lesions, stiff: Rows of `Sten.txt`, `Screen.txt`, `stiff.txt`.
        parameters: `pars.txt` as a name → value mapping (empty when absent).
        path: The directory read.
    """

    network: Network
    ring_junctions: tuple[int, ...] = ()
    ring_lesions: tuple[RingLesionRecord, ...] = ()
    web_lesions: tuple[WebLesionRecord, ...] = ()
    stiff: tuple[StiffRecord, ...] = ()
    parameters: dict[str, float] = dataclasses.field(default_factory=dict)
    path: Path | None = None


def _read_dimensions(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = numeric_rows(path, 3)
    if not rows:
        raise ReaderError(f"{path}: no vessels (the file is empty)")
    length, radius = [], []
    for tokens, lineno in rows:
        where = f"{path}:{lineno}"
        L, r_top, r_bot = (parse_float(t, where) for t in tokens)
        vessel = len(length)
        if L <= 0:
            raise ReaderError(f"{where}: vessel {vessel} has non-positive length {L} cm")
        if r_top <= 0 or r_bot <= 0:
            raise ReaderError(
                f"{where}: vessel {vessel} has non-positive radius ({r_top}, {r_bot}) cm"
            )
        if abs(r_top - r_bot) > TAPER_TOLERANCE * max(r_top, r_bot):
            raise ReaderError(
                f"{where}: vessel {vessel} is tapered (r_top {r_top} ≠ r_bottom {r_bot} cm); "
                "cte_jax models untapered vessels only"
            )
        length.append(L)
        radius.append(r_top)
    return np.asarray(length), np.asarray(radius)


def _read_connectivity(path: Path, n: int) -> tuple[list[list[int]], tuple[int, ...]]:
    daughters: list[list[int]] = [[] for _ in range(n)]
    seen: dict[int, int] = {}
    ring: list[int] = []
    for tokens, lineno in numeric_rows(path, 4):
        where = f"{path}:{lineno}"
        p, d1, d2, d3 = (parse_int(t, where) for t in tokens)
        if not 0 <= p < n:
            raise ReaderError(f"{where}: parent vessel {p} is outside 0..{n - 1}")
        if p in seen:
            raise ReaderError(f"{where}: vessel {p} already has a junction row (line {seen[p]})")
        seen[p] = lineno
        if d3 == -1:
            ring.append(p)
            d3 = 0
        ds = [d for d in (d1, d2, d3) if d != 0]
        if not ds:
            raise ReaderError(f"{where}: junction row of vessel {p} lists no daughters")
        for d in ds:
            if not 0 < d < n:
                raise ReaderError(f"{where}: daughter vessel {d} is outside 1..{n - 1}")
        if d1 == 0:
            raise ReaderError(f"{where}: first daughter of vessel {p} is 0 (absent)")
        if ring and ring[-1] == p and len(ds) != 2:
            raise ReaderError(f"{where}: ring-lesion marker on vessel {p} needs two daughters")
        daughters[p] = ds
    return daughters, tuple(ring)


def _read_terminals(path: Path) -> list[int]:
    tokens = read_text(path).replace(",", " ").split()
    if not tokens:
        raise ReaderError(f"{path}: no terminal vessels listed")
    return [parse_int(t, f"{path}") for t in tokens]


def read_reference_network(path: str | os.PathLike) -> Network:
    """Read only the network of a reference case directory.

    Raises:
        ReaderError: for a missing or malformed file.
        NetworkError: for an inconsistent network, naming the vessel.
    """
    return read_reference_inputs(path).network


def read_reference_inputs(path: str | os.PathLike) -> ReferenceInputs:
    """Read a reference case directory (network, lesions, parameters).

    Arguments:
        path: Directory containing `Dimensions.txt`, `connectivity.txt`,
            `terminal_vessels.txt` and optionally `Sten.txt`, `Screen.txt`,
            `stiff.txt`, `pars.txt`.

    Returns:
        The parsed [`ReferenceInputs`][cte_jax.io.ReferenceInputs].

    Raises:
        ReaderError: for a missing or malformed file (names the file and line), lesion
            rows naming a missing vessel, a ring lesion without the connectivity marker,
            or parameter counts that disagree with the files.
        NetworkError: for an inconsistent network (cycles, two parents, unreachable
            vessels, terminal list mismatch, more than three daughters).
    """
    d = Path(path)
    if not d.is_dir():
        raise ReaderError(f"{d}: not a directory (expected a reference case directory)")
    length, radius = _read_dimensions(d / "Dimensions.txt")
    n = length.size
    daughters, ring = _read_connectivity(d / "connectivity.txt", n)
    terminals = _read_terminals(d / "terminal_vessels.txt")
    try:
        network = Network.build(length, radius, daughters, terminals=terminals)
    except NetworkError as exc:
        raise NetworkError(f"{d}: {exc}") from None

    def optional_rows(name: str, ncols: int) -> list[tuple[list[str], int]]:
        f = d / name
        return numeric_rows(f, ncols) if f.exists() else []

    def vessel_of(tok: str, where: str) -> int:
        v = parse_int(tok, where)
        if not 0 <= v < n:
            raise ReaderError(f"{where}: vessel {v} is not in the network (0..{n - 1})")
        return v

    rings = []
    for tokens, lineno in optional_rows("Sten.txt", 3):
        where = f"{d / 'Sten.txt'}:{lineno}"
        v = vessel_of(tokens[0], where)
        sev, ls = parse_float(tokens[1], where), parse_float(tokens[2], where)
        if not 0.0 <= sev < 1.0:
            raise ReaderError(f"{where}: ring severity {sev} of vessel {v} is outside [0, 1)")
        if ls <= 0 or ls >= length[v]:
            raise ReaderError(
                f"{where}: ring length {ls} cm of vessel {v} must lie in (0, L = {length[v]})"
            )
        if v not in ring:
            raise ReaderError(
                f"{where}: ring lesion on vessel {v} but its connectivity row lacks the "
                "d3 = -1 ring marker"
            )
        rings.append(RingLesionRecord(v, sev, ls))
    webs = []
    for tokens, lineno in optional_rows("Screen.txt", 3):
        where = f"{d / 'Screen.txt'}:{lineno}"
        v = vessel_of(tokens[0], where)
        kp, lw = parse_float(tokens[1], where), parse_float(tokens[2], where)
        if kp <= 0:
            raise ReaderError(f"{where}: web permeability {kp} of vessel {v} must be positive")
        if lw <= 0:
            raise ReaderError(f"{where}: web length {lw} cm of vessel {v} must be positive")
        if network.topology.daughters[v] != (v + 1,):
            raise ReaderError(
                f"{where}: web lesion on vessel {v} needs the 1-to-1 joint row "
                f"'{v} {v + 1} 0 0' in connectivity.txt"
            )
        webs.append(WebLesionRecord(v, kp, lw))
    stiff = []
    for tokens, lineno in optional_rows("stiff.txt", 4):
        where = f"{d / 'stiff.txt'}:{lineno}"
        v = vessel_of(tokens[0], where)
        rm, a, b = (parse_float(t, where) for t in tokens[1:])
        stiff.append(StiffRecord(v, rm, a, b))
    params: dict[str, float] = {}
    pars = d / "pars.txt"
    if pars.exists():
        tokens = read_text(pars).split()
        if len(tokens) != len(PARAMETER_NAMES):
            raise ReaderError(
                f"{pars}: expected {len(PARAMETER_NAMES)} parameters, found {len(tokens)}"
            )
        params = {k: parse_float(t, f"{pars}") for k, t in zip(PARAMETER_NAMES, tokens)}
        checks = {
            "tot_ves": n,
            "tot_term": len(network.terminals),
            "tot_sten": len(rings),
            "tot_screen": len(webs),
            "tot_stiff": len(stiff),
        }
        for key, actual in checks.items():
            if int(params[key]) != actual:
                raise ReaderError(f"{pars}: {key} = {int(params[key])} but the files give {actual}")
    return ReferenceInputs(
        network=network,
        ring_junctions=ring,
        ring_lesions=tuple(rings),
        web_lesions=tuple(webs),
        stiff=tuple(stiff),
        parameters=params,
        path=d,
    )


def write_reference_inputs(
    network: Network,
    path: str | os.PathLike,
    *,
    ring_junctions: tuple[int, ...] = (),
) -> Path:
    """Write a network in the reference text format (round trip of the reader).

    Writes `Dimensions.txt`, `connectivity.txt` and `terminal_vessels.txt` into
    `path` (created if needed); numbers are written with full precision so that
    reading back gives identical arrays. Vessel order is the network's index order.

    Arguments:
        network: The network to write.
        path: Target directory.
        ring_junctions: Parents to mark with the ring-lesion flag d3 = −1.

    Returns:
        The directory written.

    Raises:
        NetworkError: if the root is not vessel 0 (the format's inlet), or a ring
            marker is requested on a junction that is not a bifurcation.
    """
    topo = network.topology
    if topo.root != 0:
        raise NetworkError("the reference format requires the inlet to be vessel 0")
    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    L = np.asarray(network.length, dtype=np.float64)
    r = np.asarray(network.radius, dtype=np.float64)
    (d / "Dimensions.txt").write_text(
        "".join(f"{float(a)!r}\t{float(b)!r}\t{float(b)!r}\n" for a, b in zip(L, r))
    )
    lines = []
    for p, ds in topo.junctions:
        row = list(ds) + [0] * (3 - len(ds))
        if p in ring_junctions:
            if len(ds) != 2:
                raise NetworkError(f"ring marker on vessel {p}, which is not a bifurcation")
            row[2] = -1
        lines.append("\t".join(str(x) for x in [p, *row]) + "\n")
    (d / "connectivity.txt").write_text("".join(lines))
    (d / "terminal_vessels.txt").write_text("\t".join(str(t) for t in topo.terminals) + "\n")
    return d
