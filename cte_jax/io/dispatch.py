"""Read a network from a path, choosing the reader by what the path is."""

from __future__ import annotations

import os
from pathlib import Path

from ..network import Network
from ._errors import ReaderError
from .openbf import read_openbf
from .reference_text import read_reference_network


def read_network(path: str | os.PathLike) -> Network:
    """Read a network from a reference case directory or an openBF `.yaml` file.

    Raises:
        ReaderError: if the path does not exist or is neither kind; reader errors.
        NetworkError: for an inconsistent network.
    """
    p = Path(path)
    if p.is_dir():
        return read_reference_network(p)
    if p.suffix.lower() in (".yaml", ".yml"):
        return read_openbf(p).network
    if not p.exists():
        raise ReaderError(f"{p}: no such file or directory")
    raise ReaderError(
        f"{p}: not a network; give a reference case directory (Dimensions.txt, "
        "connectivity.txt, terminal_vessels.txt) or an openBF .yaml file"
    )
