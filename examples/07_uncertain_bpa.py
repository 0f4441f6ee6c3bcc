# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # How sure is the best treatment? Calibrate, sample, rank under uncertainty
#
# A virtual BPA search (notebook 03, docs/bpa.md) ranks the treatments of *one*
# case-(d) model. A clinical team measures the patient only up to the errors of a
# right-heart catheter, and the outlet-tree parameters of the model (the terminal
# impedance Z_trm and the small-artery stiffness k3 of each region) are not measured
# at all. This notebook asks the question a team would ask of the ranking: *given what
# we could measure, how sure are we that this treatment is the best one?*
#
# 1. **Data.** Case d's own summary values — the model at its nominal parameters θ⁰:
#    systolic, diastolic and mean MPA pressure and the LPA/RPA flow split — with the
#    errors of a right-heart catheterisation (2 mmHg on each pressure, 5 % on the
#    cardiac output; see "The measurement model").
# 2. **Calibration.** The posterior of Z_trm and k3 of both regions (the
#    `z_trm,k3_sa` groups of `examples/targets_case_d_nuts.json`: trees downstream of a
#    lesion and the others) by NUTS, through
#    `sample_posterior` (docs/posterior.md) — the code path of
#    `cte-jax infer --method nuts` — with its diagnostics (R̂, bulk/tail ESS,
#    divergences, trace and pair figures).
# 3. **Ranking under uncertainty.** The top K treatments of the nominal ranking, each
#    evaluated under S posterior draws in one batched search
#    (`cte_jax.treatment.uncertain`, docs/uncertain_bpa.md; the code path of
#    `cte-jax bpa --posterior`): P(best), P(top 3), median and 90 % interval of
#    post-treatment mPAP, R_MPA and the treated lesions' FFR, and the ranking figure.
#
# **Size switch.** `CTE_JAX_EXAMPLE_SIZE=small` (the tests): the 15-vessel synthetic
# case-(d) network of `tests/test_bpa_physics.py` (8 outlet trees, 5 lesions,
# Δt = T/4096; no data needed), one differentiated period, 2 chains × (3 warmup + 4
# draws) at tree depth ≤ 2, the top 4 of the C(5, 3) = 10 treatments under 3 draws.
# These settings exercise every step in a few minutes; they are far too short for a
# posterior (the diagnostics say so) and the numbers are not clinical.
# `full` (default): the reference network of Colebank et al. (2021) from
# `$CTE_JAX_SHARED/data/colebank2021` (default `../shared` beside the checkout; the
# notebook stops with a message when it is absent), Δt = T/16384, 2 differentiated
# periods from the nominal periodic state, 4 chains × (200 warmup + 300 draws), the top
# 20 of the nominal C(20, 3) = 1140 treatments under 32 draws. **The full size has not
# been run**: measured on the 2-core CPU (reference network, one device), a forward
# prediction of the tree parameters costs 46 s and a 1-chain gradient 98 s (the 114
# outlet trees are refitted inside every evaluation), so the sampler alone would take
# 7–16 days; `docs/uncertain_example.md` has the measured costs and the estimate
# (`benchmarks/uncertain_example_cost.py`).
#
# Why not the built-in 197-vessel network at small size: measured on this machine, one
# forward prediction of the `z_trm,k3_sa` groups there (one period at its Δt auto =
# T/17408, the 100 outlet trees refitted) took 54 s at load 4–5, and a 2-chain
# leapfrog step (its forward-mode Jacobian) ~70 s (docs/uncertain_example.md): too
# slow for a notebook's small size.

# %%
import json
import os
import time
from pathlib import Path

import jax

if os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") != "small":
    try:  # one JAX device per core for the treatment searches (docs/bpa.md)
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # JAX already running (a re-executed cell): keep its devices
        pass
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import numpy as np

import cte_jax  # noqa: F401  (float64)
from cte_jax.case_model import scenario
from cte_jax.commands._common import anderson_depth
from cte_jax.commands._posterior import _progress_lines, pair_figure, trace_figure
from cte_jax.commands._progress import Progress
from cte_jax.commands.bpa import default_chunk
from cte_jax.commands.bpa_posterior import _figure as ranking_figure
from cte_jax.commands.infer import make_fit_problem, select_parameters
from cte_jax.sensitivity import SensitivityProblem, case_parameters
from cte_jax.solver import SolverSettings, simulate
from cte_jax.treatment import bpa, combination_weights, lesion_combinations, run_search
from cte_jax.treatment import uncertain as U
from cte_jax.treatment.posterior import Prior, sample_posterior, write_draws

