"""Regression pin of the solver's output bits (issue 22 item 5: code that reads like the method).

The expected values below were produced by the *pre-refactor* commit 7790494 (before
`_make_step`, `solve_junctions` and `treatment/select.py` were split into named
steps) with exactly the runs of this file. They pin the refactor: splitting the
code into short functions must not change a single bit of the results. This is a
regression pin, not a physics check — the numbers are whatever that commit
computed; the physics is checked elsewhere (reference-match tests,
`test_solver.py`, `test_lesion_solver.py`).

Case d (Table 1: rings and webs, stiffened lesion vessels, remodelled downstream
bed) on a 7-vessel synthetic network with one ring lesion (LPA) and one web lesion
(RPA), so every junction kind of the scheme is exercised: a plain bifurcation, a
ring bifurcation and a web joint. Windkessel outlets (the solver's outlet coupling
— characteristic plus Newton on q = a p + b — is the same for every outlet kind;
building structured trees would cost more than this file's time budget). Under
the default (`consistent`: total-pressure junctions) and the `colebank2021`
(static-pressure junctions, reference loss factors) conventions. One period at
dt = T/2048, jitted (a different compiled form, e.g. eager dispatch, may differ in
the last bit, so the form is fixed here too).

XLA compiles for the host CPU, and the last bits of its float64 arithmetic depend on
the instructions it picks (AVX2 or AVX-512 loops): each pin is therefore one set of
values per CPU the pre-refactor commit was run on, and a run must match one of them
(matching another CPU's bits by accident is not a possibility). The second set was
produced on 2026-12-25 by commit 7790494 itself on an AVX-512 AMD EPYC (`git worktree
add … 7790494`, this file's runs with that tree on PYTHONPATH); the current code gives
the same bits there. On a CPU with no pin the test fails and says how to add one.

If a deliberate numerical change breaks this pin, regenerate the values with
`python tests/test_bit_identical.py` and say so in the commit message.
"""

from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax  # noqa: F401  (float64)
from cte_jax.case_model import case_model, mpa_mean_mmhg
from cte_jax.inflow import parametric_inflow
from cte_jax.network import Network
from cte_jax.outlets import Windkessel
from cte_jax.scenarios import Lesion, build_case
from cte_jax.solver import SolverSettings, simulate

STEPS = 2048
SETTINGS = SolverSettings(
    steps_per_period=STEPS, samples_per_period=64, block_samples=16, fixed_periods=1
)

# (mPAP hex, p[10, 0, root] hex, q[40, 2, 1] hex, sha256 of (p, q, area, final q, final A)),
# per CPU the pre-refactor commit ran on
EXPECTED = {
    "colebank2021": {
        "the CI machine (2026-12-22)": (
            "0x1.b8dd10dd358a4p+5",
            "0x1.b4646dc5da951p+16",
            "0x1.65a26104e53cbp+4",
            "14483c5e12bddd23630c9fd1fef1f576f70554fed6f153b215bc2804afd16ac0",
        ),
        "AVX-512 AMD EPYC (2026-12-25)": (
            "0x1.b8dd10dd3589ep+5",
            "0x1.b4646dc5da955p+16",
            "0x1.65a26104e55dep+4",
            "ad57e17ebd7147ff497ba8955bb9a7fe833534ac8f001ea65e798b7124599ed9",
        ),
    },
    "consistent": {
        "the CI machine (2026-12-22)": (
            "0x1.2e71ca5827128p+5",
            "0x1.665ab3a653cd9p+16",
            "0x1.4e700983645d3p+4",
            "9fc7e60049ffe50cc6e626048e14eb9f04b86a98b5d62eaa9f6e304c0f048af7",
        ),
        "AVX-512 AMD EPYC (2026-12-25)": (
            "0x1.2e71ca5827124p+5",
            "0x1.665ab3a653cddp+16",
            "0x1.4e70098364987p+4",
            "207db20ee8122b56d6e2e51979c74c135d41be90aaeda8792e8c9b3153051576",
        ),
    },
}


def _check_pinned(got: tuple[str, ...], pins: dict[str, tuple[str, ...]]) -> None:
    if got not in pins.values():
        pytest.fail(
            f"{got} matches no pinned set ({', '.join(pins)}): either the numerics changed "
            "or this CPU has no pin yet — run this file's fingerprint with commit 7790494 "
            "on PYTHONPATH (module docstring) and add its values if they equal these"
        )


def _case_d_model(convention: str):
    """MPA → (LPA, RPA) → 4 terminals; ring on the LPA, web on the RPA; case d."""
    daughters = [[1, 2], [3, 4], [5, 6]] + [[]] * 4
    length = [4.0, 3.0, 3.0] + [2.5] * 4
    radius = [1.4, 1.0, 1.0] + [0.6] * 4
    net = Network.build(length, radius, daughters, points_per_cm=2)
    case = build_case(net, "d", (Lesion("ring", 1, 0.9), Lesion("web", 2, 0.009)))
    nt = len(case.network.topology.terminals)
    rt = jnp.full(nt, 2.0e3)
    out = Windkessel(r1=0.1 * rt, r2=0.9 * rt, compliance=jnp.full(nt, 5e-5))
    return case_model(
        case, inflow=parametric_inflow(), steps_per_period=STEPS, convention=convention,
        outlet=out,
    ).model  # fmt: skip


