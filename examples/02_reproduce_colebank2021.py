# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Reproducing Colebank et al. (2021) on the published network
#
# The 226-vessel network of the paper (114 structured-tree outlets) with its 9 ring +
# 11 web lesions, in the `colebank2021` convention (the conventions of the authors'
# reference solver, see notebook 06 and the Conventions page): the normotensive case
# and CTEPH cases a–d (paper Table 1), every number the paper prints beside ours and
# the authors' solver's (Table 4: reflection coefficients; FFR statistics; LPA/RPA
# split; mPAP), the Fig. 2 lesion sweep, and figures in the style of Figs. 2–6 and 8.
#
# The paper's numbers come from the `PAPER` table of `docs/reproduce.py` (the
# generator of the docs page "Reproducing Colebank 2021"), imported here, not retyped;
# the authors' solver's from `../shared/reference/`.
#
# **Data.** The network, inflow, lesion list, centrelines and lung points are
# third-party (the authors' repository CDG_NCSU, see the README, "Data") and are not
# shipped: this notebook reads them from `$CTE_JAX_SHARED/data/colebank2021`
# (default `../shared` beside the checkout) and stops with a message when they are
# absent.
#
# **Size switch.** `CTE_JAX_EXAMPLE_SIZE=small` (what the tests run, ~2 min on a
# 2-core CPU): Δt = T/8192, two fixed periods (not a periodic steady state: the
# numbers are then *not* comparable to the paper's), normotensive and case a only, and
# a 2-point sweep of 3 ring and 3 web lesions. `full` (default): the reference
# Δt = T/16384, the periodic convergence loop, all five scenarios, the full Fig. 2
# sweeps (10 severities, 10 permeabilities, all lesions): an estimated 20–30 min on a
# 2-core CPU.
# Figures go to `CTE_JAX_EXAMPLE_OUT` (default `examples/_out/`).

# %%
import csv
import importlib.util
import json
import os
import time
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import cte_jax  # noqa: F401  (float64)
from cte_jax.analysis.perfusion import (
    assign_tissue,
    kl_divergence,
    pathway,
    pathway_profile,
    pdf_grid,
    perfusion_map,
    perfusion_pdf,
    terminal_end_points,
)
from cte_jax.analysis.shear import wall_shear_stress
from cte_jax.analysis.tree_flow import tree_pathways
from cte_jax.analysis.wia import solution_wia
from cte_jax.case_model import lesion_sweep, scenario
from cte_jax.commands.sweep import DEFAULT_K_PERM, DEFAULT_SEVERITIES
from cte_jax.commands.sweep import _figure as sweep_figure
from cte_jax.plots_analysis import (
    plot_pathway,
    plot_perfusion_maps,
    plot_pressure_flow_wss,
    plot_tree_pathways,
    plot_wia,
)
from cte_jax.solver import SolverSettings, Status, simulate

SMALL = os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") == "small"
HERE = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
ROOT = HERE.parent
OUT = Path(os.environ.get("CTE_JAX_EXAMPLE_OUT", HERE / "_out"))
OUT.mkdir(parents=True, exist_ok=True)
SHARED = Path(os.environ.get("CTE_JAX_SHARED", ROOT.parent / "shared"))
DATA = SHARED / "data" / "colebank2021"
if not (DATA / "inputs" / "normotensive").exists():
    # The marker line lets tests/test_examples.py skip (rather than pass) this notebook.
    print(f"CTE_JAX_EXAMPLE_SKIP: third-party data not found: {DATA} "
          "(set CTE_JAX_SHARED; see the README, 'Data')")  # fmt: skip
    raise SystemExit(0)

# docs/reproduce.py: the paper's numbers (PAPER), the metrics of a run, the readers
_spec = importlib.util.spec_from_file_location("reproduce", ROOT / "docs" / "reproduce.py")
rep = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rep)
PAPER = rep.PAPER

STEPS = 8192 if SMALL else 16384
settings = (SolverSettings(steps_per_period=STEPS, fixed_periods=2) if SMALL
            else SolverSettings(steps_per_period=STEPS))  # fmt: skip