SMALL = os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") == "small"
HERE = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
ROOT = HERE.parent
OUT = Path(os.environ.get("CTE_JAX_EXAMPLE_OUT", HERE / "_out"))
OUT.mkdir(parents=True, exist_ok=True)
T_START = time.perf_counter()
TIMES: dict[str, float] = {}
prog = Progress("07_uncertain_bpa")

# %% [markdown]
# ## The patient: case d
# Small size: MPA → LPA/RPA → 4 → 8 terminals on a coarse grid (h = 0.5 cm, so that
# T/4096 satisfies the CFL condition), the four lesions of `tests/test_bpa_physics.py`
# and a ring on the RPA's right branch (as notebook 03). Full size: the published
# network, its 20 lesions and inflow, the `colebank2021` convention at the reference
# step. The outlets are the fast (pole–residue) structured trees that `infer` and
# `bpa` use.

# %%
if SMALL:
    from cte_jax.inflow import parametric_inflow
    from cte_jax.network import Network
    from cte_jax.scenarios import Lesion

    d = [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14]] + [[]] * 8
    base = Network.build([4.0, 3.0, 3.0] + [3.0] * 4 + [2.5] * 8,
                         [1.4, 1.0, 1.0] + [0.7] * 4 + [0.45] * 8, d, points_per_cm=2)
    lesions = (Lesion("ring", 1, 0.9), Lesion("ring", 3, 0.9), Lesion("web", 5, 0.009),
               Lesion("web", 14, 0.009), Lesion("ring", 6, 0.8))  # fmt: skip
    inflow, conv, steps, lungs, geo = parametric_inflow(), "consistent", 4096, None, None
    periods, samples = 1, 32  # differentiated periods from the periodic state
    CHAINS, WARMUP, DRAWS, DEPTH = 2, 3, 4, 2
    TOP, S = 4, 3  # candidates (nominal top K) and posterior draws of the ranking
    PRE_MAX, TREAT = 8, SolverSettings(steps_per_period=steps, fixed_periods=2)
else:
    SHARED = Path(os.environ.get("CTE_JAX_SHARED", ROOT.parent / "shared"))
    DATA = SHARED / "data" / "colebank2021"
    if not (DATA / "inputs" / "normotensive").exists():
        # The marker line lets tests/test_examples.py skip (rather than pass) this notebook.
        print(f"CTE_JAX_EXAMPLE_SKIP: third-party data not found: {DATA} "
              "(set CTE_JAX_SHARED; see the README, 'Data')")  # fmt: skip
        raise SystemExit(0)
    from cte_jax import read_inflow
    from cte_jax.io import (
        attach_centerlines,
        read_centerlines,
        read_lung_points,
        read_reference_network,
    )
    from cte_jax.scenarios import read_lesions

    base = read_reference_network(DATA / "inputs" / "normotensive")
    lesions = read_lesions(DATA / "lesions.csv")
    inflow, conv, steps = read_inflow(DATA / "inputs" / "QIN.dat", 0.85), "colebank2021", 16384
    geo = attach_centerlines(base, read_centerlines(DATA / "centerlines.csv"))
    lungs = read_lung_points(DATA / "lung_points.csv")
    periods, samples = 2, 256  # the infer defaults (--start periodic, --samples 256)
    CHAINS, WARMUP, DRAWS, DEPTH = 4, 200, 300, 10
    TOP, S = 20, 32
    # the bpa command's defaults: untreated ≤ 20 periods, treatments' loop ≤ 10
    PRE_MAX = 20
    TREAT = SolverSettings(steps_per_period=steps, max_periods=10,
                           anderson=anderson_depth(object(), conv))  # fmt: skip

t0 = time.perf_counter()
cm = scenario("d", base, lesions, inflow=inflow, steps_per_period=steps, convention=conv,
              outlet_kind="fast")  # fmt: skip
block = next(b for b in (32, 16, 8, 4, 2, 1) if samples % b == 0)
settings = SolverSettings(steps_per_period=steps, samples_per_period=samples,
                          block_samples=block, fixed_periods=periods)  # fmt: skip
