# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Virtual balloon pulmonary angioplasty (paper "BPA therapy", Fig. 9)
#
# Severe CTEPH (case d) is treated by dilating three of its lesions: a treated ring
# goes from its severity to 50 %, a treated web's permeability K_perm rises to
# 0.05 cm², and the narrowed vessels below a treated lesion get their radius back
# (0.9 × base). Every one of the C(n, 3) choices is simulated — as **one batched
# computation**: the treated model is a pure JAX function of a weight vector w ∈ {0,1}ⁿ
# (`cte_jax.treatment.bpa.treated_model`), so a `[B, n]` batch of treatments is one
# `vmap`, compiled once, warm-started from the untreated periodic state. The
# treatments are then ranked by their changes in mean MPA pressure, MPA reflection
# coefficient and perfusion heterogeneity (KL divergence from the normotensive PDF):
# Pareto front and a normalised weighted score. This is what `cte-jax bpa` does; the
# notebook calls the same library functions (and the command's figure function).
#
# **Size switch.** `full` (default): the built-in 197-vessel network, case d with its
# 20 default lesions, all C(20, 3) = 1140 treatments at the reference Δt = T/16384,
# each warm-started and run for two periods, sharded over one JAX CPU device per
# core. Two periods read mPAP ≈ 0.19 mmHg above the converged value on this network,
# nearly the same offset for every treatment (on the reference network: 1.3e-3 mmHg;
# benchmarks/README.md "Virtual BPA search"): the ranking holds, but near-ties under
# ~0.04 mmHg are not resolved (`fixed_periods=6` resolves them, at 3× the cost).
# Measured cost: **28 min on a 2-core CPU** (45 min with another notebook running);
# far less on an accelerator. The search writes resumable chunks to
# `$CTE_JAX_EXAMPLE_OUT/bpa_search/`: interrupted, the notebook continues where it stopped.
# `CTE_JAX_EXAMPLE_SIZE=small` (the tests, well under 2 min): the 15-vessel synthetic
# network of tests/test_bpa_physics.py with 3D end points and synthetic lung tissue
# added, 5 lesions → C(5, 3) = 10 treatments, Δt = T/4096, the untreated runs through
# the convergence loop (≤ 8 periods) and two warm-started periods per treatment, in
# memory. With only 8 terminals the perfusion PDF is 8 narrow bumps (KDE bandwidth
# 0.009), so the KL divergence there is a coarse, jumpy measure: the mechanics, not
# the numbers, are the point at this size.

# %%
import os
import time
from pathlib import Path

import jax

if os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") != "small":
    try:  # one JAX device per core, so that the batch uses every core (docs/bpa.md)
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # JAX already running (a re-executed cell): keep its devices
        pass
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import cte_jax  # noqa: F401  (float64)
from cte_jax.case_model import lesion_ffr, mpa_mean_mmhg, scenario
from cte_jax.commands.bpa import _figures as bpa_figures
from cte_jax.inflow import parametric_inflow
from cte_jax.network import Network
from cte_jax.scenarios import Lesion
from cte_jax.solver import SolverSettings
from cte_jax.treatment import (
    bpa,
    combination_weights,
    criterion_deltas,
    lesion_combinations,
    pareto_front,
    rank_treatments,
    run_search,
    write_ranking_csv,
)

SMALL = os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") == "small"
HERE = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
OUT = Path(os.environ.get("CTE_JAX_EXAMPLE_OUT", HERE / "_out"))
OUT.mkdir(parents=True, exist_ok=True)
T_START = time.perf_counter()

# %% [markdown]
# ## The untreated patient: case d
# Small size: MPA → LPA/RPA → 4 → 8 terminals on a coarse grid (h = 0.5 cm, so that
# T/4096 satisfies the CFL condition), drawn in 3D so that lung tissue can be assigned
# to its terminals; the tissue is a deterministic cloud of points around each terminal
# end, with unequal numbers of points per region (a non-trivial perfusion PDF).


# %%
def small_base() -> Network:
    """The 15-vessel network of tests/test_bpa_physics.py, with 3D end points (cm)."""
    d = [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14]] + [[]] * 8
    length = [4.0, 3.0, 3.0] + [3.0] * 4 + [2.5] * 8
    radius = [1.4, 1.0, 1.0] + [0.7] * 4 + [0.45] * 8
    prox, dist, angle = np.zeros((15, 3)), np.zeros((15, 3)), np.zeros(15)
    dist[0] = (0.0, 0.0, -length[0])
    for v, kids in enumerate(d):  # parents come first: a planar tree, daughters ±
        for side, c in zip((-1.0, 1.0), kids, strict=False):
            angle[c] = angle[v] + side * (1.2 if v == 0 else 0.5)
            prox[c] = dist[v]
            dist[c] = dist[v] + length[c] * np.array([np.sin(angle[c]), 0.0, -np.cos(angle[c])])
    return Network.build(length, radius, d, points_per_cm=2, proximal=prox, distal=dist)