SCENARIOS = ("normotensive", "a") if SMALL else rep.SCENARIOS
CONV = "colebank2021"
base, lesions, inflow, geo, lungs = rep._inputs(SHARED)
print(f"{base.n_vessels} vessels, {len(base.terminals)} terminals, {len(lesions)} lesions "
      f"({sum(x.kind == 'ring' for x in lesions)} ring), {len(lungs)} lung points; "
      f"dt = T/{STEPS}, {settings}")  # fmt: skip

# %% [markdown]
# ## The five scenarios
# `scenario(name, base, lesions, convention="colebank2021")` builds the case of paper
# Table 1 (a: lesions; b: + downstream narrowing and stiffening; c: + global small
# vessel stiffening; d: + large vessel dilatation and stiffening) and its model; one
# jit-compiled `simulate` per scenario.

# %%
run = jax.jit(lambda m: simulate(m, settings=settings))
runs, metrics = {}, {}
for name in SCENARIOS:
    t0 = time.perf_counter()
    cm = scenario(name, base, () if name == "normotensive" else lesions, inflow=inflow,
                  steps_per_period=STEPS, convention=CONV)  # fmt: skip
    sol = jax.block_until_ready(run(cm.model))
    assert int(sol.status) == 0, (name, Status(int(sol.status)))
    runs[name] = (cm, sol)
    metrics[name] = rep._metrics(cm, sol, CONV)
    print(f"{name:>12}: mPAP {metrics[name]['mpa_mean']:.2f} mmHg, {int(sol.periods)} periods "
          f"(converged {bool(sol.converged)}), {time.perf_counter() - t0:.0f} s")

# %% [markdown]
# ## Perfusion and flow heterogeneity (eq. 28)
# Every lung point is assigned to its nearest terminal end; a terminal's flow fraction
# is spread over its points; the KDE of the point values (bandwidth 0.009, reflection
# at 0) is the perfusion PDF, and KL = D(normotensive ‖ case).

# %%
assignment = assign_tissue(lungs, terminal_end_points(geo))
grid = pdf_grid()
frac = {}
for name in runs:
    q = np.asarray(metrics[name].pop("terminal_q"))
    frac[name] = q / q.sum()
pdfs = {name: np.asarray(perfusion_pdf(f, assignment, grid)) for name, f in frac.items()}
for name in SCENARIOS:
    metrics[name]["kl"] = float(kl_divergence(pdfs["normotensive"], pdfs[name], grid))

# %% [markdown]
# ## Every number beside the paper's and the authors' solver's
# Paper: the printed value (where it is printed: `PAPER` in docs/reproduce.py).
# Authors' solver: its outputs in `../shared/reference/` (normotensive and case a),
# with Table 4's R recomputed from its waveforms by the same WIA script definition.

# %%
ref = rep.reference_solver_values(SHARED)


def _f(x, digits):
    if x is None:
        return "–"
    return f"{round(x, digits) + 0.0:.{digits}f}" if digits else f"{int(x)}"  # no "-0.000"


for name in SCENARIOS:
    print(f"\n{'normotensive' if name == 'normotensive' else 'case ' + name}"
          + (" (reduced size: not a periodic steady state)" if SMALL else ""))  # fmt: skip
    print(f"  {'quantity':<34} {'paper':>7} {'cte_jax':>9} {'authors':>9}")
    for label, key, digits in rep.ROWS:
        ours, paper = metrics[name].get(key), PAPER.get((key, name))
        theirs = ref.get(name, {}).get(key)
        if ours is None and paper is None:
            continue
        print(f"  {label:<34} {_f(paper and paper[0], digits):>7} {_f(ours, digits):>9} "
              f"{_f(theirs, digits):>9}")

# %% [markdown]
# ## FFR of every lesion of case a (eq. 14) against the authors' solver

# %%
cm_a, sol_a = runs["a"]
ffr_file = SHARED / "reference" / "case_a" / "lesions_FFR.csv"
ref_ffr = ([float(r["FFR_local"]) for r in csv.DictReader(open(ffr_file))]
           if ffr_file.exists() else [None] * len(lesions))  # fmt: skip
