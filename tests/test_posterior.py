"""NUTS posterior sampling and its diagnostics (cte_jax.treatment.posterior).

Every check is against a known answer: the diagnostics on synthetic chains with
known ESS / R̂ (iid normal draws, AR(1) chains with ESS = n(1 − φ)/(1 + φ), chains
with shifted means or scales), the log-Jacobian and priors against autodiff and
scipy, the potential's gradient against plain reverse mode and central differences,
and the sampler against closed-form posteriors: a linear-Gaussian model with a
normal prior (conjugate), and prior-only problems whose draws must follow the prior
through every transform kind (which fails if a Jacobian term is wrong). Monte-Carlo
tolerances come from the reported ESS.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import cte_jax  # noqa: F401  (float64)
from cte_jax.treatment.inference import BoundTransform
from cte_jax.treatment.posterior import (
    Prior,
    calibrate,
    ess_bulk,
    ess_tail,
    log_abs_det_jacobian,
    potential_energy,
    rank_uniformity,
    read_draws,
    resolve_priors,
    rhat,
    sample_posterior,
    sample_prior,
    write_draws,
)

# ----------------------------------------------------------------------------- diagnostics


def _ar1(rng, phi, chains, n):
    x = np.zeros((chains, n))
    e = rng.normal(size=(chains, n)) * np.sqrt(1 - phi**2)
    x[:, 0] = rng.normal(size=chains)
    for t in range(1, n):
        x[:, t] = phi * x[:, t - 1] + e[:, t]
    return x


def test_diagnostics_on_chains_with_known_answers():
    rng = np.random.default_rng(0)
    c, n = 4, 2000
    iid = rng.normal(size=(c, n, 2))
    s = c * n
    # (the autocorrelation-sum estimator scatters by ~8 % at this size)
    assert np.all(np.abs(ess_bulk(iid) / s - 1) < 0.2), ess_bulk(iid)
    assert np.all(np.abs(ess_tail(iid) / s - 1) < 0.25), ess_tail(iid)
    assert np.all(rhat(iid) < 1.005)
    # AR(1): ESS = n (1 − φ)/(1 + φ)
    phi = 0.8
    ar = _ar1(rng, phi, c, n)
    expect = s * (1 - phi) / (1 + phi)
    assert abs(float(ess_bulk(ar)) / expect - 1) < 0.25, (ess_bulk(ar), expect)
    assert float(rhat(ar)) < 1.02
    # shifted means: R̂ ≫ 1
    shifted = iid[..., 0] + np.arange(c)[:, None] * 1.0
    assert float(rhat(shifted)) > 1.2
    # same mean, different scales: the bulk R̂ barely moves, the folded one does
    scaled = iid[..., 0] * np.array([1.0, 1.0, 3.0, 3.0])[:, None]
    assert float(rhat(scaled)) > 1.05
    # a chain stuck at a constant gives nan ESS, not a number
    assert np.isnan(ess_bulk(np.ones((2, 10)))).all()
    with pytest.raises(ValueError, match="chains"):
        rhat(np.zeros((2, 3)))


def test_ess_of_very_short_chains_keeps_stans_bound():
    """2 chains × 4 draws (the shortest run `sample_posterior` allows; split halves of 2
    draws): numpyro's autocorrelation sum gave ESS −4 (bulk) and −1.8e16 (tail) for
    these antithetic chains and 16–22 for random ones; with Stan's bound
    τ ≥ 1/log10(S) every ESS lies in (0, S·log10 S]."""
    bound = 8 * np.log10(8)
    anti = np.array([[0.0, 3.0, 1.0, 2.0], [3.0, 0.0, 2.0, 1.0]])
    rng = np.random.default_rng(0)
    for x in (anti, *(rng.normal(size=(2, 4)) for _ in range(5))):
        for e in (float(ess_bulk(x)), float(ess_tail(x))):
            assert 0 < e <= bound * (1 + 1e-12), e
    assert float(ess_bulk(anti)) == pytest.approx(bound, rel=1e-12)


# ----------------------------------------------------------------------------- pieces


def test_log_jacobian_and_priors():
    lo = np.array([0.0, 1.0, -np.inf, -np.inf])
    hi = np.array([1.0, np.inf, 5.0, np.inf])
    tr = BoundTransform.from_bounds(lo, hi, np.array([0.3, 1e8, -2.0, 7.0]))
    u = jnp.array([0.4, -1.3, 2.1, 0.7])
    np.testing.assert_allclose(np.asarray(log_abs_det_jacobian(tr, u)),
                               np.log(np.asarray(jnp.diag(jax.jacfwd(tr.to_theta)(u)))),
                               rtol=1e-12)
    big = jnp.array([60.0, -60.0, 60.0, -60.0]) * 10
    assert np.all(np.isfinite(np.asarray(log_abs_det_jacobian(tr, big))))
    # log priors against scipy, up to a constant: differences between two points
    pri = [Prior("loguniform", 1.0, 100.0), Prior("normal", loc=2.0, scale=0.5),
           Prior("lognormal", loc=1.0, scale=0.3), None]
    pset, plo, phi = resolve_priors(pri, [0, -np.inf, 0, -10], [np.inf, np.inf, np.inf, 10], 4)
    np.testing.assert_array_equal(plo, [1.0, -np.inf, 0.0, -10.0])
    np.testing.assert_array_equal(phi, [100.0, np.inf, np.inf, 10.0])
    a, b = np.array([3.0, 1.7, 2.5, -3.0]), np.array([40.0, 2.9, 3.5, 4.0])
    ref = [stats.loguniform(1, 100), stats.norm(2.0, 0.5), stats.lognorm(0.3, scale=np.e),
           stats.uniform(-10, 20)]
    for i in range(4):
        pa = Prior() if pri[i] is None else pri[i]
        one, *_ = resolve_priors([pa], plo[i:i + 1], phi[i:i + 1], 1)
        got = float(one.log_prob(jnp.asarray(b[i:i + 1])) - one.log_prob(jnp.asarray(a[i:i + 1])))
        want = ref[i].logpdf(b[i]) - ref[i].logpdf(a[i])
        assert got == pytest.approx(want, abs=1e-12), i
    assert float(pset.log_prob(jnp.asarray(b)) - pset.log_prob(jnp.asarray(a))) == pytest.approx(
        sum(r.logpdf(y) - r.logpdf(x) for r, x, y in zip(ref, a, b)), abs=1e-12)


def test_prior_and_bound_errors():
    with pytest.raises(ValueError, match="unknown"):
        Prior("gamma")
    with pytest.raises(ValueError, match="loc"):
        Prior("normal", loc=1.0)
    with pytest.raises(ValueError, match="scale > 0"):
        Prior.from_dict({"kind": "lognormal", "loc": 1.0, "scale": -1.0})
    with pytest.raises(ValueError, match="unknown prior key"):
        Prior.from_dict({"kind": "uniform", "mean": 1.0})
    with pytest.raises(ValueError, match="loguniform"):
        resolve_priors([Prior("loguniform")], [0.0], [np.inf], 1)
    with pytest.raises(ValueError, match="do not overlap"):
        resolve_priors([Prior("uniform", 5.0, 6.0)], [0.0], [1.0], 1)
    with pytest.raises(ValueError, match="draws must be"):
        sample_posterior(_lin_residual, np.zeros(2), args=_Y, draws=2)
    with pytest.raises(ValueError, match="not strictly inside"):
        sample_posterior(_lin_residual, np.array([0.0, 20.0]), bounds=(-10, 10), args=_Y)
    assert Prior.from_dict({"kind": "normal", "loc": 1, "scale": 2}).to_dict() == {
        "kind": "normal", "loc": 1.0, "scale": 2.0}


# ----------------------------------------------------------------------------- linear Gaussian

_RNG = np.random.default_rng(3)
_A = _RNG.normal(size=(12, 2)) * np.array([1.0, 0.5])
_SIG = 0.8
_TRUE = np.array([0.7, -1.2])
_Y = jnp.asarray(_A @ _TRUE + _SIG * _RNG.normal(size=12))
_M0, _S0 = np.array([0.0, 0.0]), np.array([1.0, 2.0])  # normal prior
_TRACES = {"n": 0}


def _lin_residual(theta, y):
    _TRACES["n"] += 1
    return (jnp.asarray(_A) @ theta - y) / _SIG


def _exact(y):
    prec = _A.T @ _A / _SIG**2 + np.diag(1 / _S0**2)
    cov = np.linalg.inv(prec)
    return cov @ (_A.T @ np.asarray(y) / _SIG**2 + _M0 / _S0**2), cov


def test_potential_gradient_is_exact_under_jit_and_vmap():
    """∇U of the forward-mode rule (eq. 2) = plain reverse mode = central differences."""
    pri = [Prior("normal", loc=0.0, scale=1.0), Prior("lognormal", loc=0.0, scale=1.0)]
    pset, lo, hi = resolve_priors(pri, [-5.0, 0.0], [5.0, np.inf], 2)
    tr = BoundTransform.from_bounds(lo, hi, np.array([0.5, 1.5]))

    def plain(u):
        th = tr.to_theta(u)
        r = (jnp.asarray(_A) @ th - _Y) / _SIG
        return 0.5 * r @ r - pset.log_prob(th) - jnp.sum(jnp.log(tr.derivative(u)))

    def U(u):
        return potential_energy(_lin_residual, u, tr, pset, _Y)

    us = jnp.array([[0.3, -0.2], [-1.0, 0.8], [2.0, 1.5]])
    v, g = jax.jit(jax.vmap(jax.value_and_grad(U)))(us)
    v0, g0 = jax.jit(jax.vmap(jax.value_and_grad(plain)))(us)
    np.testing.assert_allclose(np.asarray(v), np.asarray(v0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g0), rtol=1e-10)
    h = 1e-6
    e = h * jnp.eye(2)
    Uv = jax.jit(jax.vmap(U))
    fd = (np.asarray(Uv(us[0] + e)) - np.asarray(Uv(us[0] - e))) / (2 * h)
    np.testing.assert_allclose(np.asarray(g[0]), fd, rtol=1e-6)


_PRIORS = [Prior("normal", loc=m, scale=s) for m, s in zip(_M0, _S0)] + [
    Prior("lognormal", loc=1.0, scale=0.5), Prior("loguniform", 1.0, 100.0),
    Prior("normal", loc=3.0, scale=2.0), Prior("normal", loc=0.0, scale=1.0)]
_BOUNDS = ([-20.0, -20.0, 0.0, 0.0, -np.inf, -np.inf], [20.0, 20.0, np.inf, np.inf, np.inf, 0.0])
_START = np.array([0.1, 0.1, 2.0, 10.0, 3.0, -0.5])


def _joint_residual(theta, y):
    """The linear-Gaussian residual of θ[:2]; θ[2:] enter no residual (prior only)."""
    _TRACES["n"] += 1
    return (jnp.asarray(_A) @ theta[:2] - y) / _SIG + 0.0 * jnp.sum(theta[2:])


def _sample(y, seed, progress=None):
    return sample_posterior(_joint_residual, _START, bounds=_BOUNDS, priors=_PRIORS, args=y,
                            chains=4, warmup=300, draws=500, seed=seed, progress=progress)


@pytest.fixture(scope="module")
def joint():
    seen = []
    return _sample(_Y, 1, progress=lambda *a: seen.append(a)), seen


def test_linear_gaussian_posterior_matches_the_conjugate_answer(joint):
    """r = (Aθ − y)/σ with a normal prior and wide bounds: the posterior is
    N(μ, Σ) in closed form. Means within 4 SD/√ESS, SDs and the correlation within
    their Monte-Carlo error; a second data set reuses the compilation."""
    res, seen = joint
    mu, cov = _exact(_Y)
    sd = np.sqrt(np.diag(cov))
    assert res.theta.shape == (4, 500, 6) and res.log_density.shape == (4, 500)
    assert res.divergences == 0 and np.all(res.rhat < 1.01), res.rhat
    ess = res.ess_bulk[:2]
    assert np.all(ess > 400), ess
    assert np.all(np.abs(res.mean[:2] - mu) < 4 * sd / np.sqrt(ess)), (res.mean, mu)
    assert np.all(np.abs(res.sd[:2] / sd - 1) < 4 * np.sqrt(0.5 / ess)), (res.sd, sd)
    rho, rho_s = cov[0, 1] / sd.prod(), res.covariance[0, 1] / res.sd[:2].prod()
    assert abs(rho_s - rho) < 4 * (1 - rho**2) / np.sqrt(ess.min()), (rho_s, rho)
    # the blocks are independent a posteriori
    assert np.all(np.abs(np.corrcoef(res.flat, rowvar=False)[:2, 2:]) < 4 / np.sqrt(ess.min()))
    q = res.quantiles()
    np.testing.assert_allclose(q[1, :2], mu, atol=float(4 * sd.max() / np.sqrt(ess.min())))
    # log_density is −U(u) of eq. 1 at the draws
    pset, _, _ = resolve_priors(_PRIORS, *_BOUNDS, 6)
    U = jax.jit(jax.vmap(lambda u: potential_energy(_joint_residual, u, res.transform, pset, _Y)))
    np.testing.assert_allclose(res.log_density[0, :5],
                               -np.asarray(U(jnp.asarray(res.unconstrained[0, :5]))), rtol=1e-10)
    # progress: one call per block, warmup then sampling, ending at the totals
    phases = [(p, d, t) for p, d, t, _ in seen]
    assert phases[0][0] == "warmup" and phases[-1] == ("sampling", 500, 500)
    assert ("warmup", 300, 300) in phases
    assert res.status()[0] == "ok", res.status()
    # new data, same function and settings: no new trace of the residual
    n = _TRACES["n"]
    y2 = _Y + 1.0
    res2 = _sample(y2, 2)
    assert _TRACES["n"] == n
    mu2, _ = _exact(y2)
    assert np.all(np.abs(res2.mean[:2] - mu2) < 4 * sd / np.sqrt(res2.ess_bulk[:2]))
    # data that make the potential non-finite: a clear error after the (cached) init
    with pytest.raises(ValueError, match="not finite at the start of chain"):
        _sample(_Y.at[0].set(jnp.nan), 3)


def test_prior_only_draws_follow_the_prior_through_every_transform(joint):
    """θ[2:] have no data: their draws must follow the prior. Lognormal on (0, ∞)
    (softplus map), loguniform on (1, 100) (logit), normal on (−∞, ∞) (affine),
    half-normal on (−∞, 0) (upper softplus): a missing or wrong log-Jacobian shifts
    these."""
    res, _ = joint
    assert res.transform.kinds == (0, 0, 1, 0, 3, 2)
    x = res.flat[:, 2:]
    ess = res.ess_bulk[2:]
    checks = [  # (statistic of the draws, exact mean, exact SD)
        (np.log(x[:, 0]), 1.0, 0.5),
        (np.log(x[:, 1]), np.log(100) / 2, np.log(100) / np.sqrt(12)),
        (x[:, 2], 3.0, 2.0),
        (x[:, 3], -np.sqrt(2 / np.pi), np.sqrt(1 - 2 / np.pi)),
    ]
    for i, (stat, exact, sd) in enumerate(checks):
        assert abs(stat.mean() - exact) < 4 * sd / np.sqrt(ess[i]), (i, stat.mean(), exact)
        assert abs(stat.std() / sd - 1) < 4 * np.sqrt(0.5 / ess[i]) + 0.05, (i, stat.std(), sd)
    assert np.all(x[:, 1] > 1) and np.all(x[:, 1] < 100) and np.all(x[:, 3] < 0)


# ----------------------------------------------------------------------------- calibration


def test_sample_prior_matches_the_truncated_laws():
    pri = [Prior("normal", loc=1.0, scale=2.0), Prior("lognormal", loc=0.5, scale=0.4),
           Prior("loguniform", 2.0, 50.0), Prior("uniform", -1.0, 3.0)]
    lo, hi = [0.0, 1.0, 0.0, -5.0], [np.inf, 3.0, np.inf, 5.0]
    x = sample_prior(pri, lo, hi, 40000, np.random.default_rng(0))
    ref = [stats.truncnorm((0 - 1) / 2, np.inf, loc=1, scale=2),
           stats.truncnorm((0 - 0.5) / 0.4, (np.log(3) - 0.5) / 0.4, loc=0.5, scale=0.4),
           stats.uniform(np.log(2), np.log(50) - np.log(2)), stats.uniform(-1, 4)]
    stat = [x[:, 0], np.log(x[:, 1]), np.log(x[:, 2]), x[:, 3]]
    for i in range(4):
        m, v = ref[i].stats()
        assert abs(stat[i].mean() - m) < 4 * np.sqrt(v / x.shape[0]), i
        assert abs(stat[i].var() / v - 1) < 0.05, i
    assert x[:, 1].min() >= 1.0 and x[:, 1].max() <= 3.0 and x[:, 0].min() >= 0
    with pytest.raises(ValueError, match="improper"):
        sample_prior([Prior()], [0.0], [np.inf], 3, np.random.default_rng(0))


def test_rank_uniformity_is_the_chi2_test():
    ranks = np.array([[0, 99], [10, 99], [25, 50], [99, 3], [47, 48], [63, 70]])
    c2, pv = rank_uniformity(ranks, 99, 5)
    for j in range(2):
        counts = np.bincount(ranks[:, j] // 20, minlength=5)
        ref = stats.chisquare(counts)
        assert c2[j] == pytest.approx(ref.statistic) and pv[j] == pytest.approx(ref.pvalue)
    with pytest.raises(ValueError, match="divisible"):
        rank_uniformity(ranks, 99, 7)


def test_calibrate_ranks_the_truths_among_the_draws(joint):
    """Three SBC data sets of the joint problem (the compiled sampler of the fixture):
    θ* are the prior draws of the seed, ranks lie in 0…99 and all runs are usable."""
    def simulate(theta, rng):
        return jnp.asarray(_A @ theta[:2] + _SIG * rng.normal(size=_A.shape[0]))

    seen = []
    res = calibrate(_joint_residual, simulate, _PRIORS, bounds=_BOUNDS, datasets=3, seed=7,
                    theta0=_START, chains=4, warmup=300, chain_draws=500,
                    progress=lambda *a: seen.append(a))
    truths = sample_prior(_PRIORS, *_BOUNDS, 3, np.random.default_rng(7))
    np.testing.assert_array_equal(res.truths, truths)
    assert res.ranks.shape == (3, 6) and res.ranks.min() >= 0 and res.ranks.max() <= 99
    assert res.ok.all() and np.all(res.max_rhat < 1.05)
    assert [d for d, _, _ in seen] == [1, 2, 3]
    assert res.seconds[0] < 15  # no new compilation (the fixture's sampler)


# ----------------------------------------------------------------------------- files


def test_draws_files_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    th = rng.normal(size=(3, 7, 2)) * np.array([1.0, 1e9])
    ld = rng.normal(size=(3, 7))
    dv = rng.random((3, 7)) < 0.2
    names = ("z_trm[downstream]", "severity[0]")
    write_draws(tmp_path, names, th, ld, dv)
    with np.load(tmp_path / "draws.npz") as z:
        assert sorted(z.files) == ["diverging", "log_density", "names", "theta"]
        assert z["names"].tolist() == list(names) and z["diverging"].dtype == bool
        np.testing.assert_array_equal(z["theta"], th)
    head = (tmp_path / "draws.csv").read_text().splitlines()
    assert head[0] == "chain,draw,z_trm[downstream],severity[0]" and len(head) == 1 + 21
    assert head[1].startswith("0,0,") and head[-1].startswith("2,6,")
    for f in ("draws.npz", "draws.csv"):
        n2, t2 = read_draws(tmp_path / f)
        assert n2 == names
        np.testing.assert_array_equal(t2, th)
    with pytest.raises(ValueError, match="do not match"):
        write_draws(tmp_path, names[:1], th, ld, dv)
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="header"):
        read_draws(tmp_path / "bad.csv")


# ----------------------------------------------------------------------------- physics (slow)


@pytest.mark.slow
def test_nuts_agrees_with_laplace_on_the_small_lesion_network():
    """Severity of the first ring of the 9-vessel lesion model of `test_lesion_solver.py`
    (Windkessel outlets, T/2048, one period from rest) from noisy mean, systolic and
    diastolic MPA pressure: the posterior is near-Gaussian, so NUTS and the Laplace
    approximation of `fit` (known σ) agree — means within 0.2 SD, SDs within 20 %.
    Measured: 0.8077 ± 0.0092 against 0.8087 ± 0.0083 (0.13 SD, ratio 1.12); ~20 min
    at load 7–8 on the shared 2-core machine."""
    from test_lesion_solver import lesion_model

    from cte_jax.case_model import mpa_mean_mmhg, with_lesion_values
    from cte_jax.solver import SolverSettings, simulate
    from cte_jax.treatment.inference import fit

    m0 = lesion_model(severity=(0.8, 0.9))
    settings = SolverSettings(steps_per_period=2048, samples_per_period=32, block_samples=16,
                              fixed_periods=1)
    sig = jnp.array([0.3, 0.5, 0.5])

    def predict(theta):
        m = with_lesion_values(m0, severity=jnp.stack([theta[0], jnp.asarray(0.9)]))
        sol = simulate(m, settings=settings)
        p = sol.p_mmhg()[:, 1, 0]
        return jnp.stack([mpa_mean_mmhg(m, sol), jnp.max(p), jnp.min(p)])

    def residual(theta, y):
        return (predict(theta) - y) / sig

    truth = 0.82
    y = np.asarray(jax.jit(predict)(jnp.array([truth])))
    y = jnp.asarray(y + np.asarray(sig) * np.random.default_rng(5).normal(size=3))
    lap = fit(residual, np.array([0.75]), bounds=(0.0, 0.99), args=y, scale_covariance=False,
              atol=1e-8)
    assert lap.converged, lap.message
    post = sample_posterior(residual, np.array([0.75]), bounds=(0.0, 0.99), args=y, chains=4,
                            warmup=100, draws=150, seed=0, max_tree_depth=4)
    print(post.summary(), lap.summary(), sep="\n")
    assert post.divergences == 0 and post.rhat[0] < 1.05
    sd_lap = lap.standard_errors[0]
    assert abs(post.mean[0] - lap.theta[0]) < 0.2 * sd_lap, (post.mean, lap.theta, sd_lap)
    assert abs(post.sd[0] / sd_lap - 1) < 0.2, (post.sd, sd_lap)


@pytest.mark.slow
def test_sbc_benchmark_runs_with_few_datasets(tmp_path, capsys):
    """`benchmarks/sbc.py` end to end with 2 data sets per problem (both compile)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "sbc.py"
    spec = importlib.util.spec_from_file_location("sbc_bench", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--datasets", "2", "--chains", "2", "--warmup", "50", "--chain-draws",
                     "50", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "linear: 2 data sets" in out and "windkessel: 2 data sets" in out
    import json

    data = json.loads((tmp_path / "sbc.json").read_text())
    assert [r["problem"] for r in data["results"]] == ["linear", "windkessel"]
    assert np.asarray(data["results"][1]["ranks"]).shape == (2, 3)
    assert (tmp_path / "sbc_linear.png").stat().st_size > 0


def test_infer_nuts_outputs_of_a_converged_run(joint, tmp_path, capsys):
    """The output stage of `infer --method nuts` (`commands._posterior.run_nuts`) on the
    joint problem (the fixture's compiled sampler): status ok → exit 0, `draws.npz` /
    `draws.csv` in the contract layout, `posterior.json` with the estimates, both
    figures, one progress line per block."""
    import argparse
    import io
    import json

    from cte_jax.commands._posterior import run_nuts
    from cte_jax.commands._progress import Progress

    names = ["severity[0]", "z_trm[other]", "k3_sa[other]", "k3_sa[downstream]", "radius[3]",
             "k2_la"]
    args = argparse.Namespace(chains=4, warmup=300, draws=500, seed=1, max_tree_depth=10,
                              out=str(tmp_path / "post"), overwrite=False, json=False)
    stream = io.StringIO()
    prog = Progress("infer", stream=stream, tty=False)

    def predict(theta):
        return {"mpap": jnp.asarray(_A) @ theta[:2]}

    rc = run_nuts(args, prog, {"scenario": "test"}, names, list(_START), list(_BOUNDS[0]),
                  list(_BOUNDS[1]), _PRIORS, _joint_residual, None, predict,
                  {"mpap": (np.asarray(_Y), np.full(12, _SIG))}, 0.0, data=_Y)
    assert rc == 0
    out = tmp_path / "post"
    post = json.loads((out / "posterior.json").read_text())
    assert post["status"] == "ok" and post["parameters"] == names
    with np.load(out / "draws.npz") as z:
        assert z["names"].tolist() == names and z["theta"].shape == (4, 500, 6)
        np.testing.assert_allclose(post["mean"], z["theta"].reshape(-1, 6).mean(axis=0))
        np.testing.assert_allclose(post["q50"], np.median(z["theta"].reshape(-1, 6), axis=0))
    mu, _ = _exact(_Y)
    assert np.all(np.abs(np.asarray(post["mean"][:2]) - mu) < 4 * np.asarray(post["sd"][:2])
                  / np.sqrt(np.asarray(post["ess_bulk"][:2])))
    assert (out / "draws.csv").read_text().splitlines()[0] == "chain,draw," + ",".join(names)
    assert not (out / "draws_failed.npz").exists()
    assert (out / "trace.png").stat().st_size > 0 and (out / "pair.png").stat().st_size > 0
    lines = stream.getvalue().splitlines()
    assert sum("cte-jax infer: warmup " in ln for ln in lines) == 10
    assert sum("cte-jax infer: sampling " in ln for ln in lines) == 17
    assert "sampling 500/500 iterations (4 chains)" in lines[-1] and "ETA" in lines[-1]
    assert "status: ok" in capsys.readouterr().out