def small_lungs(net: Network, seed: int = 0) -> np.ndarray:
    """Tissue points (cm): a Gaussian cloud of 150–450 points around each terminal end."""
    rng = np.random.default_rng(seed)
    ends = np.asarray(net.distal)[np.asarray(net.terminals)]
    return np.concatenate([e + rng.normal(scale=0.8, size=(int(rng.integers(150, 450)), 3))
                           for e in ends])  # fmt: skip


if SMALL:
    base = small_base()
    # the four lesions of tests/test_bpa_physics.py and a ring on the RPA's right branch
    lesions = (Lesion("ring", 1, 0.9), Lesion("ring", 3, 0.9), Lesion("web", 5, 0.009),
               Lesion("web", 14, 0.009), Lesion("ring", 6, 0.8))  # fmt: skip
    steps = 4096
    cm = scenario("d", base, lesions, inflow=parametric_inflow(), steps_per_period=steps)
    lungs = small_lungs(base)
    # the untreated runs to (near) periodic state: cheap on this network, and a baseline
    # still drifting from rest would be compared with treatments one period further on
    pre_settings = SolverSettings(steps_per_period=steps, max_periods=8)
    settings = SolverSettings(steps_per_period=steps, fixed_periods=2)
    chunk, search_dir = 10, None
else:
    from cte_jax.case_model import default_lesions
    from cte_jax.default_case import default_lung_points, default_network

    base, lesions, steps = default_network(), default_lesions(), 16384
    cm = scenario("d", base, lesions, steps_per_period=steps)
    lungs = default_lung_points()
    pre_settings = SolverSettings(steps_per_period=steps, max_periods=20)
    settings = SolverSettings(steps_per_period=steps, fixed_periods=2)
    from cte_jax.commands.bpa import default_chunk

    # one treatment per CPU device (a wider batch costs more than it saves on a CPU)
    chunk, search_dir = default_chunk(jax.devices()), OUT / "bpa_search"
n, k = len(lesions), 3
labels = base.topology.labels
print(f"case d: {cm.model.n_vessels} vessels, {n} lesions "
      f"({sum(x.kind == 'ring' for x in lesions)} ring), {len(lungs)} tissue points, "
      f"dt = T/{steps}")  # fmt: skip

# %% [markdown]
# ## Plan, untreated state, normotensive perfusion
# `make_plan` precomputes (host, once) what a full treatment changes: the treated
# severities and permeabilities, the restored radii and the treated outlet-tree fits.
# The untreated case-d run gives the warm start of every treatment and the baseline
# of the ranking; the normotensive run of the same base network gives the PDF the KL
# divergence compares with.

# %%
t0 = time.perf_counter()
plan = bpa.make_plan(cm)
pre = bpa.pre_treatment_state(plan, pre_settings)
assert int(pre.status) == 0
perfusion, normo = bpa.normotensive_baseline(cm, lungs, base_network=base, settings=pre_settings)
baseline = {key: np.asarray(v) for key, v in
            bpa.solution_metrics(plan, plan.model, pre, perfusion=perfusion).items()}  # fmt: skip
print(f"setup {time.perf_counter() - t0:.0f} s; case d ({int(pre.periods)} periods, converged "
      f"{bool(pre.converged)}): mPAP {float(baseline['mpap']):.2f} mmHg "
      f"({float(baseline['p_sys']):.1f}/{float(baseline['p_dia']):.1f}), R_MPA "
      f"{float(baseline['r_mpa']):.3f}, KL {float(baseline['kl']):.4f}, LPA split "
      f"{float(baseline['split_lpa']):.3f}")  # fmt: skip

# %% [markdown]
# ## All C(n, 3) treatments as one batched computation
# `lesion_combinations(n, 3)` lists the subsets, `combination_weights` turns them into
# 0/1 rows of w; `make_batch_metrics` is the vmapped metric function and `run_search`
# evaluates it in chunks (compiled once per chunk shape; resumable files at full size).

# %%
combos = lesion_combinations(n, k)
weights = combination_weights(combos, n)
fn = bpa.make_batch_metrics(plan, settings, initial=pre.final_state, perfusion=perfusion)
t0 = time.perf_counter()
res = run_search(fn, weights, chunk_size=chunk, out_dir=search_dir, progress=not SMALL,
                 treatments=combos)  # fmt: skip
t_search = time.perf_counter() - t0
assert res.ok.all(), np.flatnonzero(~res.ok)
print(f"{len(combos)} treatments in {t_search:.0f} s (compile included), "
      f"{res.stats.get('chunks_computed', '?')} chunk(s) of {chunk}")

# %% [markdown]
# ## Ranking
# Δ = treated − untreated for mPAP (mmHg), R_MPA and KL (nats), all to be minimised;
# the Pareto front (no other treatment at least as good in all three and better in
# one) and the score S = mean of the min–max normalised Δs (cte_jax.treatment.ranking).

