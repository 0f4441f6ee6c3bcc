# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # The physically consistent convention against the reference's, item by item
#
# The authors' reference solver departs from the paper's printed equations in several
# places (DESIGN.md §3–5, §7). cte_jax keeps every such choice in one frozen
# [`Convention`](../docs/conventions.md) object: `CONSISTENT` (the default: the
# physically consistent reading) and `COLEBANK2021` (reproduces the reference solver's
# outputs). This notebook switches **one field at a time** from `CONSISTENT` to its
# `COLEBANK2021` value (`dataclasses.replace`) on the built-in 197-vessel network,
# normotensive and CTEPH case a (its 9 ring + 11 web lesions), and reports what each
# item changes in the mean/systolic/diastolic MPA pressure, the LPA flow fraction and
# the MPA reflection coefficient R_MPA (eq. 27), as a table and a bar figure; then the
# two full conventions side by side, and a check that switching every item gives the
# `colebank2021` result exactly (no code path depends on anything but the fields).
#
# Items that change only the analysis (print offset, WIA definition and differencing)
# reuse the consistent run's solution; items that change the outlet trees (harmonic
# time scale, leaf impedance, convolution warm-up) rebuild them; the others reuse the
# consistent model's outlet.
#
# **Size switch.** `CTE_JAX_EXAMPLE_SIZE=small` (the slow tests, ~1 min on 2 cores):
# a 15-vessel synthetic network (MPA → LPA/RPA → 4 → 8 terminals, three of notebook
# 07's small-size lesions), Δt = T/8192, two fixed periods (the differences are then
# those of the second period from rest, not of the periodic state), normotensive with
# every item and case a with the lesion item and the full conventions only — every
# code path of the full size on a network whose ~15 models compile in seconds (on the
# built-in network they took 6 min). `full` (default): the
# reference Δt = T/16384, the periodic convergence loop, every item on both scenarios,
# and the analysis-only items simulated too (checking that the solution is unchanged):
# an estimated 20–30 min on 2 cores. Figures go to `CTE_JAX_EXAMPLE_OUT` (default
# `examples/_out/`).

# %%
import dataclasses
import os
import time
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import cte_jax  # noqa: F401  (float64)
from cte_jax.analysis.wia import reflection_index
from cte_jax.case_model import case_model, default_lesions
from cte_jax.conventions import COLEBANK2021, CONSISTENT, Convention
from cte_jax.default_case import default_network
from cte_jax.inflow import parametric_inflow
from cte_jax.network import Network
from cte_jax.scenarios import Lesion, build_case
from cte_jax.solver import SolverSettings, Status, simulate
from cte_jax.units import MMHG

SMALL = os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") == "small"
HERE = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
OUT = Path(os.environ.get("CTE_JAX_EXAMPLE_OUT", HERE / "_out"))
OUT.mkdir(parents=True, exist_ok=True)
STEPS = 8192 if SMALL else 16384
settings = (SolverSettings(steps_per_period=STEPS, fixed_periods=2) if SMALL
            else SolverSettings(steps_per_period=STEPS))  # fmt: skip
T_START = time.perf_counter()

# %% [markdown]
# ## The items
# Every field of `Convention` but its name. Those on which the two conventions agree
# are listed and not run (switching them is a no-op by construction).

# %%
FIELDS = [f.name for f in dataclasses.fields(Convention) if f.name != "name"]
ITEMS = [f for f in FIELDS if getattr(CONSISTENT, f) != getattr(COLEBANK2021, f)]
for f in FIELDS:
    a, b = getattr(CONSISTENT, f), getattr(COLEBANK2021, f)
    print(f"{f:>22}: consistent {a!r:<28} colebank2021 {b!r}" if a != b else
          f"{f:>22}: {a!r} in both")  # fmt: skip
ANALYSIS_ONLY = {"pressure_offset_mmhg", "wia_definition", "wia_differencing"}
OUTLET = {"harmonic_time_scale", "leaf_impedance", "leaf_impedance_ac", "length_law",
          "viscosity_law", "convolution_warmup"}  # fmt: skip
LESION_ONLY = {"lesion_factors", "ring_shortening", "ring_length_rule", "lesion_half_step"}

