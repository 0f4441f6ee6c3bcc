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