print(f"{'lesion':>6} {'type':>5} {'vessel':>6} {'FFR':>7} {'authors':>8}")
for row, theirs in zip(cm_a.lesion_table(sol_a), ref_ffr, strict=True):
    print(f"{row['index']:6d} {row['type']:>5} {row['vessel']:>6} {row['ffr']:7.3f} "
          f"{_f(theirs, 3):>8}")

# %% [markdown]
# ### Check: case a against the authors' solver
# Once case a is a periodic steady state (full size), its mean MPA pressure must lie
# within 0.5 mmHg of the authors' solver's (measured: 5e-5 mmHg, tests/
# test_case_a_reference.py). Two fixed periods (small size) are not converged, so the
# comparison is printed but not asserted there.

# %%
if "a" in ref:
    d = metrics["a"]["mpa_mean"] - ref["a"]["mpa_mean"]
    print(f"case a mPAP {metrics['a']['mpa_mean']:.4f} vs authors' {ref['a']['mpa_mean']:.4f} "
          f"mmHg (Δ = {d:+.4f}); converged: {bool(sol_a.converged)}")
    if bool(sol_a.converged):
        assert abs(d) < 0.5, d
# physics that holds at any size: lesions raise the pressure and cost pressure
assert metrics["a"]["mpa_mean"] > metrics["normotensive"]["mpa_mean"]
assert 0 < metrics["a"]["ring_ffr_max"] < 1 and metrics["a"]["kl"] > 0

# %% [markdown]
# ## Fig. 2: lesion severity sweeps
# Case a with only its ring lesions (severity 0 → 0.9, all rings together) and only
# its web lesions (K_perm 1.5 → 0.003 cm²): each sweep is one vmapped, once-compiled
# batch (`lesion_sweep`).

# %%
if SMALL:
    sub = {"ring": tuple(x for x in lesions if x.kind == "ring")[:3],
           "web": tuple(x for x in lesions if x.kind == "web")[:3]}  # fmt: skip
    values = {"ring": np.array([0.0, 0.9]), "web": np.array([1.5, 0.003])}
else:
    sub = {k: tuple(x for x in lesions if x.kind == k) for k in ("ring", "web")}
    values = {"ring": np.array(DEFAULT_SEVERITIES), "web": np.array(DEFAULT_K_PERM)}
sweeps = {}
for kind in ("ring", "web"):
    t0 = time.perf_counter()
    cm = scenario("a", base, sub[kind], inflow=inflow, steps_per_period=STEPS, convention=CONV)
    sw = jax.block_until_ready(lesion_sweep(cm.model, values[kind], kind=kind,
                                            settings=settings))  # fmt: skip
    assert np.all(np.asarray(sw.status) == 0), np.asarray(sw.status)
    m, ffr = np.asarray(sw.mpa_mean_mmhg), np.asarray(sw.ffr)
    sweeps[kind] = (values[kind], m, ffr, list(sw.lesion_index),
                    ["ok"] * len(m), np.asarray(sw.periods))  # fmt: skip
    print(f"{kind} sweep ({len(sub[kind])} lesions, {len(m)} members): mPAP "
          f"{m[0]:.2f} → {m[-1]:.2f} mmHg, FFR at the end mean {ffr[-1].mean():.3f} "
          f"[{ffr[-1].min():.3f}, {ffr[-1].max():.3f}] ({time.perf_counter() - t0:.0f} s)")
(v, m_r, f_r, *_), (_, m_w, f_w, *_) = sweeps["ring"], sweeps["web"]
fig2 = {"sweep_ring_mpa_0": m_r[0], "sweep_ring_mpa_90": m_r[-1],
        "sweep_ring_ffr_min": f_r[-1].min(), "sweep_ring_ffr_mean": f_r[-1].mean(),
        "sweep_web_dmpa": m_w[-1] - m_w[0], "sweep_web_ffr_min": f_w[-1].min(),
        "sweep_web_ffr_mean": f_w[-1].mean()}  # fmt: skip
print(("(3 lesions of each kind: not the paper's sweep)\n" if SMALL else "")
      + "\n".join(f"  {label:<50} paper {PAPER[(key, 'a')][0]:>6g}   cte_jax {fig2[key]:7.3f}"
                  for label, key, _ in rep.SWEEP_ROWS))  # fmt: skip