depth = anderson_depth(object(), conv)
pre = jax.jit(lambda m: simulate(m, settings=settings.replace(fixed_periods=None,
                                                             anderson=depth)))(cm.model)
assert int(pre.status) == 0, "the nominal case failed"
TIMES["model_and_periodic_start_s"] = time.perf_counter() - t0
print(f"case d: {cm.model.n_vessels} vessels, {len(lesions)} lesions, "
      f"{len(base.terminals)} outlet trees, dt = T/{steps}; periodic "
      f"state after {int(pre.periods)} periods ({TIMES['model_and_periodic_start_s']:.0f} s)")

# %% [markdown]
# ## The parameters and their priors
# `case_parameters(cm, ("k3_sa", "z_trm"))` gives one Z_trm (g cm⁻⁴ s⁻¹) and one k3
# (g cm⁻¹ s⁻²) per region: `downstream` (the trees below a lesion) and `other`. A
# draw scales the case's per-outlet values of its region by θ/θ⁰ and refits the trees
# (fixed poles), exactly as `infer` does. The prior of each is log-uniform over a
# factor 10 either side of θ⁰ — the prior of `examples/targets_case_d_nuts.json`:
# Z_trm and k3 are not measured in a patient, and their published values are order-of-
# magnitude choices (paper, Table 1).

# %%
ps = case_parameters(cm, ("k3_sa", "z_trm"), steps_per_period=steps)
idx = select_parameters(ps, ("z_trm", "k3_sa"))
names = [ps.names[i] for i in idx]
theta0 = np.asarray(ps.theta0[idx], dtype=float)
priors = [Prior("loguniform", lower=t / 10, upper=t * 10) for t in theta0]
lo, hi = theta0 / 10, theta0 * 10
for nm, t in zip(names, theta0, strict=True):
    print(f"{nm:>18}: θ⁰ = {t:.4g}, prior log-uniform on [{t / 10:.3g}, {t * 10:.3g}]")

# %% [markdown]
# ## The measurement model
# The data y are case d's own summary values: the model's predictions ŷ(θ⁰)
# (`model_predictions` of a run of `periods` periods from the nominal periodic state,
# as `infer` computes them) — no noise realisation is added, so the posterior is that
# of an average data set centred on the truth, and any spread of it is the
# measurement error's. The likelihood is Gaussian with known σ
# (docs/posterior.md, "Measurement model"):
#
# - **Pressures** (`p_sys`, `p_dia`, `mpap`, mmHg): the catheter's ±2 mmHg and the
#   cardiac-output error. The model *prescribes* the MPA inflow, so the cardiac output
#   is an input, not a prediction that could enter the likelihood. A thermodilution /
#   Fick cardiac output with a 5 % error means the model's inflow is 5 % uncertain,
#   and the model's pressures scale (at most) in proportion with the flow through
#   fixed impedances: the notebook folds this into each pressure's σ,
#   σ = √(2² + (0.05 · ŷ)²) mmHg — an upper bound of the first-order effect (less when
#   the outflow pressure is not zero) rather than a second unknown.
# - **LPA/RPA split** (`lpa_fraction`, the LPA share of the mean flow): σ = 0.02 (two
#   percentage points, the shipped targets file's value; a split from phase-contrast
#   MRI or perfusion scintigraphy). A ratio: the cardiac-output error cancels.
#
# The targets file the command would read is written to `targets_case_d_rhc.json`
# (the same numbers and priors; with the reference network,
# `cte-jax infer --method nuts --network … --targets targets_case_d_rhc.json
# --params z_trm,k3_sa` samples the same posterior).

# %%
prob = SensitivityProblem(ps, settings, initial=pre.final_state)
_, _, predictions = make_fit_problem(prob, idx, {"mpap": (0.0, 1.0)})
predict = jax.jit(predictions)
t0 = time.perf_counter()
y0 = {k: np.asarray(v) for k, v in predict(jnp.asarray(theta0)).items()}
TIMES["first_prediction_s"] = time.perf_counter() - t0  # compile included
meas = {k: (float(y0[k]), float(np.hypot(2.0, 0.05 * y0[k]))) for k in ("p_sys", "p_dia", "mpap")}
meas["lpa_fraction"] = (float(y0["lpa_fraction"]), 0.02)
for k, (v, s) in meas.items():
    print(f"{k:>13}: {v:9.4f} ± {s:.4f}")