def _fingerprint(convention: str) -> tuple[int, tuple[str, str, str, str]]:
    model = _case_d_model(convention)
    sol = jax.jit(lambda m: simulate(m, settings=SETTINGS))(model)
    h = hashlib.sha256()
    for x in (sol.p, sol.q, sol.area, sol.final_state.q, sol.final_state.area):
        h.update(np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes())
    root = model.network.topology.root
    return int(sol.status), (
        float(mpa_mean_mmhg(model, sol)).hex(),
        float(sol.p[10, 0, root]).hex(),
        float(sol.q[40, 2, 1]).hex(),
        h.hexdigest(),
    )


@pytest.mark.parametrize("convention", sorted(EXPECTED))
def test_case_d_bits_pinned(convention):
    status, got = _fingerprint(convention)
    assert status == 0
    _check_pinned(got, EXPECTED[convention])


# Slow variant: 15-vessel network (two rings, two webs), the fast structured-tree
# (pole–residue) outlets of the case, dt = T/4096, eager dispatch (not jitted).
EXPECTED_TREES = {
    "colebank2021": {
        "the CI machine (2026-12-22)": (
            "0x1.5a72bba6cf6c4p+5",
            "0x1.497341022299ep+16",
            "0x1.3df059e86add5p+3",
            "51cbaaee128b651a70f6797219608a914d8ce4e6cf7a179a5a348099f4152598",
        ),
        # the pole placement (vector fitting, OpenBLAS) lands elsewhere on this CPU:
        # mPAP differs in the fifth digit here, not only in the last bits
        "AVX-512 AMD EPYC (2026-12-25)": (
            "0x1.5a889006ed938p+5",
            "0x1.49773f4828728p+16",
            "0x1.3dfbb829187cep+3",
            "6406f130965bd7c2df95d3ea62124f1162a97889ebe9fd6f94fc75be96d998d1",
        ),
    },
    "consistent": {
        "the CI machine (2026-12-22)": (
            "0x1.0b3da35445460p+3",
            "0x1.b72e01870f3a5p+15",
            "0x1.b2369a9cec727p+1",
            "333b985cd23a1a6d15bf197d8c4999514823ac251e7090fb8fcb7edf6bad1211",
        ),
        "AVX-512 AMD EPYC (2026-12-25)": (
            "0x1.0afee3ccc5aaap+3",
            "0x1.b9bd6a55c63f3p+15",
            "0x1.b130f0cc55c68p+1",
            "51010cebb76387eb6ca16bd0614db647cb87012e2ce94f6c999124ae8765cc26",
        ),
    },
}


def _tree_fingerprint(convention: str) -> tuple[int, tuple[str, str, str, str]]:
    daughters = [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14]] + [[]] * 8
    length = [4.0, 3.0, 3.0] + [3.0] * 4 + [2.5] * 8
    radius = [1.4, 1.0, 1.0] + [0.7] * 4 + [0.45] * 8
    net = Network.build(length, radius, daughters, points_per_cm=2)
    lesions = (Lesion("ring", 1, 0.9), Lesion("ring", 3, 0.9), Lesion("web", 5, 0.009),
               Lesion("web", 14, 0.009))  # fmt: skip
    case = build_case(net, "d", lesions)
    model = case_model(case, inflow=parametric_inflow(), steps_per_period=4096,
                       convention=convention).model  # fmt: skip
    sol = simulate(model, settings=SETTINGS.replace(steps_per_period=4096))
    h = hashlib.sha256()
    for x in (sol.p, sol.q, sol.area, sol.final_state.q, sol.final_state.area):
        h.update(np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes())
    return int(sol.status), (
        float(mpa_mean_mmhg(model, sol)).hex(),
        float(sol.p[10, 0, 0]).hex(),
        float(sol.q[40, 2, 1]).hex(),
        h.hexdigest(),
    )


@pytest.mark.slow  # > 20 s on 2 cores (tree fitting, two compilations)
@pytest.mark.parametrize("convention", sorted(EXPECTED_TREES))
def test_case_d_tree_outlets_bits_pinned(convention):
    status, got = _tree_fingerprint(convention)
    assert status == 0
    _check_pinned(got, EXPECTED_TREES[convention])


if __name__ == "__main__":  # regenerate EXPECTED and EXPECTED_TREES
    for conv in sorted(EXPECTED):
        print(f"    {conv!r}: {_fingerprint(conv)[1]!r},")
    for conv in sorted(EXPECTED_TREES):
        print(f"    {conv!r}: {_tree_fingerprint(conv)[1]!r},  # trees")