assert m_r[-1] > m_r[0] and f_r[-1].mean() < f_r[0].mean()  # narrower rings cost more
sweep_figure(OUT / "colebank2021_fig2_sweep.png", sweeps)

# %% [markdown]
# ## Fig. 3: perfusion maps and flow PDFs

# %%
maps = {name: np.asarray(perfusion_map(f, assignment)) for name, f in frac.items()}
fig = plot_perfusion_maps(lungs, maps, grid=np.asarray(grid), pdfs=pdfs,
                          kl={k: max(metrics[k]["kl"], 0.0) for k in maps},
                          stride=max(1, len(lungs) // 8000))  # fmt: skip
fig.savefig(OUT / "colebank2021_fig3_perfusion.png", dpi=90)

# %% [markdown]
# ## Fig. 4: pressure, flow and wall shear stress in the MPA, LPA, RPA

# %%
scen = {}
for name, (_cm, sol) in runs.items():
    mid = np.s_[:, 1, :3]
    q, a = np.asarray(sol.q)[mid], np.asarray(sol.area)[mid]
    scen[name] = {"p": np.asarray(sol.p_mmhg())[mid] * cte_jax.units.MMHG, "q": q,
                  "wss": np.asarray(wall_shear_stress(q, a))}  # fmt: skip
t = np.asarray(runs["normotensive"][1].t)
fig = plot_pressure_flow_wss(t, scen, vessel_labels=["MPA", "LPA", "RPA"])
fig.savefig(OUT / "colebank2021_fig4_pressure_flow_wss.png", dpi=90)

# %% [markdown]
# ## Fig. 5: mean pressure throughout the network
# Each base vessel drawn between its 3D end points (coronal projection), coloured by
# its time-mean mid-point pressure; lesion vessels ringed in yellow.

# %%
prox, dist = np.asarray(geo.proximal), np.asarray(geo.distal)
lesion_v = {x.vessel for x in lesions}
fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 4.6), squeeze=False)
pm = {n: np.asarray(cm.base_solution(sol).p_mean_mmhg())[1] for n, (cm, sol) in runs.items()}
vmin, vmax = min(x.min() for x in pm.values()), max(x.max() for x in pm.values())
cmap = plt.get_cmap("coolwarm")
for ax, (name, p_mid) in zip(axes[0], pm.items(), strict=True):
    for vv in range(base.n_vessels):
        xs, zs = [prox[vv, 0], dist[vv, 0]], [prox[vv, 2], dist[vv, 2]]
        if name != "normotensive" and vv in lesion_v:
            ax.plot(xs, zs, color="gold", lw=5, solid_capstyle="round")
        ax.plot(xs, zs, color=cmap((p_mid[vv] - vmin) / (vmax - vmin)), lw=2)
    ax.set_title(name)
    ax.set_aspect("equal")
    ax.set_axis_off()
fig.colorbar(plt.cm.ScalarMappable(norm=plt.Normalize(vmin, vmax), cmap=cmap), ax=axes[0],
             shrink=0.7, label="mean pressure (mmHg)")  # fmt: skip
fig.savefig(OUT / "colebank2021_fig5_network_pressure.png", dpi=90)
plt.close(fig)

# %% [markdown]
# ## Fig. 6: an obstructed and an unobstructed pathway
# The obstructed one ends in the terminal below the case-a ring lesion with the lowest
# FFR; the unobstructed one is the longest path with no lesion on it.

# %%
topo = base.topology
ffr_a = np.asarray(cm_a.lesion_ffr(sol_a))
rings = [i for i, x in enumerate(lesions) if x.kind == "ring"]
worst = lesions[min(rings, key=lambda i: ffr_a[i])].vessel
paths = {int(tm): pathway(topo, int(tm)) for tm in base.terminals}
obstructed = max((tm for tm, pth in paths.items() if worst in pth), key=lambda tm: len(paths[tm]))
free = max((tm for tm, pth in paths.items() if not lesion_v & set(pth)),
           key=lambda tm: len(paths[tm]))  # fmt: skip