(OUT / "targets_case_d_rhc.json").write_text(json.dumps({
    "about": "Case d's own summary values (the model at its nominal parameters, "
             f"{'small synthetic' if SMALL else 'reference'} network) with right-heart-"
             "catheter errors: sigma = sqrt(2^2 + (0.05 value)^2) mmHg on pressures "
             "(catheter + 5 % cardiac output), 0.02 on the LPA split; log-uniform priors "
             "over a factor 10 either side of the scenario's values (examples/07_uncertain_bpa.py).",
    "targets": {k: {"value": v, "sigma": s} for k, (v, s) in meas.items()},
    "parameters": {nm: {"prior": pr.to_dict()} for nm, pr in zip(names, priors, strict=True)},
}, indent=1) + "\n")  # fmt: skip
residual, targets, _ = make_fit_problem(prob, idx, meas)

# %% [markdown]
# ## The sampler
# NumPyro's NUTS (the multinomial No-U-Turn sampler with Stan's warmup: step size by
# dual averaging towards acceptance 0.8, a dense mass matrix) in the unconstrained
# variables u of the bounded transform, θ = T(u); the chains are vmapped into one
# computation. Each leapfrog step needs ∇U: the residuals and their Jacobian by p
# forward-mode tangents through one run of the solver — here through the tree refit
# too, which dominates the cost of a step. A draw costs up to 2^depth − 1 steps.
# The progress lines give the step size, the acceptance and an ETA per block.

# %%
t0 = time.perf_counter()
res = sample_posterior(
    residual, theta0, bounds=(lo, hi), priors=priors, chains=CHAINS, warmup=WARMUP,
    draws=DRAWS, seed=0, names=names, max_tree_depth=DEPTH,
    progress=_progress_lines(prog, CHAINS, WARMUP, DRAWS))  # fmt: skip
TIMES["nuts_s"] = time.perf_counter() - t0
status, reason = res.status()
print(res.summary())
print(f"status: {status}" + (f" ({reason})" if reason else ""))
post_dir = OUT / "posterior"
post_dir.mkdir(exist_ok=True)
write_draws(post_dir, names, res.theta, res.log_density, res.diverging)
trace_figure(post_dir / "trace.png", names, res.theta, res.diverging)
pair_figure(post_dir / "pair.png", names, res.theta, res.diverging)

# %% [markdown]
# ## Diagnostics
# - **R̂** ≤ 1.01 (rank-normalised split R̂, Vehtari et al. 2021): the chains agree.
# - **Bulk / tail ESS** ≥ 100: enough independent information for medians and for the
#   5 %/95 % quantiles.
# - **Divergences**: none wanted; a divergent trajectory marks a region too curved for
#   the step size, where the draws are biased.
#
# `infer --method nuts` calls the run `ok` when all three hold, `warn` for R̂ ≤ 1.05 and
# ≤ 1 % divergent, `failed` otherwise (and then writes `draws_failed.*`). At small size
# the run is far too short for `ok` — 4 draws a chain cannot give an ESS of 100 — and
# its draws are used only to exercise the ranking; at full size the run is the
# posterior. The trace figure shows each chain's draws, the pair figure the pooled
# draws (divergent ones red).
#
# How much did the data tell? The table compares each parameter's posterior 90 %
# interval with its prior's (a log-uniform's 5–95 % interval is θ⁰ · 10^(±0.9)):
# a width ratio near 1 means the data hardly constrain the parameter. The model at
# the posterior median is compared with the data in units of σ.

# %%
q = res.quantiles((0.05, 0.5, 0.95))
prior_q = np.stack([theta0 * 10.0 ** -0.9, theta0, theta0 * 10.0 ** 0.9])
print(f"{'parameter':>18} {'θ⁰':>10} {'posterior 5%':>13} {'50%':>10} {'95%':>10} "
      f"{'width / prior':>13}")
for i, nm in enumerate(names):
    ratio = np.log(q[2, i] / q[0, i]) / np.log(prior_q[2, i] / prior_q[0, i])
    print(f"{nm:>18} {theta0[i]:10.4g} {q[0, i]:13.4g} {q[1, i]:10.4g} {q[2, i]:10.4g} "
          f"{ratio:13.2f}")