# %% [markdown]
# ### What each differing item is, and why the reference does it
#
# - **`harmonic_time_scale`** (10 vs 1). The structured-tree input impedance Z(ω)
#   (paper appendix, eqs. 15–16 and 29A–39A) is sampled at the harmonics of the period
#   to build the outlet's admittance kernel y = IFFT(1/Z) (eqs. 17–18). The reference
#   non-dimensionalises time and evaluates harmonic j at ω_j = 2πj/8.5 s⁻¹ — the period of
#   its *scaled* time — while using it as harmonic j of the 0.85 s period (DESIGN.md §4
#   item 4): every tree is evaluated at frequencies ten times too low, so it looks
#   nearly resistive and its impulse response ten times slower.
# - **`leaf_impedance`** (`zterm_dc_only` vs `zterm`). The paper closes each tree with
#   Z(L, 0) = Z_trm (the capillary bed, a resistance). The reference applies Z_trm at
#   ω = 0 only and a leaf impedance of 0.01 at every ω ≠ 0 (item 3): the terminal bed
#   is resistive for the mean flow and almost a short circuit for the pulsatile part.
# - **`pressure_offset_mmhg`** (2.22605 vs 0). The reference's dynamics use p, but it
#   prints p + p0 with p0 = 2.22605 mmHg (item 6). Only the reported pressure changes
#   (and R in the reference WIA script, which starts its cumulative waves from the
#   printed pressure).
# - **`grid_length`** (`truncated` vs `exact`). The reference grids every vessel with
#   N = floor(8 L) intervals of the nominal h = 1/8 cm, so it simulates a vessel of
#   length N·h ≤ L (DESIGN.md §3); consistent: h = L/N, the full length L (and L
#   differentiable). Up to 1/8 cm shorter vessels: slightly lower resistance and
#   compliance.
# - **`convolution_warmup`** (True vs False). The outlet flow is the convolution
#   q^{n+1} = Δt Σ_m y_m p^{n+1−m} over one period (eq. 18). The reference switches its
#   history part on only after the first period (purely resistive before, item 5);
#   consistent: the full convolution from t = 0 with zero pressure history. The
#   periodic state is the same; the transient (and a fixed-period run) is not.
# - **`wia_definition`** (`reference_script` vs `eq27`). Wave intensity (eqs. 24–26)
#   needs the wave speed c, and R (eq. 27) is Σ backward / Σ forward compression. The
#   authors' script uses c = √(0.5 (Eh/r0) √(A/A0)) (no 1/ρ, no 4/3) and R = Σ P⁻/Σ P⁺
#   of the cumulative waves over the samples with δp⁺ > 0 (DESIGN.md §7); it reproduces
#   11 of the 15 Table 4 values. Consistent: c of the vessel's wall law (eq. 7) and
#   eq. 27 as its text reads.
# - **`wia_differencing`** (`open` vs `periodic`). The increments δp, δu of one period:
#   the script's MATLAB `diff` (n − 1 increments) against the periodic differences of a
#   periodic signal (n increments, wrap-around).
# - **`lesion_factors`** (`REFERENCE` vs `PHYSICAL`). The ring (Young–Tsai, eqs. 11–12)
#   and web (Darcy–Forchheimer, eq. 13) losses are written in cgs, but the reference
#   applies those coefficients to its scaled q, A, p: in physical units its linear terms
#   (viscous, Darcy) are 103.5× and its quadratic and inertial terms 10.35× the printed
#   formulas, and the web term is u² instead of |u|u (DESIGN.md §5). Its published
#   lesion results depend on it: this is the item that makes CTEPH severe.
# - **`junction_pressure`** (`static` vs `total`). The junction conditions (DESIGN.md
#   §3) make the pressure continuous from parent to daughters. The paper and the
#   reference use the static pressure p; consistent: the total pressure p + ½ρu² (the
#   dynamic part from the previous step's boundary velocities). Static-pressure
#   continuity is not energy-consistent — a junction that accelerates the flow creates
#   mechanical energy ½ρ(u_d² − u_p²) per unit volume — and on the reference network's
#   case b it feeds a growing quarter-wave mode in a fast terminal vessel.
#
# The fields both conventions share (`length_law` "qureshi2014", `viscosity_law`
# "pries1992", `ring_shortening`, `ring_length_rule` "severity_scaled",
# `lesion_half_step` "full_step", `leaf_impedance_ac`) are the reference's choices
# where they are also the physically sensible reading (see the `Convention` docstring:
# the printed eq. 2 and eqs. 21–22 are dimensionally inconsistent; the half-step lesion
# form is unstable).

# %% [markdown]
# ## One run per (scenario, convention)

# %%
if SMALL:
    d = [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14]] + [[]] * 8
    # lengths off the reference's 1/8-cm grid, so that `grid_length` changes something
    base = Network.build([4.05, 3.1, 2.95] + [3.0] * 4 + [2.55] * 8,
                         [1.4, 1.0, 1.0] + [0.7] * 4 + [0.45] * 8, d, points_per_cm=2)
    # (notebook 07's two more rings on the LPA and the RPA's right branch make the
    # reference's ×103 lesion losses too severe here for the junction Newton)
    lesions = (Lesion("ring", 3, 0.9), Lesion("web", 5, 0.009), Lesion("web", 14, 0.009))
