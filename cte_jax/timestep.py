r"""The time step from the Courant number: dt = T/n with n chosen per model.

The Richtmyer two-step Lax–Wendroff scheme is stable for the Courant number
$\mathrm{CFL} = \max (|u| + c)\,\Delta t / h \le 1$ over every node (DESIGN.md §3);
the reference solver fixes $\Delta t = T/16384$ for every case, which is 3× smaller
than a soft normotensive network needs and close to the limit of a stiff CTEPH one.
[`courant_steps`][cte_jax.timestep.courant_steps] picks the **smallest number of steps
per period** n (a multiple of `multiple`, so the outlet kernels, which are sampled at
T/n, and the output samples stay exact) such that the Courant number *expected over the
run* is at most `target` × the stability limit:

$$ n = \Big\lceil \frac{T}{\text{multiple}} \cdot
       \frac{\text{margin}\ \max_v c_{0,v}/h_v}{\text{target}\cdot\mathrm{CFL}_{max}} \Big\rceil
       \cdot \text{multiple}, $$

with $c_{0,v} = \sqrt{(2/3)(Eh/r_0)_v/\rho}$ the wave speed at rest (A = A0, u = 0) and
$h_v$ the grid spacing of vessel v. The rest state underestimates the run's Courant
number (the flow adds |u|, the distension raises c); `margin` is that ratio measured
over the built-in and reference scenarios (`benchmarks/dt_auto.py`,
[`RUN_MARGIN`][cte_jax.timestep.RUN_MARGIN]). The solver's run-time CFL check
(`Status.CFL_VIOLATED`) remains the safety net: `cte-jax simulate --dt auto` reruns a
run that crosses it at a finer step ([`refined_steps`][cte_jax.timestep.refined_steps])
and says so.

Units: cgs (cm, s, g); the Courant number is dimensionless.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DEFAULT_TARGET",
    "RUN_MARGIN",
    "STEP_MULTIPLE",
    "courant_rate",
    "courant_steps",
    "placeholder_outlet",
    "refined_steps",
    "rest_courant",
]

DEFAULT_TARGET = 0.9
"""Largest Courant number aimed at, as a fraction of the stability limit."""
RUN_MARGIN = 1.1
"""Run-time over rest-state Courant number assumed by `courant_steps`: the largest
ratio measured over the built-in scenarios at T/16384 is 1.054 (normotensive; a 1.035,
b 1.039, c 1.051, d 1.024; `benchmarks/dt_auto.py`), rounded up with headroom."""
STEP_MULTIPLE = 1024
"""Steps per period are a multiple of this (the commands' output samples, 1024 per
period, must divide n)."""


def courant_rate(model) -> np.ndarray:
    """c₀/h per vessel (1/s) at rest: the Courant number is this times dt.

    Arguments:
        model: A concrete [`Model`][cte_jax.Model] (its outlet is not used).

    Returns:
        Host array [V].
    """
    ehr = np.asarray(model.ehr, dtype=float)
    c0 = np.sqrt((2.0 / 3.0) * ehr / float(model.rho))
    return c0 / np.asarray(model.grid_spacing(), dtype=float)


def rest_courant(model, steps_per_period: int) -> float:
    """Largest Courant number c₀·dt/h at rest with dt = T/steps_per_period."""
    return float(courant_rate(model).max() * model.inflow.period / int(steps_per_period))


def courant_steps(
    model,
    *,
    target: float = DEFAULT_TARGET,
    cfl_max: float = 1.0,
    margin: float = RUN_MARGIN,
    multiple: int = STEP_MULTIPLE,
) -> int:
    """The smallest n (a multiple of `multiple`) with margin·CFL_rest(T/n) ≤ target·cfl_max.

    Arguments:
        model: A concrete model (only the network, Eh/r0, ρ, the convention's grid and the
            inflow period are read, so a placeholder outlet will do).
        target: Fraction of the stability limit aimed at (0 < target ≤ 1).
        cfl_max: The stability limit (`SolverSettings.cfl_max`).
        margin: Expected run-time over rest Courant number (≥ 1).
        multiple: n is a multiple of this.

    Returns:
        Steps per period n ≥ `multiple`.

    Raises:
        ValueError: for a target outside (0, 1], a margin below 1, or a model with a
            non-positive or non-finite wave speed or grid spacing.
    """
    if not 0.0 < target <= 1.0:
        raise ValueError(f"the Courant target must be in (0, 1], got {target}")
    if not margin >= 1.0:
        raise ValueError(f"the run margin must be ≥ 1, got {margin}")
    rate = courant_rate(model)
    if not (np.all(np.isfinite(rate)) and np.all(rate > 0)):
        raise ValueError("wave speed / grid spacing must be positive and finite in every vessel")
    need = float(rate.max()) * float(model.inflow.period) * margin / (target * cfl_max)
    return max(1, math.ceil(need / multiple)) * int(multiple)


def refined_steps(steps: int, max_cfl: float, *, target: float = DEFAULT_TARGET,
                  cfl_max: float = 1.0, multiple: int = STEP_MULTIPLE) -> int:
    """Steps per period for a rerun of a run that reached Courant number `max_cfl` at `steps`.

    At least one `multiple` more than `steps`, and enough to bring `max_cfl` (taken to
    scale with dt) to `target`·`cfl_max`.
    """
    scale = float(max_cfl) / (target * cfl_max) if np.isfinite(max_cfl) else 2.0
    n = max(math.ceil(steps * scale / multiple) * multiple, steps + multiple)
    return int(n)


def placeholder_outlet(n_outlets: int):
    """A cheap outlet of the right size: for models only used to choose n."""
    import jax.numpy as jnp

    from .outlets import Windkessel

    one = jnp.ones(int(n_outlets))
    return Windkessel(r1=one, r2=one, compliance=one)
