# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Quickstart: the built-in network, one simulation, the standard figures
#
# cte_jax ships its own case: a generated 197-vessel pulmonary arterial network
# (100 terminals, each with a structured-tree outlet) inside two lung volumes, and a
# parametric MPA inflow. This notebook simulates it normotensive and with CTEPH
# lesions (case a: 9 ring + 11 web lesions), and draws pressure/flow/WSS (Fig. 4
# style) and wave intensity (Fig. 8 style).
#
# Size switch: `CTE_JAX_EXAMPLE_SIZE=small` runs a coarse time step and at most two
# periods (what the test suite does); the default is the reference Δt = T/16384 and
# the periodic convergence loop. Figures go to `CTE_JAX_EXAMPLE_OUT` (default
# `examples/_out/`).

# %%
import os
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import cte_jax
from cte_jax.analysis.shear import wall_shear_stress
from cte_jax.analysis.wia import solution_wia
from cte_jax.plots_analysis import plot_pressure_flow_wss, plot_wia

SMALL = os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") == "small"
OUT = Path(os.environ.get("CTE_JAX_EXAMPLE_OUT", Path(__file__).parent / "_out"
                          if "__file__" in globals() else "_out"))
OUT.mkdir(parents=True, exist_ok=True)
STEPS = 8192 if SMALL else 16384
settings = cte_jax.SolverSettings(steps_per_period=STEPS, max_periods=2 if SMALL else 20)

# %% [markdown]
# ## Two scenarios on the built-in network
# `normotensive()` and `cteph_a()` return a `CaseModel`: the model to simulate plus
# the bookkeeping that maps results back to the base network and reports FFR.

# %%
runs = {}
for name, make in (("normotensive", cte_jax.normotensive), ("case a", cte_jax.cteph_a)):
    cm = make(steps_per_period=STEPS)
    sol = jax.jit(lambda m: cte_jax.simulate(m, settings=settings))(cm.model)
    assert int(sol.status) == 0, cte_jax.Status(int(sol.status))
    runs[name] = (cm, sol)
    p = np.asarray(sol.p_mmhg())[:, 1, 0]
    print(f"{name:>12}: MPA {p.max():.1f}/{p.min():.1f} ({p.mean():.1f}) mmHg, "
          f"{int(sol.periods)} periods, converged {bool(sol.converged)}")

# %% [markdown]
# ## FFR of every lesion (eq. 14)

# %%
cm_a, sol_a = runs["case a"]
for row in cm_a.lesion_table(sol_a):
    print(f"lesion {row['index']:2d} {row['type']:>4} on vessel {row['vessel']:>4}: "
          f"FFR {row['ffr']:.3f}")

# %% [markdown]
# ## Pressure, flow and wall shear stress in the MPA, LPA and RPA (Fig. 4 style)

# %%
scen = {}
for name, (_cm, sol) in runs.items():
    mid = np.s_[:, 1, :3]  # mid-points of vessels 0 (MPA), 1, 2 (LPA, RPA)
    q, a = np.asarray(sol.q)[mid], np.asarray(sol.area)[mid]
    scen[name] = {"p": np.asarray(sol.p)[mid], "q": q, "wss": np.asarray(wall_shear_stress(q, a))}
t = np.asarray(runs["normotensive"][1].t)
fig = plot_pressure_flow_wss(t, scen, vessel_labels=["MPA", "LPA", "RPA"])
fig.savefig(OUT / "quickstart_pressure_flow_wss.png", dpi=100)
plt.close(fig)

# %% [markdown]
# ## Wave intensity (Fig. 8 style) and reflection coefficients (eq. 27)

# %%
for name, (cm, sol) in runs.items():
    m = cm.model
    waves = {v: solution_wia(sol, m.network.area0, m.ehr, vessel=i, convention=m.convention)
             for i, v in enumerate(("MPA", "LPA", "RPA"))}
    fig = plot_wia(t, waves)
    fig.savefig(OUT / f"quickstart_wia_{name.replace(' ', '_')}.png", dpi=100)
    plt.close(fig)
    r = {v: float(cte_jax.analysis.wia.reflection_coefficient(w, convention=m.convention))
         for v, w in waves.items()}
    print(name, "R:", {k: round(x, 3) for k, x in r.items()})

# %%
print("figures in", OUT, sorted(p.name for p in OUT.glob("quickstart_*.png")))
