"""Shared fixtures: locate the third-party data in ../shared (never copied here)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

# The command line's persistent compilation cache (in the user's cache directory) stays
# off in tests, in-process and in the commands they start (which inherit this).
os.environ["CTE_JAX_NO_COMPILE_CACHE"] = "1"

import cte_jax  # noqa: E402, F401  (enables float64 before any test builds arrays)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
COLEBANK = SHARED / "data" / "colebank2021"
BOILEAU = SHARED / "data" / "boileau2015"
REFERENCE = SHARED / "reference"


def cli_cache_env(tmp_path: Path) -> dict[str, str]:
    """Environment for commands started as subprocesses with the command line's own
    persistent compilation cache on (as a user has it), in `tmp_path/xdg-cache`: a test
    that runs the same command several times then compiles it once (a small `bpa`:
    24 s cold, 10 s warm on 2 cores)."""
    env = {k: v for k, v in os.environ.items() if k != "CTE_JAX_NO_COMPILE_CACHE"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg-cache")
    return env


def require(path: Path) -> Path:
    """Skip the test (with the reason) when third-party data is not present."""
    if not path.exists():
        pytest.skip(f"third-party data not available: {path} (see README, 'Data')")
    return path


@pytest.fixture
def colebank_dir() -> Path:
    """The Colebank 2021 data set directory (skips when absent)."""
    return require(COLEBANK)


@pytest.fixture
def boileau_dir() -> Path:
    """The Boileau 2015 benchmark directory (skips when absent)."""
    return require(BOILEAU)


@pytest.fixture
def reference_dir() -> Path:
    """The reference solver outputs directory (skips when absent)."""
    return require(REFERENCE)


_PROGRESS = re.compile(r"^\[\s*[0-9.:]+( s)?\] cte-jax ")


def error_lines(err: str) -> list[str]:
    """The lines of a command's stderr that are not progress lines (`[  1.2 s] cte-jax …`)."""
    return [line for line in err.splitlines() if not _PROGRESS.match(line)]