# %%
criteria = ("mpap", "r_mpa", "kl")
base_vals = {c: float(baseline[c]) for c in criteria}
rk = rank_treatments(res.metrics, base_vals, ok=res.ok, criteria=criteria)
deltas = criterion_deltas(res.metrics, base_vals, criteria)
np.testing.assert_array_equal(rk.deltas, deltas)
front2 = pareto_front(deltas[:, [0, 2]], rk.feasible)  # the ΔmPAP–ΔKL front of the figure
write_ranking_csv(OUT / "bpa_ranking.csv", rk, combos)


def describe(i: int) -> str:
    return ", ".join(f"{lesions[j].kind} {labels[lesions[j].vessel]}" for j in combos[i])


print(f"{'#':>3} {'treated lesions (type, vessel)':<40} {'ΔmPAP':>8} {'ΔR_MPA':>8} "
      f"{'ΔKL':>9} {'score':>6} front")  # fmt: skip
for r, i in enumerate(rk.order[: min(10, len(combos))], 1):
    d = rk.deltas[i]
    print(f"{r:3d} {describe(i):<40} {d[0]:8.3f} {d[1]:8.4f} {d[2]:9.5f} {rk.score[i]:6.3f} "
          f"{'yes' if rk.front[i] else ''}")
for c, i in rk.best.items():
    print(f"best by {c:>5}: {describe(i)}")
# treating lesions relieves the right ventricle: every treatment lowers mPAP
assert np.all(deltas[:, 0] < 0), deltas[:, 0]

# %% [markdown]
# ## Pareto front: ΔmPAP against ΔKL (colour: ΔR_MPA)

# %%
fig, ax = plt.subplots(figsize=(6.5, 5))
sc = ax.scatter(deltas[:, 0], deltas[:, 2], c=deltas[:, 1], cmap="coolwarm", s=22,
                edgecolors="none")  # fmt: skip
fr = np.flatnonzero(front2)
fr = fr[np.argsort(deltas[fr, 0])]
ax.step(deltas[fr, 0], deltas[fr, 2], where="post", color="k", lw=1, label="ΔmPAP–ΔKL front")
ax.scatter(deltas[rk.front, 0], deltas[rk.front, 2], facecolors="none", edgecolors="k", s=60,
           label="3-criterion Pareto front")  # fmt: skip
b = rk.best["score"]
ax.plot(deltas[b, 0], deltas[b, 2], "*", color="gold", ms=16, mec="k", label="best score")
ax.set_xlabel("ΔmPAP (mmHg)")
ax.set_ylabel("ΔKL (nats)")
fig.colorbar(sc, label="ΔR_MPA")
ax.legend(fontsize="small")
fig.tight_layout()
fig.savefig(OUT / "bpa_pareto.png", dpi=100)
plt.close(fig)

# %% [markdown]
# ## Check: the batch against one treated run
# The best treatment simulated on its own with `bpa.treatment_solution`, the batch
# member's own computation (the treated model built from its weight row, the untreated
# state rescaled to it, `simulate`) jitted unbatched, and the metrics computed from that
# solution by the case-model functions. It must agree with its row of the batch to
# round-off.

# %%
post_m, post = jax.jit(lambda p, w, s0: bpa.treatment_solution(p, w, settings, initial=s0))(
    plan, jnp.asarray(weights[b]), pre.final_state)
assert int(post.status) == 0
d_mpap = abs(float(mpa_mean_mmhg(post_m, post)) - float(res.metrics["mpap"][b]))
d_ffr = np.abs(np.asarray(lesion_ffr(post_m, post)) - np.asarray(res.metrics["ffr"][b])).max()
print(f"treatment {b} alone vs in the batch: |ΔmPAP| = {d_mpap:.2e} mmHg, max |ΔFFR| = {d_ffr:.2e}")
assert d_mpap < 1e-8 and d_ffr < 1e-8

# %% [markdown]
# ## Fig. 9: the best treatment
# The figure function of `cte-jax bpa`: the network with treated (red) and untreated
# (cyan) lesions, pre/post perfusion maps and PDFs with the normotensive one, MPA
# pressure pre/post, wave intensity pre (solid) and post (dotted).

# %%
treated = {int(x) for x in combos[b]}
bpa_figures(OUT / "bpa", plan, pre, post, post_m, treated, cm, base, lungs, perfusion, normo)
pre_ffr, post_ffr = np.asarray(baseline["ffr"]), np.asarray(res.metrics["ffr"][b])
for j, les in enumerate(lesions):
    print(f"lesion {j} ({les.kind} on {labels[les.vessel]}){' treated' if j in treated else '':8}"
          f": FFR {pre_ffr[j]:.3f} → {post_ffr[j]:.3f}")
print(f"figures in {OUT}: bpa_pareto.png, bpa/figures/"
      f"{sorted(p.name for p in (OUT / 'bpa' / 'figures').glob('*.png'))}; "
      f"total {time.perf_counter() - T_START:.0f} s")