else:
    base, lesions = default_network(), default_lesions()
inflow = parametric_inflow()
cases = {"normotensive": build_case(base, "normotensive", ()), "a": build_case(base, "a", lesions)}
run = jax.jit(lambda m: simulate(m, settings=settings))


def metrics(model, sol, conv: Convention) -> dict:
    """mPAP mean/sys/dia (mmHg, with conv's print offset), LPA split, R_MPA (conv's WIA)."""
    topo = model.network.topology
    root, lpa = topo.root, topo.daughters[topo.root][0]
    p = np.asarray(sol.p)[:, 1, root] / MMHG + conv.pressure_offset_mmhg
    q = np.asarray(sol.q_mean)[1]
    r = reflection_index(sol.p[:, 1, root], sol.q[:, 1, root], sol.area[:, 1, root],
                         model.network.area0[root], model.ehr[root], convention=conv,
                         rho=model.rho, p_offset=conv.pressure_offset_mmhg * MMHG)  # fmt: skip
    return {"mpa_mean": float(p.mean()), "mpa_sys": float(p.max()), "mpa_dia": float(p.min()),
            "lpa_split": float(q[lpa] / q[root]), "r_mpa": float(r)}  # fmt: skip


cache: dict = {}


def evaluate(name: str, conv: Convention, *, reuse_outlet: bool, reuse_solution: bool):
    """Metrics of scenario `name` under `conv` (reusing the consistent run where valid)."""
    t0 = time.perf_counter()
    if reuse_solution:  # analysis-only item: the consistent dynamics
        model, sol = cache[name, "consistent"]
    else:
        outlet = cache[name, "consistent"][0].outlet if reuse_outlet else None
        model = case_model(cases[name], inflow=inflow, steps_per_period=STEPS, convention=conv,
                           outlet=outlet).model  # fmt: skip
        sol = jax.block_until_ready(run(model))
        assert int(sol.status) == 0, (name, conv, Status(int(sol.status)))
    out = metrics(model, sol, conv)
    out["time_s"] = time.perf_counter() - t0
    return model, sol, out


results: dict = {}
for name in cases:
    for label, conv in (("consistent", CONSISTENT), ("colebank2021", COLEBANK2021)):
        model, sol, results[name, label] = evaluate(name, conv, reuse_outlet=False,
                                                    reuse_solution=False)  # fmt: skip
        cache[name, label] = (model, sol)
        print(f"{name:>12} {label:<13}: mPAP {results[name, label]['mpa_mean']:.3f} mmHg, "
              f"{int(sol.periods)} periods, {results[name, label]['time_s']:.0f} s")

# %% [markdown]
# ## One item at a time

# %%
items_run = {"normotensive": [f for f in ITEMS if f not in LESION_ONLY],
             "a": ITEMS if not SMALL else [f for f in ITEMS if f in LESION_ONLY | ANALYSIS_ONLY]}
# The two tree items also switched together (both change the outlet impedance, so
# their joint effect need not be the sum of the two).
PAIRS = {"harmonic+leaf (trees)": ("harmonic_time_scale", "leaf_impedance")}
for name, fields in items_run.items():
    for f in [*fields, *PAIRS]:
        group = PAIRS.get(f, (f,))
        conv = dataclasses.replace(CONSISTENT, name=f"consistent+{f}",
                                   **{g: getattr(COLEBANK2021, g) for g in group})  # fmt: skip
        reuse_sol = f in ANALYSIS_ONLY and SMALL
        model, sol, results[name, f] = evaluate(name, conv, reuse_outlet=not OUTLET & set(group),
                                                reuse_solution=reuse_sol)  # fmt: skip
        if f in ANALYSIS_ONLY and not reuse_sol:  # the dynamics must not have changed
            ref_sol = cache[name, "consistent"][1]
            np.testing.assert_array_equal(np.asarray(sol.p), np.asarray(ref_sol.p))
        print(f"{name:>12} +{f:<22} ({'analysis only' if reuse_sol else 'simulated'}, "
              f"{results[name, f]['time_s']:.0f} s)")

# %% [markdown]
# ## The table: change from the consistent run
# Δ = (consistent with that one item switched) − consistent; then the sum of the
# single-item changes, the two tree items switched together, and the full
# `colebank2021` change (its difference from the sum is the interaction of the items).
#
# At small size the runs are two periods from rest, not periodic states: the
# `convolution_warmup` row then shows the transient of a purely resistive first
# period; in a periodic state (full size) that item changes nothing but the number of
# periods to converge.

