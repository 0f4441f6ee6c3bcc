"""Reader error type and small parsing helpers shared by the readers."""

from __future__ import annotations

import math
from pathlib import Path


class ReaderError(ValueError):
    """A malformed input file; the message names the file and, where known, the line."""


def read_text(path: Path) -> str:
    """Read a text file, turning OS and decoding errors into `ReaderError`."""
    try:
        return path.read_text()
    except FileNotFoundError:
        raise ReaderError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ReaderError(f"{path}: is a directory, expected a file") from None
    except UnicodeDecodeError:
        raise ReaderError(f"{path}: not a text file") from None
    except OSError as exc:
        raise ReaderError(f"{path}: cannot read ({exc.strerror})") from None


def parse_float(token: str, where: str) -> float:
    """Parse a finite float or raise `ReaderError` naming `where`."""
    try:
        x = float(token)
    except ValueError:
        raise ReaderError(f"{where}: {token!r} is not a number") from None
    if not math.isfinite(x):
        raise ReaderError(f"{where}: value {token!r} is not finite")
    return x


def parse_int(token: str, where: str) -> int:
    """Parse an integer (also written as an integral float, e.g. `3.0`)."""
    try:
        return int(token)
    except ValueError:
        pass
    x = parse_float(token, where)
    if x != int(x):
        raise ReaderError(f"{where}: {token!r} is not an integer")
    return int(x)


def numeric_rows(path: Path, ncols: int | tuple[int, ...]) -> list[tuple[list[str], int]]:
    """Split a whitespace-separated table into (tokens, line number) rows.

    Blank lines are skipped; every row must have one of the allowed column counts.
    """
    allowed = (ncols,) if isinstance(ncols, int) else ncols
    rows = []
    for lineno, line in enumerate(read_text(path).splitlines(), start=1):
        tokens = line.replace(",", " ").split()
        if not tokens:
            continue
        if len(tokens) not in allowed:
            want = " or ".join(str(a) for a in allowed)
            raise ReaderError(
                f"{path}:{lineno}: expected {want} columns, found {len(tokens)}: {line.strip()!r}"
            )
        rows.append((tokens, lineno))
    return rows
