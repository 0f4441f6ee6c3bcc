"""Readers and writers for network and case files.

- [`read_reference_inputs`][cte_jax.io.read_reference_inputs] /
  [`write_reference_inputs`][cte_jax.io.write_reference_inputs]: the text format of
  the authors' reference solver (`Dimensions.txt`, `connectivity.txt`,
  `terminal_vessels.txt`, optional lesion and parameter files).
- [`read_openbf`][cte_jax.io.read_openbf]: the openBF YAML layout (SI → cgs).
- [`read_centerlines`][cte_jax.io.read_centerlines],
  [`read_lung_points`][cte_jax.io.read_lung_points],
  [`attach_centerlines`][cte_jax.io.attach_centerlines]: the CT-frame CSV files of the
  Colebank 2021 data set (mm → cm).

Every reader raises [`ReaderError`][cte_jax.io.ReaderError] (a `ValueError`) with the
file and line of the problem; network inconsistencies raise
[`NetworkError`][cte_jax.NetworkError] naming the vessel.
"""

from ._errors import ReaderError
from .colebank_csv import attach_centerlines, read_centerlines, read_lung_points
from .dispatch import read_network
from .openbf import OpenBFCase, OpenBFVessel, read_openbf
from .reference_text import (
    PARAMETER_NAMES,
    ReferenceInputs,
    RingLesionRecord,
    StiffRecord,
    WebLesionRecord,
    read_reference_inputs,
    read_reference_network,
    write_reference_inputs,
)

__all__ = [
    "PARAMETER_NAMES",
    "OpenBFCase",
    "OpenBFVessel",
    "ReaderError",
    "ReferenceInputs",
    "RingLesionRecord",
    "StiffRecord",
    "WebLesionRecord",
    "attach_centerlines",
    "read_centerlines",
    "read_lung_points",
    "read_network",
    "read_openbf",
    "read_reference_inputs",
    "read_reference_network",
    "write_reference_inputs",
]