# %%
KEYS = (("mpa_mean", "ΔmPAP", "mmHg", 3), ("mpa_sys", "Δsys", "mmHg", 3),
        ("mpa_dia", "Δdia", "mmHg", 3), ("lpa_split", "ΔLPA split", "", 4),
        ("r_mpa", "ΔR_MPA", "", 4))  # fmt: skip
deltas: dict = {}
for name, fields in items_run.items():
    c0 = results[name, "consistent"]
    print(f"\n{name}: consistent mPAP {c0['mpa_mean']:.3f} "
          f"({c0['mpa_sys']:.2f}/{c0['mpa_dia']:.2f}) mmHg, LPA split {c0['lpa_split']:.4f}, "
          f"R_MPA {c0['r_mpa']:.4f}")  # fmt: skip
    print(f"  {'item':<24}" + "".join(f"{h:>12}" for _, h, _, _ in KEYS))
    for f in [*fields, "sum of items", *PAIRS, "colebank2021"]:
        if f == "sum of items":
            d = {k: sum(deltas[name, g][k] for g in fields) for k, *_ in KEYS}
        else:
            d = {k: results[name, f][k] - c0[k] for k, *_ in KEYS}
        deltas[name, f] = d
        print(f"  {f:<24}" + "".join(f"{d[k]:>12.{dg}f}" for k, _, _, dg in KEYS))
    skipped = [f for f in ITEMS if f not in fields]
    if skipped:
        print(f"  not run for {name}: {', '.join(skipped)}"
              + (" (no lesions)" if name == "normotensive" else " (small size)"))

# %% [markdown]
# ## The bar figure

# %%
fig, axes = plt.subplots(len(items_run), 3, figsize=(13, 3.6 * len(items_run)), squeeze=False)
for row, (name, fields) in enumerate(items_run.items()):
    labels = [*fields, *PAIRS, "colebank2021"]
    y = np.arange(len(labels))
    for col, key in enumerate(("mpa_mean", "lpa_split", "r_mpa")):
        ax = axes[row, col]
        vals = [deltas[name, f][key] for f in labels]
        ax.barh(y, vals, color=["tab:blue"] * len(fields) + ["tab:purple"] * len(PAIRS)
                + ["tab:red"])  # fmt: skip
        ax.axvline(0, color="k", lw=0.6)
        ax.set_yticks(y, labels if col == 0 else [""] * len(labels), fontsize="small")
        ax.invert_yaxis()
        unit = {"mpa_mean": "ΔmPAP (mmHg)", "lpa_split": "ΔLPA flow fraction",
                "r_mpa": "ΔR_MPA"}[key]  # fmt: skip
        ax.set_xlabel(unit)
        # LPA-split changes can be ~1e-4: an offset/scientific axis keeps the ticks legible.
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-2, 3))
        ax.xaxis.set_major_locator(plt.MaxNLocator(5))
        ax.set_title(f"{name}: {unit}", fontsize="medium")
fig.tight_layout()
fig.savefig(OUT / "conventions_items.png", dpi=100)
plt.close(fig)

# %% [markdown]
# ## The two conventions side by side

# %%
print(f"{'':>14} {'quantity':<12} {'consistent':>11} {'colebank2021':>13}")
for name in cases:
    for k, _h, unit, dg in KEYS:
        a, b = results[name, "consistent"][k], results[name, "colebank2021"][k]
        print(f"{name:>14} {k:<12} {a:>11.{dg}f} {b:>13.{dg}f}  {unit}")

# %% [markdown]
# ## Check: every item switched = the `colebank2021` convention
# Switching the items one after another gives a convention equal to `COLEBANK2021`
# except for its name; simulated, it must give the `colebank2021` numbers to
# round-off — no code path may key on anything but the fields (e.g. on the name).
# Small size: the normotensive network.

# %%
conv_all = CONSISTENT
for f in ITEMS:
    conv_all = dataclasses.replace(conv_all, **{f: getattr(COLEBANK2021, f)})
conv_all = dataclasses.replace(conv_all, name="consistent+all")
assert dataclasses.replace(conv_all, name=COLEBANK2021.name) == COLEBANK2021
for name in ("normotensive",) if SMALL else tuple(cases):
    _, _, got = evaluate(name, conv_all, reuse_outlet=False, reuse_solution=False)
    want = results[name, "colebank2021"]
    worst = max(abs(got[k] - want[k]) for k, *_ in KEYS)
    print(f"{name}: all items switched vs colebank2021, max |Δ| = {worst:.2e}")
    assert worst < 1e-9, (got, want)
# the lesion losses are what makes the reference's disease severe
if ("a", "lesion_factors") in deltas:
    assert deltas["a", "lesion_factors"]["mpa_mean"] > 0
print(f"figure {OUT / 'conventions_items.png'}; total {time.perf_counter() - T_START:.0f} s")