for label, tm in (("obstructed", obstructed), ("unobstructed", free)):
    prof = {n: pathway_profile(paths[tm], cm.base_solution(sol).p_mean,
                               cm.base_solution(sol).q_mean, base.length)
            for n, (cm, sol) in runs.items()}  # fmt: skip
    fig = plot_pathway(prof)
    fig.suptitle(f"{label} pathway to terminal {topo.labels[tm]}")
    fig.savefig(OUT / f"colebank2021_fig6_pathway_{label}.png", dpi=90)
    print(label, "terminal", topo.labels[tm], "end pressure (mmHg):",
          {n: round(float(p.p[-1]) / cte_jax.units.MMHG, 2) for n, p in prof.items()})

# %% [markdown]
# ## Fig. 7: the α and β pathways inside the structured trees
# Mean pressure and flow along the longest (α) and shortest (β) paths of six outlet
# trees, from the trees' DC impedances and the terminals' mean flows
# (`cte_jax.analysis.tree_flow.tree_pathways`): T1–T3 the three largest terminals
# downstream of a lesion, T4–T6 the three largest with no lesion upstream. The
# paper shows normotensive, case a and case d; case d's narrowed terminals have
# smaller trees (r_min is fixed).

# %%
case_a_net = cm_a.case.network
term = np.asarray(case_a_net.terminals)
radius_t = np.asarray(case_a_net.radius)[term]
down = set(cm_a.case.downstream)
order = np.argsort(-radius_t)
obstructed_t = [int(k) for k in order if int(term[k]) in down][:3]
free_t = [int(k) for k in order if int(term[k]) not in down][:3]
panels = {f"T{i + 1}": k for i, k in enumerate(obstructed_t + free_t)}
fig7 = {}
for name in ("normotensive", "a", "d"):
    if name not in runs:
        continue
    cm, sol = runs[name]
    t_case = np.asarray(cm.case.network.terminals)
    q_t = sol.q_mean[2, t_case]
    tp = tree_pathways(cm.case.trees.structured_tree(), q_t, convention=cm.model.convention)
    fig7[name] = tp
    # In the periodic steady state the tree's root pressure q̄·Z_0 is the terminal's
    # mean outlet pressure (the outlet law q = Y p acts on the pressure itself).
    p_sim = np.asarray(sol.p_mean[2, t_case])
    dev = np.max(np.abs(np.asarray(tp.pressure_alpha[:, 0]) - p_sim) / np.abs(p_sim))
    print(f"{name:>12}: α/β path lengths of T1..T6 "
          f"{[int(tp.exists_alpha[k].sum()) for k in panels.values()]} / "
          f"{[int(tp.exists_beta[k].sum()) for k in panels.values()]} segments; "
          f"root q̄·Z_0 vs simulated mean outlet pressure: max rel. diff {dev:.1e}")
    if not SMALL:
        assert dev < 1e-2, (name, dev)  # steady state only (the small run has 2 periods)
fig = plot_tree_pathways(fig7, panels)
fig.suptitle("Fig. 7: mean p and q along the α (solid) and β (dashed) tree pathways; "
             "T1–T3 obstructed, T4–T6 unobstructed", fontsize="small")
fig.savefig(OUT / "colebank2021_fig7_tree_pathways.png", dpi=90)
plt.close(fig)

# %% [markdown]
# ## Fig. 8: wave intensity in the MPA, LPA and RPA (Table 4 from these waves)

# %%
for name, (cm, sol) in runs.items():
    m = cm.model
    waves = {v: solution_wia(sol, m.network.area0, m.ehr, vessel=i, convention=m.convention)
             for i, v in enumerate(("MPA", "LPA", "RPA"))}
    fig = plot_wia(t, waves)
    fig.suptitle(f"{name}: R_MPA {metrics[name]['r_mpa']:.2f}, R_LPA "
                 f"{metrics[name]['r_lpa']:.2f}, R_RPA {metrics[name]['r_rpa']:.2f}")
    fig.savefig(OUT / f"colebank2021_fig8_wia_{name}.png", dpi=90)

# %%
(OUT / "colebank2021_results.json").write_text(json.dumps(
    {"size": "small" if SMALL else "full", "steps_per_period": STEPS, "metrics": metrics,
     "fig2": {k: float(x) for k, x in fig2.items()}, "reference_solver": ref}, indent=1))
print("figures in", OUT, sorted(p.name for p in OUT.glob("colebank2021_*")))
