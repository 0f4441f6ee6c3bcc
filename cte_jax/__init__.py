"""cte_jax: differentiable, batched pulmonary hemodynamics in JAX.

A JAX implementation of the multiscale CTEPH model of Colebank et al. (2021),
"A multiscale model of vascular function in chronic thromboembolic pulmonary
hypertension", Am. J. Physiol. Heart Circ. Physiol. 321: H318–H338.

Importing cte_jax enables float64 in JAX (`jax_enable_x64`): the physics is run
in double precision.
"""

from __future__ import annotations

import os as _os
import sys as _sys

if _sys.argv and _os.path.basename(_sys.argv[0]) in ("cte-jax", "cte-jax.exe"):
    # The command line: Ctrl-C while the package imports (seconds) ends with one line,
    # not an import traceback; nothing has been written yet. `cte_jax.cli.main` puts
    # Python's own handler back before any work starts.
    import signal as _signal

    def _interrupted_while_starting(signum, frame):  # noqa: ARG001
        _sys.stderr.write("cte-jax: interrupted while starting; nothing was written\n")
        _sys.stderr.flush()
        _os._exit(130)

    _signal.signal(_signal.SIGINT, _interrupted_while_starting)
    _signal.signal(_signal.SIGTERM, _interrupted_while_starting)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from . import (  # noqa: E402
    analysis,
    case_model,
    default_case,
    export,
    junctions,
    lesions,
    outlets,
    scenarios,
    treatment,
    tree,
    units,
    wall,
)
from .case_model import (  # noqa: E402
    CaseModel,
    cteph_a,
    cteph_b,
    cteph_c,
    cteph_d,
    normotensive,
    scenario,
)
from .conventions import (  # noqa: E402
    COLEBANK2021,
    CONSISTENT,
    CONVENTIONS,
    Convention,
    get_convention,
)
from .default_case import default_lungs, default_network  # noqa: E402
from .inflow import Inflow, InflowError, parametric_inflow, read_inflow  # noqa: E402
from .model import Model, reference_model, tree_outlet  # noqa: E402
from .network import Network, NetworkError, Topology  # noqa: E402
from .outlets import Outlet, Resistance, TreeConvolution, TreePoles, Windkessel  # noqa: E402
from .solver import (  # noqa: E402
    Solution,
    SolverSettings,
    SolverState,
    Stats,
    Status,
    check_model,
    simulate,
    simulate_stepwise,
)
from .tree import StructuredTree, admittance_kernel, root_impedance  # noqa: E402
from .wall import StiffnessLaw  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "COLEBANK2021",
    "CONSISTENT",
    "CaseModel",
    "CONVENTIONS",
    "Convention",
    "Inflow",
    "InflowError",
    "Model",
    "Network",
    "NetworkError",
    "Outlet",
    "Resistance",
    "Solution",
    "SolverSettings",
    "SolverState",
    "Stats",
    "Status",
    "StiffnessLaw",
    "StructuredTree",
    "Topology",
    "TreeConvolution",
    "TreePoles",
    "Windkessel",
    "__version__",
    "admittance_kernel",
    "analysis",
    "case_model",
    "check_model",
    "cteph_a",
    "cteph_b",
    "cteph_c",
    "cteph_d",
    "default_case",
    "default_lungs",
    "default_network",
    "export",
    "get_convention",
    "junctions",
    "lesions",
    "normotensive",
    "outlets",
    "parametric_inflow",
    "read_inflow",
    "reference_model",
    "root_impedance",
    "scenario",
    "scenarios",
    "simulate",
    "simulate_stepwise",
    "treatment",
    "tree",
    "tree_outlet",
    "units",
    "wall",
]