y_med = {k: float(np.asarray(v)) for k, v in predict(jnp.asarray(q[1])).items() if k in meas}
for k, (v, s) in meas.items():
    print(f"{k:>13}: data {v:9.4f}, model at the posterior median {y_med[k]:9.4f} "
          f"({(y_med[k] - v) / s:+.2f} σ)")
(post_dir / "posterior.json").write_text(json.dumps({
    "status": status, "status_reason": reason, "names": names, "theta0": theta0.tolist(),
    "q05": q[0].tolist(), "q50": q[1].tolist(), "q95": q[2].tolist(),
    "rhat": res.rhat.tolist(), "ess_bulk": res.ess_bulk.tolist(),
    "ess_tail": res.ess_tail.tolist(), "divergences": int(res.divergences),
    "acceptance": float(res.acceptance), "step_size": res.step_size.tolist(),
    "leapfrog_steps_per_draw": float(np.mean(res.num_steps)), "settings": res.settings,
    "warmup_time_s": res.warmup_time_s, "sampling_time_s": res.sampling_time_s,
    "targets": {k: {"value": v, "sigma": s, "model_at_median": y_med[k]}
                for k, (v, s) in meas.items()},
}, indent=1) + "\n")  # fmt: skip

# %% [markdown]
# ## The nominal ranking and its top K
# The nominal search of `cte-jax bpa` at θ⁰: every C(n, 3) treatment (a treated ring
# goes to 50 % severity, a treated web's K_perm to 0.05 cm², the vessels below get
# their radius back), warm-started from the untreated periodic state, ranked by
# post-treatment mPAP (the default criterion of `bpa --posterior`). Its top K are the
# candidates of the uncertain ranking (`bpa --posterior --top K --from DIR`).

# %%
t0 = time.perf_counter()
n, k = len(lesions), 3
combos_all = lesion_combinations(n, k)
plan0 = bpa.make_plan(cm)
pre_settings = SolverSettings(steps_per_period=steps, max_periods=PRE_MAX, anderson=depth)
pre0 = bpa.pre_treatment_state(plan0, pre_settings)
perfusion = None
if lungs is not None:  # the KL baseline: the normotensive run of the same base network
    perfusion, _ = bpa.normotensive_baseline(cm, lungs, base_network=geo, settings=pre_settings)
chunk = default_chunk(jax.devices())
nominal = run_search(
    bpa.make_batch_metrics(plan0, TREAT, initial=pre0.final_state, perfusion=perfusion),
    combination_weights(combos_all, n), chunk_size=chunk,
    out_dir=None if SMALL else OUT / "bpa_nominal", progress=not SMALL,
    treatments=combos_all)  # fmt: skip
mp = np.where(nominal.ok, nominal.metrics["mpap"], np.inf)
nominal_order = np.lexsort((np.arange(len(mp)), mp))
cand = combos_all[nominal_order[:TOP]]
TIMES["nominal_search_s"] = time.perf_counter() - t0
print(f"nominal search: {len(combos_all)} treatments, {int((~nominal.ok).sum())} failed "
      f"({TIMES['nominal_search_s']:.0f} s); untreated mPAP "
      f"{float(np.asarray(pre0.p_mmhg())[:, 1, 0].mean()):.2f} mmHg")
for r, c in enumerate(nominal_order[:TOP]):
    print(f"  nominal rank {r + 1:2d}: lesions {combos_all[c].tolist()}, mPAP {mp[c]:.3f} mmHg")

# %% [markdown]
# ## The ranking under uncertainty
# S draws, thinned evenly from the posterior draws file (`thin_draws`, as
# `bpa --posterior --draws S`); per draw the case model at θ_s (trees refitted,
# `draw_case_model`), its treatment plan and its untreated periodic state (the warm
# start and baseline of that draw's treatments); then the S × K (draw, treatment)
# members as **one** batched search, and the ranking in each draw.
#
# How to read it: **P(best)** is the fraction of the draws — of the plausible patients
# the posterior describes — in which the treatment gives the lowest mPAP; the P(best)
# of the candidates add up to 1. **P(top 3)** near 1 with a low P(best) marks a robust
# second choice. The **intervals** mix the patient's uncertainty with the treatment's
# effect: two treatments are compared by their P(best) (the same draws, paired), not by
# whether their intervals overlap. With S draws a probability has a Monte-Carlo
# standard error of about √(P(1 − P)/S).

