"""Benchmark: simulation-based calibration (SBC) of the NUTS posterior sampler.

[`calibrate`][cte_jax.treatment.posterior.calibrate] (Talts et al. 2018): for each of
`--datasets` data sets a true θ* is drawn from the prior, data are simulated at θ*,
[`sample_posterior`][cte_jax.treatment.posterior.sample_posterior] draws the posterior
(one compilation for all data sets), the draws are thinned evenly to L = 99, and the
rank of θ*_i among them is recorded. A correct sampler gives ranks uniform on 0…99;
the script prints a χ² test of the 10-bin rank histogram per parameter (p-values
should not be small: with several parameters one in ~20 below 0.05 is chance), the
cost, and writes the rank histograms (`sbc_<problem>.png`) and the numbers
(`sbc.json`) to `--out`.

Problems (`--problem`):

- `linear`: r = (Aθ − y)/σ, θ ∈ ℝ², A fixed 12 × 2, σ = 0.8, normal priors
  N(0, 1), N(0, 2²) within (−20, 20) — the conjugate problem of the tests;
- `windkessel`: the three-element Windkessel of `tests/test_inference.py` (p(t) of a
  half-sine inflow, 64 samples, σ = 1 mmHg), θ = (R1, R2, C) with lognormal priors
  (median 0.03, 0.17 mmHg s/ml, 2 ml/mmHg; SD of ln θ 0.3) and one-sided bounds θ > 0
  — nonlinear, through the softplus transform and its Jacobian.

The small lesion network is not run: one gradient evaluation (a forward run with its
forward-mode Jacobian) costs ~1 s on the shared 2-core machine, ~10 minutes of NUTS
per data set, so 50 data sets would take over 8 hours.

Usage:
    python benchmarks/sbc.py [--problem linear|windkessel|both] [--datasets 200]
        [--chains 2] [--warmup 300] [--chain-draws 250] [--seed 0] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402

import cte_jax  # noqa: E402, F401  (float64)
from cte_jax.treatment.posterior import Prior, calibrate  # noqa: E402

# ----------------------------------------------------------------------------- problems

_RNG = np.random.default_rng(3)
_A = _RNG.normal(size=(12, 2)) * np.array([1.0, 0.5])
_SIG = 0.8


def _lin_residual(theta, y):
    return (jnp.asarray(_A) @ theta - y) / _SIG


def _lin_simulate(theta, rng):
    return jnp.asarray(_A @ theta + _SIG * rng.normal(size=_A.shape[0]))


T_PERIOD, N_T, SIG_WK = 0.85, 64, 1.0
_t = np.arange(N_T) * T_PERIOD / N_T
_Q = jnp.fft.rfft(jnp.asarray(np.where(_t < 0.3, 356.0 * np.sin(np.pi * _t / 0.3), 0.0)))
_OMEGA = jnp.asarray(2 * np.pi * np.fft.rfftfreq(N_T, T_PERIOD / N_T))


def _windkessel(theta):
    r1, r2, c = theta[0], theta[1], theta[2]
    return jnp.fft.irfft((r1 + r2 / (1 + 1j * _OMEGA * r2 * c)) * _Q, n=N_T)


def _wk_residual(theta, y):
    return (_windkessel(theta) - y) / SIG_WK


def _wk_simulate(theta, rng):
    return jnp.asarray(np.asarray(_windkessel(jnp.asarray(theta))) + SIG_WK * rng.normal(size=N_T))


PROBLEMS = {
    "linear": dict(residual=_lin_residual, simulate=_lin_simulate, names=("a", "b"),
                   priors=[Prior("normal", loc=0.0, scale=1.0), Prior("normal", loc=0.0, scale=2.0)],
                   bounds=(np.full(2, -20.0), np.full(2, 20.0))),
    "windkessel": dict(residual=_wk_residual, simulate=_wk_simulate, names=("R1", "R2", "C"),
                       priors=[Prior("lognormal", loc=float(np.log(v)), scale=0.3)
                               for v in (0.03, 0.17, 2.0)],
                       bounds=(np.zeros(3), np.full(3, np.inf))),
}


def run(problem: str, datasets: int, chains: int, warmup: int, chain_draws: int, seed: int,
        quiet: bool = False) -> dict:
    """SBC of one problem; returns its numbers (ranks, χ², p-values, cost)."""
    pr = PROBLEMS[problem]
    t0 = time.perf_counter()

    def progress(done, total, secs):
        if not quiet and (done == 1 or done % 10 == 0 or done == total):
            print(f"  {problem}: data set {done}/{total} ({secs:.2f} s)", flush=True)

    res = calibrate(pr["residual"], pr["simulate"], pr["priors"], bounds=pr["bounds"],
                    datasets=datasets, draws=99, bins=10, seed=seed, chains=chains,
                    warmup=warmup, chain_draws=chain_draws, progress=progress)
    total = time.perf_counter() - t0
    return {
        "problem": problem, "names": list(pr["names"]), "datasets": datasets,
        "chains": chains, "warmup": warmup, "chain_draws": chain_draws, "thinned_draws": 99,
        "bins": 10, "n_ok": int(res.ok.sum()), "chi2": res.chi2.tolist(),
        "p_value": res.p_value.tolist(), "max_rhat": float(res.max_rhat.max()),
        "ranks": res.ranks.tolist(), "ok": res.ok.tolist(), "first_dataset_s": float(res.seconds[0]),
        "later_dataset_s": float(np.mean(res.seconds[1:])) if datasets > 1 else None,
        "total_s": total,
    }  # fmt: skip


def figure(path: Path, out: dict) -> None:
    """Rank histograms (data sets whose run did not fail) with the 99 % band of a
    uniform histogram's bin counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import binom

    ranks = np.asarray(out["ranks"])[np.asarray(out["ok"], bool)]
    n, p = ranks.shape
    b = out["bins"]
    lo, hi = binom.ppf([0.005, 0.995], n, 1 / b)
    fig, ax = plt.subplots(1, p, figsize=(3.2 * p, 2.8), squeeze=False)
    for j in range(p):
        a = ax[0, j]
        a.axhspan(lo, hi, color="0.85", label="99 % band (uniform)")
        a.hist(ranks[:, j], bins=np.linspace(0, 100, b + 1), color="C0", edgecolor="w")
        a.set_title(f"{out['names'][j]}: χ² p = {out['p_value'][j]:.2f}")
        a.set_xlabel("rank of θ* among 99 draws")
    ax[0, 0].set_ylabel(f"data sets (of {n})")
    ax[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"SBC, {out['problem']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", choices=("linear", "windkessel", "both"), default="both")
    ap.add_argument("--datasets", type=int, default=200)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--chain-draws", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="directory for sbc.json and figures")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.chains * a.chain_draws < 99:
        ap.error("--chains x --chain-draws must be >= 99 (the thinned draws)")
    probs = ("linear", "windkessel") if a.problem == "both" else (a.problem,)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    results = []
    for prob in probs:
        out = run(prob, a.datasets, a.chains, a.warmup, a.chain_draws, a.seed, a.quiet)
        results.append(out)
        print(f"{prob}: {out['datasets']} data sets ({out['n_ok']} not failed), "
              f"{a.chains} chains x ({a.warmup} + {a.chain_draws}); first (compile) "
              f"{out['first_dataset_s']:.1f} s, then {out['later_dataset_s'] or 0:.2f} s each, "
              f"total {out['total_s']:.1f} s; max R-hat {out['max_rhat']:.3f}")
        for nm, c2, pv in zip(out["names"], out["chi2"], out["p_value"]):
            print(f"  {nm:>4}: chi2 {c2:6.2f} (df 9), p = {pv:.3f}")
        if a.out is not None:
            a.out.mkdir(parents=True, exist_ok=True)
            figure(a.out / f"sbc_{prob}.png", out)
    if a.out is not None:
        (a.out / "sbc.json").write_text(json.dumps({"load_1min": load, "results": results},
                                                   indent=1) + "\n")
    print(f"load average (1 min) at the end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
