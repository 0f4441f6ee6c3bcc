"""Reader for the openBF YAML case layout (SI units), converted to cgs.

The layout (used by the Boileau et al. 2015 benchmark cases in
`../shared/data/boileau2015/`): a `blood` block (`rho` kg/m³, `mu` Pa·s), a
`network` list of vessels with `label`, `sn`/`tn` (source/target node ids), `L`
(m), `R0` (m), `E` (Pa), `h0` (m), optional `gamma_profile` (velocity-profile
parameter γ of the friction term 2(γ+2)πμu) and, on outlet vessels, a three-element
Windkessel `R1`, `R2` (Pa·s/m³) and `Cc` (m³/Pa); and an `inlet_file` with two
columns t (s), Q (m³/s) over one cycle, both ends included.

The benchmark's wall law P = P_ext + β(√A − √A0) with β = (4/3)√π E h0 / A0 is eq. 7
with Eh/r0 = E h0 / R0, which is what [`OpenBFCase.ehr`][cte_jax.io.OpenBFCase] holds.
openBF reads R0 as the radius at P = P_ext = 0 (build the model with p0 = 0). The
benchmark cases' published walls are instead given at the diastolic pressure; the
YAML's R0 is their zero-pressure radius and its h0 is rounded (docs/solver.md,
"Boileau et al. 2015").

Unit factors (SI → cgs): length ×100, pressure ×10 (Pa → dyn/cm²), density ×1e-3,
viscosity ×10, flow ×1e6 (m³/s → ml/s), resistance ×1e-5 (Pa·s/m³ → dyn·s/cm⁵),
compliance ×1e5 (m³/Pa → cm⁵/dyn).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import yaml

from ..inflow import Inflow, InflowError
from ..network import Network, NetworkError
from ._errors import ReaderError, numeric_rows, parse_float, read_text

M_TO_CM = 100.0
PA_TO_CGS = 10.0
KG_M3_TO_G_CM3 = 1e-3
PAS_TO_POISE = 10.0
M3S_TO_MLS = 1e6
RES_SI_TO_CGS = 1e-5
COMP_SI_TO_CGS = 1e5
DEFAULT_GAMMA_PROFILE = 9.0


@dataclasses.dataclass(frozen=True)
class OpenBFVessel:
    """Per-vessel data of an openBF case in cgs units.

    Attributes:
        label: The YAML label.
        E: Young's modulus (dyn/cm²).
        h0: Wall thickness (cm).
        gamma_profile: Velocity-profile parameter γ.
        windkessel: (R1, R2, C) in (dyn·s/cm⁵, dyn·s/cm⁵, cm⁵/dyn) on outlets, else None.
    """

    label: str
    E: float
    h0: float
    gamma_profile: float
    windkessel: tuple[float, float, float] | None


@dataclasses.dataclass(frozen=True)
class OpenBFCase:
    """An openBF case converted to cgs.

    Attributes:
        name: `project_name` of the file.
        network: The validated network (labels = YAML labels).
        vessels: Per-vessel [`OpenBFVessel`][cte_jax.io.OpenBFVessel] records.
        ehr: Eh/r0 = E h0 / R0 per vessel (dyn/cm²), shape [V].
        rho: Blood density (g/cm³).
        mu: Blood viscosity (g cm⁻¹ s⁻¹).
        gamma_profile: γ per vessel, shape [V].
        windkessel: Terminal vessel index → (R1, R2, C) in cgs.
        inflow: Inlet flow waveform (ml/s).
        path: The YAML file read.
    """

    name: str
    network: Network
    vessels: tuple[OpenBFVessel, ...]
    ehr: np.ndarray
    rho: float
    mu: float
    gamma_profile: np.ndarray
    windkessel: dict[int, tuple[float, float, float]]
    inflow: Inflow
    path: Path


def _number(entry: dict, key: str, where: str, *, positive: bool = True) -> float:
    if key not in entry:
        raise ReaderError(f"{where}: missing required key {key!r}")
    val = entry[key]
    if isinstance(val, bool) or not isinstance(val, int | float | str):
        raise ReaderError(f"{where}: {key} = {val!r} is not a number")
    x = parse_float(str(val), f"{where}: {key}")
    if positive and x <= 0:
        raise ReaderError(f"{where}: {key} = {x} must be positive")
    return x


def read_openbf(
    path: str | os.PathLike, *, inlet_file: str | os.PathLike | None = None
) -> OpenBFCase:
    """Read an openBF YAML case.

    Arguments:
        path: The `.yaml` file.
        inlet_file: Override for the inlet flow file (default: the YAML's
            `inlet_file`, relative to the YAML's directory).

    Returns:
        The case in cgs units.

    Raises:
        ReaderError: for invalid YAML, missing keys, non-numeric or non-positive
            values, a tapered vessel, an outlet without Windkessel parameters, or a
            malformed inlet file.
        NetworkError: for inconsistent connectivity (two vessels feeding one node's
            daughter, cycles, several inlets, more than three daughters).
    """
    p = Path(path)
    try:
        doc = yaml.safe_load(read_text(p))
    except yaml.YAMLError as exc:
        raise ReaderError(f"{p}: invalid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise ReaderError(f"{p}: expected a mapping at the top level")
    entries = doc.get("network")
    if not isinstance(entries, list) or not entries:
        raise ReaderError(f"{p}: 'network' must be a non-empty list of vessels")
    blood = doc.get("blood", {})
    if not isinstance(blood, dict):
        raise ReaderError(f"{p}: 'blood' must be a mapping")
    rho = _number(blood, "rho", f"{p}: blood") * KG_M3_TO_G_CM3
    mu = _number(blood, "mu", f"{p}: blood") * PAS_TO_POISE

    labels, sn, tn, length, radius, vessels = [], [], [], [], [], []
    for i, e in enumerate(entries):
        where = f"{p}: network[{i}]"
        if not isinstance(e, dict):
            raise ReaderError(f"{where}: expected a mapping, got {type(e).__name__}")
        label = str(e.get("label", f"vessel_{i}"))
        where = f"{where} ({label})"
        for key in ("sn", "tn"):
            if key not in e:
                raise ReaderError(f"{where}: missing required key {key!r}")
            if isinstance(e[key], bool) or not isinstance(e[key], int):
                raise ReaderError(f"{where}: {key} = {e[key]!r} must be an integer node id")
        if e["sn"] == e["tn"]:
            raise ReaderError(f"{where}: sn and tn are the same node {e['sn']}")
        if "R0" in e:
            r0 = _number(e, "R0", where)
        elif "Rp" in e and "Rd" in e:
            rp, rd = _number(e, "Rp", where), _number(e, "Rd", where)
            if abs(rp - rd) > 1e-12 * max(rp, rd):
                raise ReaderError(f"{where}: tapered vessel (Rp ≠ Rd); only untapered supported")
            r0 = rp
        else:
            raise ReaderError(f"{where}: missing required key 'R0'")
        L = _number(e, "L", where)
        E = _number(e, "E", where)
        h0 = _number(e, "h0", where)
        gamma = (
            _number(e, "gamma_profile", where) if "gamma_profile" in e else DEFAULT_GAMMA_PROFILE
        )
        wk = None
        if any(k in e for k in ("R1", "R2", "Cc")):
            wk = (
                _number(e, "R1", where) * RES_SI_TO_CGS,
                _number(e, "R2", where) * RES_SI_TO_CGS,
                _number(e, "Cc", where) * COMP_SI_TO_CGS,
            )
        labels.append(label)
        sn.append(e["sn"])
        tn.append(e["tn"])
        length.append(L * M_TO_CM)
        radius.append(r0 * M_TO_CM)
        vessels.append(OpenBFVessel(label, E * PA_TO_CGS, h0 * M_TO_CM, gamma, wk))
    if len(set(labels)) != len(labels):
        dup = next(x for x in labels if labels.count(x) > 1)
        raise ReaderError(f"{p}: vessel label {dup!r} is used twice")
    by_target: dict[int, int] = {}
    for v, t in enumerate(tn):
        if t in by_target:
            raise NetworkError(
                f"{p}: vessels {labels[by_target[t]]!r} and {labels[v]!r} both end at node {t}; "
                "converging vessels are not supported"
            )
        by_target[t] = v
    daughters = [[u for u in range(len(sn)) if sn[u] == tn[v]] for v in range(len(sn))]
    try:
        network = Network.build(length, radius, daughters, labels=labels)
    except NetworkError as exc:
        raise NetworkError(f"{p}: {exc}") from None
    windkessel = {}
    for v in network.terminals:
        if vessels[v].windkessel is None:
            raise ReaderError(
                f"{p}: outlet vessel {labels[v]!r} has no Windkessel parameters (R1, R2, Cc)"
            )
        windkessel[v] = vessels[v].windkessel
    for v, rec in enumerate(vessels):
        if rec.windkessel is not None and v not in windkessel:
            raise ReaderError(
                f"{p}: vessel {labels[v]!r} has Windkessel parameters but is not an outlet"
            )
    inlet = inlet_file if inlet_file is not None else doc.get("inlet_file")
    if inlet is None:
        raise ReaderError(f"{p}: missing 'inlet_file'")
    inlet_path = Path(inlet) if inlet_file is not None else p.parent / str(inlet)
    rows = numeric_rows(inlet_path, 2)
    data = np.array(
        [[parse_float(t, f"{inlet_path}:{ln}") for t in tok] for tok, ln in rows], dtype=np.float64
    ).reshape(-1, 2)
    try:
        inflow = Inflow.from_time_series(data[:, 0], data[:, 1] * M3S_TO_MLS)
    except InflowError as exc:
        raise ReaderError(f"{inlet_path}: {exc}") from None
    ehr = np.array([rec.E * rec.h0 / r for rec, r in zip(vessels, radius)])
    return OpenBFCase(
        name=str(doc.get("project_name", p.stem)),
        network=network,
        vessels=tuple(vessels),
        ehr=ehr,
        rho=rho,
        mu=mu,
        gamma_profile=np.array([rec.gamma_profile for rec in vessels]),
        windkessel=windkessel,
        inflow=inflow,
        path=p,
    )
