"""Every example notebook (jupytext percent-format `examples/*.py`) runs top to bottom.

Each runs as a script at reduced size (`CTE_JAX_EXAMPLE_SIZE=small`: coarse Δt, few
periods, small batches) with its figures written to a temporary directory; any error
fails the test. The notebooks assert their own results where they have one.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("[0-9][0-9]_*.py"))
# Reverse-mode compiles through the solver take minutes on a 2-core machine: these
# notebooks run in the slow suite.
SLOW = {"04_gradients_and_selection", "05_inference"}


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW else p for p in EXAMPLES],
    ids=lambda p: p.stem,
)
def test_example_runs_at_small_size(path, tmp_path):
    env = dict(os.environ, CTE_JAX_EXAMPLE_SIZE="small", CTE_JAX_EXAMPLE_OUT=str(tmp_path),
               MPLBACKEND="Agg")  # fmt: skip
    proc = subprocess.run([sys.executable, str(path)], env=env, capture_output=True,
                          text=True, timeout=1800, check=False, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert any(tmp_path.iterdir()) or "figures" not in path.read_text()
