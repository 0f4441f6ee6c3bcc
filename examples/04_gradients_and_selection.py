# %% [markdown]
# # Gradients and lesion selection
#
# Exact discrete gradients of mean MPA pressure, the MPA reflection coefficient and
# every lesion's FFR with respect to the lesion parameters, through a fixed-period
# run (reverse mode with the solver's checkpointing), and a gradient-based choice of
# lesions to treat (virtual BPA) compared with the exhaustive search.
#
# Size switch: `CTE_JAX_EXAMPLE_SIZE=small` (the tests) uses a 9-vessel synthetic
# network with 5 lesions, dt = T/8192 and 2 periods; the default (`full`) uses
# case d of the built-in network (20 lesions) at the reference dt = T/16384.

# %%
import itertools
import os
import time

import numpy as np

import cte_jax  # noqa: F401  (float64)
from cte_jax.case_model import case_model, scenario
from cte_jax.commands.select import objective_args, treatment_objective
from cte_jax.inflow import Inflow
from cte_jax.network import Network
from cte_jax.scenarios import Lesion, build_case
from cte_jax.sensitivity import SensitivityProblem, case_parameters
from cte_jax.solver import SolverSettings
from cte_jax.treatment.bpa import make_plan
from cte_jax.treatment.select import exhaustive_search, select_lesions

SMALL = os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") == "small"

# %% [markdown]
# ## The case

# %%
if SMALL:
    period = 0.85
    t = np.arange(128) * period / 128
    inflow = Inflow.from_samples(60.0 + 40.0 * np.sin(2 * np.pi * t / period) ** 3, period)
    net = Network.build([3.0, 2.5, 2.0, 1.5, 1.2, 1.0, 1.1, 1.3, 0.9],
                        [0.8, 0.55, 0.6, 0.3, 0.32, 0.28, 0.58, 0.4, 0.35],
                        [[1, 2], [3, 4, 5], [6], [], [], [], [7, 8], [], []], points_per_cm=4)
    lesions = (Lesion("ring", 0, 0.8), Lesion("ring", 6, 0.85), Lesion("web", 3, 0.01),
               Lesion("web", 4, 0.02), Lesion("web", 7, 0.008))
    steps, k = 8192, 2
    cm = case_model(build_case(net, "d", lesions), inflow=inflow, steps_per_period=steps)
    settings = SolverSettings(steps_per_period=steps, samples_per_period=32, block_samples=16,
                              fixed_periods=2)
else:
    steps, k = 16384, 3
    cm = scenario("d", steps_per_period=steps)
    settings = SolverSettings(steps_per_period=steps, samples_per_period=256, fixed_periods=6)
n = len(cm.case.lesions)
print(f"{cm.model.n_vessels} vessels, {n} lesions, dt = T/{steps}")

# %% [markdown]
# ## Sensitivities of mPAP, R_MPA and FFR to every lesion

# %%
ps = case_parameters(cm, ("severity", "k_perm"), steps_per_period=steps)
prob = SensitivityProblem(ps, settings)
res = prob.jacobian()
print(f"status {res.status}, Jacobian {res.jacobian.shape} in {res.wall_time_s:.1f} s")
print(f"{'parameter':>14} {'dmPAP/dθ':>12} {'(θ/mPAP)dmPAP/dθ':>18}")
for j, name in enumerate(ps.names):
    print(f"{name:>14} {res.jacobian[0, j]:12.4g} {res.normalised[0, j]:18.4g}")

# %% [markdown]
# ## Choosing lesions to treat: SCP vs exhaustive search
#
# J(w) = mPAP(w)/mPAP(0) of the treated model (BPA weights w, warm-started runs).

# %%
plan = make_plan(cm)
oargs, m0 = objective_args(plan, settings, {"mpap": 1.0})
t0 = time.perf_counter()
sel = select_lesions(treatment_objective, k, n, args=oargs)
print(f"selected {sel.indices}: J = {sel.objective:.5f}, {sel.n_objective_evals} simulations "
      f"+ {sel.n_gradient_evals} gradients ({time.perf_counter() - t0:.0f} s)")
for s in sel.trajectory:
    print(f"  SCP iteration {s.iteration}: J = {s.objective:.5f} (trial {s.trial_objective:.5f},"
          f" radius {s.radius:.3g}, accepted {s.accepted})")
if SMALL:
    exh = exhaustive_search(treatment_objective, k, n, args=oargs, batch_size=16)
    vals = np.array([c.objective for c in exh.candidates])
    rank = int(np.sum(vals < sel.objective - 1e-12)) + 1
    print(f"exhaustive optimum {exh.indices}: J = {exh.objective:.5f}; selection rank {rank} "
          f"of {len(vals)} (C({n},{k}) = {len(list(itertools.combinations(range(n), k)))})")
    assert rank == 1