# %%
t0 = time.perf_counter()
draws = U.thin_draws(U.read_draws(post_dir / "draws.npz"), S, seed=0)
plans, seen = [], {}
for s in range(len(draws)):
    key = np.ascontiguousarray(draws.theta[s]).tobytes()
    if key in seen:  # a chain that stayed: its model is built once
        plans.append(plans[seen[key]])
        continue
    seen[key] = s
    vals = dict(zip(draws.names, (float(x) for x in draws.theta[s]), strict=True))
    plans.append(bpa.make_plan(U.draw_case_model(cm, vals)))
states, baselines, pre_status = U.pre_treatment_states(plans, pre_settings,
                                                       perfusion=perfusion)  # fmt: skip
assert (pre_status == 0).all(), pre_status
TIMES["ranking_setup_s"] = time.perf_counter() - t0
t0 = time.perf_counter()
rank_dir = OUT / "ranking"
rank_dir.mkdir(exist_ok=True)
fn = U.make_draw_metrics(U.DrawStack.build(plans), U.DrawStack.build(states), TREAT,
                         n_lesions=n, perfusion=perfusion)  # fmt: skip
search = U.run_draw_search(fn, combination_weights(cand, n), cand, len(draws), chunk_size=chunk,
                           out_dir=None if SMALL else rank_dir / "search", progress=not SMALL,
                           draw_labels={"chain": draws.chain, "chain_draw": draws.draw})
rk = U.rank_over_draws(search.metrics, search.ok, baselines, cand, rank_by="mpap")
TIMES["ranking_search_s"] = time.perf_counter() - t0
U.write_uncertain_csv(rank_dir / "uncertain_ranking.csv", rk)
ranking_figure(rank_dir, rk, baselines)
print(f"{len(cand)} treatments × {rk.n_draws} draws, {int((~search.ok).sum())} members failed "
      f"(setup {TIMES['ranking_setup_s']:.0f} s, search {TIMES['ranking_search_s']:.0f} s)")
print(f"{'rank':>4} {'lesions':>12} {'nominal':>7} {'P(best)':>7} {'P(top3)':>7}  "
      f"mPAP median [5 %, 95 %] (mmHg)")
for pos, c in enumerate(rk.order):
    lo_, med, hi_ = rk.quantiles["mpap"][c]
    print(f"{pos + 1:4d} {str(cand[c].tolist()):>12} {c + 1:7d} {rk.p_best[c]:7.2f} "
          f"{rk.p_top3[c]:7.2f}  {med:.3f} [{lo_:.3f}, {hi_:.3f}]")
b = np.array([float(x["mpap"]) for x in baselines])
print(f"untreated mPAP over the draws: median {np.median(b):.3f} "
      f"[{np.quantile(b, 0.05):.3f}, {np.quantile(b, 0.95):.3f}] mmHg")

# %% [markdown]
# ## What the run says
# The summary (`nb07_summary.json`) keeps what the tests check: the posterior interval
# of each parameter against θ⁰, the probabilities and the nominal order of the
# candidates, and the measured times.

# %%
TIMES["total_s"] = time.perf_counter() - T_START
summary = {
    "size": "small" if SMALL else "full", "steps_per_period": steps, "names": names,
    "theta0": theta0.tolist(), "q05": q[0].tolist(), "q95": q[2].tolist(),
    "nuts_status": status, "rhat": res.rhat.tolist(), "divergences": int(res.divergences),
    "candidates": cand.tolist(), "nominal_mpap": mp[nominal_order[:TOP]].tolist(),
    "p_best": rk.p_best.tolist(), "p_top3": rk.p_top3.tolist(), "n_draws": rk.n_draws,
    "best_per_draw": rk.best.tolist(), "order": rk.order.tolist(),
    "members_failed": int((~search.ok).sum()), "times_s": TIMES,
}  # fmt: skip
(OUT / "nb07_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
assert abs(sum(rk.p_best) - 1.0) < 1e-12 and (rk.p_top3 >= rk.p_best).all()
print({k2: round(v, 1) for k2, v in TIMES.items()})
