# %% [markdown]
# # Parameter inference with uncertainty
#
# Fit one ring severity and, on the small network, the terminal impedance Z_trm of
# the unobstructed outlet trees (on the built-in network the large-artery stiffness
# k3) to synthetic measurements — mean, systolic and
# diastolic MPA pressure, the MPA waveform and the LPA/RPA flow split — made by the
# model at known values with noise; report the Gauss–Newton/Laplace uncertainty.
#
# Size switch: `CTE_JAX_EXAMPLE_SIZE=small` uses the 9-vessel synthetic network;
# the default uses case d of the built-in network.

# %%
import os

import jax
import jax.numpy as jnp
import numpy as np

import cte_jax  # noqa: F401  (float64)
from cte_jax.case_model import case_model, scenario
from cte_jax.commands.infer import make_fit_problem, select_parameters
from cte_jax.inflow import Inflow
from cte_jax.network import Network
from cte_jax.scenarios import Lesion, build_case
from cte_jax.sensitivity import SensitivityProblem, case_parameters
from cte_jax.solver import SolverSettings
from cte_jax.treatment.inference import fit

SMALL = os.environ.get("CTE_JAX_EXAMPLE_SIZE", "full") == "small"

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
    steps = 8192
    cm = case_model(build_case(net, "d", lesions), inflow=inflow, steps_per_period=steps)
    settings = SolverSettings(steps_per_period=steps, samples_per_period=32, block_samples=16,
                              fixed_periods=2)
else:
    steps = 16384
    cm = scenario("d", steps_per_period=steps)
    settings = SolverSettings(steps_per_period=steps, samples_per_period=256, fixed_periods=6)

ps = case_parameters(cm, ("severity", "k_la", "z_trm"), steps_per_period=steps)
# Z_trm of the trees below the lesions is left at its value: behind case d's
# obstructions MPA data barely see it (a fit including it on the small network gave
# 7.7e7 ± 4.0e10 against a true 5e9 and did not converge in 64 steps).
# On the small network Z_trm ≲ 1e9 g cm⁻⁴ s⁻¹ (the case's nominal 1e8) barely reaches the
# MPA (×2 moves mPAP by ~0.01 mmHg): it is fitted around 1e10 there, where it is
# identifiable. On the built-in network it is not identifiable at 1e8 either (the
# Laplace SE of Z_trm[other] alone is 0.8 × its value; a fit of severity[0] and it
# ran 64 steps to 5.5e6 ± 6.4e8): the full size fits the large-artery stiffness k3
# instead (SE 0.16 % of its value).
if SMALL:
    names = ["severity[0]", "z_trm[other]"]
    idx = select_parameters(ps, names)
    start = np.array([ps.theta0[idx[0]], 1e10])
    truth = start * np.array([0.9, 2.0])
    lower, upper = np.array([0.0, 1e5]), np.array([0.99, 1e12])
else:
    names = ["severity[0]", "k3_la"]
    idx = select_parameters(ps, names)
    start = ps.theta0[idx]
    # A ring at 0.81 moves MPA data far less than at 0.9 (the Young–Tsai loss grows
    # like (A0/A_s − 1)²): a fit to data made at 0.81 drifted at nearly constant loss
    # and converged only linearly. The true severity is taken above θ₀ instead.
    truth = start * np.array([1.03, 1.2])
    lower, upper = np.array([0.0, 0.0]), np.array([0.99, np.inf])

# %% [markdown]
# ## Synthetic measurements

# %%
prob = SensitivityProblem(ps, settings)
_, _, predictions = make_fit_problem(prob, idx, {"mpap": (0.0, 1.0)})
pred = {k: np.asarray(v) for k, v in jax.jit(predictions)(jnp.asarray(truth)).items()}
rng = np.random.default_rng(7)
sigma = {"mpap": 0.3, "p_sys": 0.5, "p_dia": 0.5, "p_mpa": 0.5, "lpa_fraction": 0.005}
measurements = {k: (pred[k] + s * rng.normal(size=np.shape(pred[k])), s) for k, s in sigma.items()}
print({k: float(np.mean(v[0])) for k, v in measurements.items()})

# %% [markdown]
# ## Fit (bounded Levenberg–Marquardt) and Laplace uncertainty

# %%
residual, targets, _ = make_fit_problem(prob, idx, measurements)
# Tolerances 1e-8: optimistix stops when every whitened residual changes by less than
# atol + rtol·|r_i|, and at fit's default 1e-10 that is the residuals' round-off floor
# (Newton solves over six periods of steps): at full size the iterate settled to 1e-9
# after five steps, then steps were rejected without terminating. A change of 1e-8 is
# 1e-8 of a measurement SD, and the standard errors are ~1e-2 relative.
res = fit(residual, start, bounds=(lower, upper), scale_covariance=False, max_steps=64,
          rtol=1e-8, atol=1e-8, verbose=not SMALL)
print(res.summary(names))
z = (res.theta - truth) / res.standard_errors
for nm, tr, est, se, zz in zip(names, truth, res.theta, res.standard_errors, z):
    print(f"{nm:>18}: truth {tr:.5g}, estimate {est:.5g} ± {se:.3g} ({zz:+.2f} SE)")
assert res.converged and np.all(np.abs(z) < 3)
