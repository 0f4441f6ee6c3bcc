"""Every public symbol is in the API reference (the strict docs build renders them)."""

from __future__ import annotations

import re
from pathlib import Path
from types import ModuleType

import pytest

import cte_jax
import cte_jax.analysis
import cte_jax.io
import cte_jax.treatment

DOCS = Path(__file__).resolve().parents[1] / "docs"


def directives() -> set[str]:
    out = set()
    for md in DOCS.glob("*.md"):
        out |= set(re.findall(r"^::: ([\w.]+)", md.read_text(), flags=re.M))
    return out


@pytest.mark.parametrize("module", [cte_jax, cte_jax.io, cte_jax.analysis, cte_jax.treatment], ids=lambda m: m.__name__)
def test_public_symbols_documented(module):
    documented = directives()
    missing = []
    for name in module.__all__:
        obj = getattr(module, name)
        if name.startswith("__"):
            continue
        full = f"{module.__name__}.{name}"
        home = obj.__name__ if isinstance(obj, ModuleType) else getattr(obj, "__module__", "")
        by_leaf = any(d.endswith(f".{name}") for d in documented)
        if full not in documented and home not in documented and not by_leaf:
            missing.append(full)
    assert not missing, f"public symbols without an API entry in docs/: {missing}"


@pytest.mark.slow  # three compilations, about a minute on 2 cores; CI runs it
def test_readme_python_example_runs_and_its_numbers_hold(capsys):
    """The README's Python example, executed as written; the printed values must agree
    with the comments beside them and the gradient with a central difference."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = re.search(r"## In Python\n\n```python\n(.*?)```", readme, re.S).group(1)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    out = capsys.readouterr().out
    mpap08 = float(re.search(r"mPAP at severity 0.8: ([0-9.]+)", out).group(1))
    grad08 = float(re.search(r"d mPAP / d severity: ([0-9.]+)", out).group(1))
    assert abs(mpap08 - 31.0) < 0.05 and abs(grad08 - 20.4) < 0.05, out
    import jax

    f = jax.jit(ns["mpap"])
    fd = (float(f(0.8 + 1e-4)) - float(f(0.8 - 1e-4))) / 2e-4
    assert abs(grad08 - fd) < 1e-4 * abs(fd), (grad08, fd)
