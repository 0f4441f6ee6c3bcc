"""Every example notebook (jupytext percent-format `examples/*.py`) runs top to bottom.

Each runs as a script at reduced size (`CTE_JAX_EXAMPLE_SIZE=small`: coarse Δt, few
periods, small batches) with its figures written to a temporary directory; any error
fails the test. The notebooks assert their own results where they have one (02: case a
against the authors' solver once converged, Fig. 2 monotonicity; 03: the batch of
treatments against one treated run; 06: every convention item switched = the
`colebank2021` result). A notebook that needs third-party data it cannot find prints
a line starting with `SKIP_MARKER` and exits 0: the test then skips with that line.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("[0-9][0-9]_*.py"))
SKIP_MARKER = "CTE_JAX_EXAMPLE_SKIP:"


def _run(path: Path, tmp_path: Path, **env_extra: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, CTE_JAX_EXAMPLE_SIZE="small", CTE_JAX_EXAMPLE_OUT=str(tmp_path),
               MPLBACKEND="Agg", **env_extra)  # fmt: skip
    return subprocess.run([sys.executable, str(path)], env=env, capture_output=True,
                          text=True, timeout=1800, check=False, cwd=tmp_path)  # fmt: skip


# Each takes 1.5–6 min on a 2-core machine (reverse-mode compiles in 04 and 05, ~15
# models in 06): the slow suite, which CI runs as its second command (.ci/run).
@pytest.mark.slow
@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_runs_at_small_size(path, tmp_path):
    proc = _run(path, tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    skip = [line for line in proc.stdout.splitlines() if line.startswith(SKIP_MARKER)]
    if skip:
        pytest.skip(skip[0][len(SKIP_MARKER):].strip())
    assert any(tmp_path.iterdir()) or "figures" not in path.read_text()


def test_reproduction_notebook_stops_cleanly_without_data(tmp_path):
    """02 without the third-party data: exit 0, the skip marker, nothing computed."""
    path = next(p for p in EXAMPLES if p.stem.startswith("02_"))
    out = tmp_path / "out"
    out.mkdir()
    proc = _run(path, out, CTE_JAX_SHARED=str(tmp_path / "no_such_dir"))
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert any(line.startswith(SKIP_MARKER) and "no_such_dir" in line
               for line in proc.stdout.splitlines()), proc.stdout  # fmt: skip
    assert not any(out.glob("colebank2021_*"))
