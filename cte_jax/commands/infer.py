"""`cte-jax infer`: fit model parameters to measurements, or sample their posterior.

`--method lm` (default): [`fit`][cte_jax.treatment.inference.fit] (optimistix
Levenberg–Marquardt on the unconstrained variables, forward-mode Jacobians through a
fixed-period run) of the chosen parameters of a scenario model to the targets of a
JSON file, with Gauss–Newton/Laplace uncertainty.

`--method nuts`: [`sample_posterior`][cte_jax.treatment.posterior.sample_posterior]
(NumPyro's NUTS in the same unconstrained variables, `--chains` vmapped chains,
`--warmup` adaptation and `--draws` kept iterations each) of the posterior
p(θ | y) ∝ exp(−½‖(ŷ(θ) − y)/σ‖²) p(θ): the sigmas are the known measurement SDs
of a Gaussian likelihood, the priors those of the `parameters` block (default
uniform on the bounds, which must then be finite).

**Targets file** (JSON):

```json
{
  "targets": {
    "mpap":         {"value": 38.5, "sigma": 1.0},
    "p_sys":        {"value": 61.0, "sigma": 2.0},
    "p_dia":        {"value": 22.0, "sigma": 2.0},
    "lpa_fraction": {"value": 0.47, "sigma": 0.02},
    "p_mpa":        {"value": [ ...S numbers... ], "sigma": 1.5}
  },
  "parameters": {
    "z_trm[downstream]": {"initial": 5e7, "lower": 1e6, "upper": 1e10},
    "severity[0]": {"prior": {"kind": "normal", "loc": 0.8, "scale": 0.05}}
  }
}
```

`targets` names are those of
[`TARGET_NAMES`][cte_jax.sensitivity.TARGET_NAMES]: `mpap`, `p_sys`, `p_dia` (mmHg,
MPA mid-point), `p_mpa` (the MPA waveform in mmHg at the run's `--samples` output
samples of the last period), `lpa_fraction` (mean LPA / (LPA + RPA) flow), `r_mpa`,
`ffr[i]`. `sigma` > 0 is the measurement standard deviation (a scalar or, for
`p_mpa`, one per sample). The optional `parameters` block sets a starting value
and bounds per fitted parameter (default: the scenario's value, and
[`default_bounds`][cte_jax.sensitivity.default_bounds]), and, for `--method nuts`,
a `prior` ([`Prior`][cte_jax.treatment.posterior.Prior]: `kind` `uniform` or
`loguniform` with optional `lower`/`upper`, `normal` or `lognormal` with `loc` and
`scale`; the lognormal's of ln θ).

`lm` writes `fit.csv` (estimate, standard error, 95 % interval, start, bounds),
`covariance.csv`, `fit.json` (the fit, the predictions and residuals per target)
and `fit.png`. `nuts` writes `draws.npz` / `draws.csv` (the layout of
[`cte_jax.treatment.posterior`][cte_jax.treatment.posterior]), `posterior.json`
(mean, SD, 5/50/95 % quantiles, R̂, bulk/tail ESS, divergences, settings, times),
`trace.png` and `pair.png`.

**NUTS status and exit code.** ok: every R̂ ≤ 1.01, no divergence and every bulk
and tail ESS ≥ 100; warn (exit 0, the reason printed and in `posterior.json`): R̂ ≤
1.05 and at most 1 % of the draws divergent; failed (exit 1): anything worse, or a
non-finite draw — the draws are then written as `draws_failed.npz` /
`draws_failed.csv` for inspection, never as `draws.npz`, and no estimates are
tabulated.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ._common import CommandError, positive_int, print_json, write_json
from ._output import add_out_argument, atomic_output_dir, check_out_args
from ._progress import Progress, add_quiet_argument
from .sensitivity import add_model_arguments, build_models, periodic_start

NAME = "infer"
HELP = ("fit parameters (e.g. Z_trm and k3 per region, lesion severities) to measurements, "
        "or sample their posterior (--method nuts)")
EXAMPLE = ("cte-jax infer --scenario d --targets examples/targets_case_d.json "
           "--params z_trm,k3_sa --periods 6 --out fit/")


def read_targets(path) -> tuple[dict, dict]:
    """(measurements {name: (value, sigma)}, parameter options {name: dict}) of a targets file.

    Raises:
        CommandError: for an unreadable file, a missing `targets` block, or an entry
            without `value` and `sigma`.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise CommandError(f"{p}: cannot read targets file ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise CommandError(f"{p}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(data, dict) or not isinstance(data.get("targets"), dict) or not data["targets"]:
        raise CommandError(f"{p}: expected an object with a non-empty 'targets' object")
    meas = {}
    for name, entry in data["targets"].items():
        if not isinstance(entry, dict) or "value" not in entry or "sigma" not in entry:
            raise CommandError(f"{p}: target {name!r} needs 'value' and 'sigma'")
        meas[name] = (np.asarray(entry["value"], dtype=float), np.asarray(entry["sigma"], dtype=float))
    params = data.get("parameters", {}) or {}
    if not isinstance(params, dict):
        raise CommandError(f"{p}: 'parameters' must be an object")
    for name, opt in params.items():
        if not isinstance(opt, dict):
            raise CommandError(f"{p}: parameter {name!r} must be an object")
        if "prior" in opt:
            from ..treatment.posterior import Prior

            try:
                opt["prior"] = Prior.from_dict(opt["prior"])
            except ValueError as exc:
                raise CommandError(f"{p}: parameter {name!r}: {exc}") from None
    return meas, params


def _names(text: str) -> tuple[str, ...]:
    vals = tuple(x.strip() for x in text.split(",") if x.strip())
    if not vals:
        raise argparse.ArgumentTypeError("expected parameter names or groups")
    return vals


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    add_model_arguments(p)
    p.add_argument("--targets", required=True, metavar="FILE",
                   help="targets JSON file (see the command's documentation)")
    p.add_argument("--params", type=_names, required=True,
                   help="parameters to fit: groups (severity,k_perm,k_la,k_sa,k3_sa,z_trm,"
                   "radius) and/or names such as z_trm[downstream], severity[3]")
    p.add_argument("--method", choices=("lm", "nuts"), default="lm",
                   help="lm: Levenberg–Marquardt fit with Laplace uncertainty (default); nuts: "
                   "posterior draws by NUTS (priors from the targets file)")
    p.add_argument("--max-steps", type=positive_int, default=64,
                   help="Levenberg–Marquardt steps (64; lm)")
    p.add_argument("--known-sigma", action="store_true",
                   help="trust the sigmas (s² = 1) instead of scaling the covariance by the "
                   "residual variance (lm; nuts always takes the sigmas as known)")
    p.add_argument("--chains", type=positive_int, default=4,
                   help="NUTS chains, run vmapped as one computation (4; nuts)")
    p.add_argument("--warmup", type=positive_int, default=500,
                   help="NUTS warmup (adaptation) iterations per chain (500; nuts)")
    p.add_argument("--draws", type=positive_int, default=500,
                   help="NUTS kept draws per chain, ≥ 4 (500; nuts)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of NUTS (0; nuts)")
    p.add_argument("--max-tree-depth", type=positive_int, default=10,
                   help="NUTS tree depth limit: at most 2^depth − 1 leapfrog steps (each a "
                   "forward-mode Jacobian of the runs) per draw (10; nuts)")
    add_out_argument(p, help="write fit.csv, covariance.csv, fit.json, fit.png (lm) or "
                     "draws.npz, draws.csv, posterior.json, trace.png, pair.png (nuts)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_quiet_argument(p)


def select_parameters(ps, tokens):
    """Indices into θ of the parameters named by `tokens` (names or groups)."""
    idx = []
    for t in tokens:
        if t in ps.names:
            idx.append(ps.names.index(t))
        elif t in ps.groups:
            idx.extend(i for i, g in enumerate(ps.groups) if g == t)
        else:
            raise CommandError(f"unknown parameter {t!r}; available: {', '.join(ps.names)}")
    return sorted(set(idx))


def make_fit_problem(prob, idx, measurements):
    """(residual function r(θ_sub, args), Targets, θ⁰ full) for `fit`.

    The residuals are (prediction − value)/σ of the
    [`model_predictions`][cte_jax.sensitivity.model_predictions] of one fixed-period
    run at θ⁰ with the entries `idx` replaced by θ_sub.
    """
    import jax.numpy as jnp

    from ..sensitivity import model_predictions
    from ..solver import simulate
    from ..treatment.inference import Targets

    targets = Targets.from_dict(measurements)
    theta_full = jnp.asarray(prob.parameters.theta0)
    sel = jnp.asarray(np.asarray(idx, dtype=int))

    def predictions(theta_sub):
        m = prob.parameters.to_model(theta_full.at[sel].set(theta_sub))
        return model_predictions(m, simulate(m, settings=prob.settings))

    def residual(theta_sub, _args):
        return targets.residuals(predictions(theta_sub))

    return residual, targets, predictions


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    import jax.numpy as jnp

    from ..sensitivity import (
        GROUPS,
        TARGET_NAMES,
        SensitivityProblem,
        case_parameters,
        default_bounds,
    )
    from ..treatment.inference import fit

    if args.method == "nuts" and args.draws < 4:
        raise CommandError(f"--draws must be ≥ 4 (R-hat splits each chain), got {args.draws}")
    meas, popts = read_targets(args.targets)
    for name in meas:
        if name not in TARGET_NAMES and not name.startswith("ffr["):
            raise CommandError(f"unknown target {name!r}; choose from {', '.join(TARGET_NAMES)}")
    groups = set()
    for t in args.params:
        g = t.split("[")[0]
        g = {"k1_la": "k_la", "k2_la": "k_la", "k3_la": "k_la", "k1_sa": "k_sa",
             "k2_sa": "k_sa"}.get(g, g)
        if g not in GROUPS:
            raise CommandError(f"unknown parameter {t!r}; groups are {', '.join(GROUPS)}")
        groups.add(g)
    t0 = time.perf_counter()
    prog = Progress(NAME, quiet=args.quiet)
    prog.stage("setup", f"setup: case {args.scenario}, the fitted parameters and the start "
               "predictions …")
    cm, _, settings, info = build_models(args, baseline=False)
    try:
        ps = case_parameters(cm, sorted(groups), steps_per_period=info["steps_per_period"])
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    idx = select_parameters(ps, args.params)
    names = [ps.names[i] for i in idx]
    unknown = [k for k in popts if k not in names]
    if unknown:
        raise CommandError(f"the targets file sets parameters {unknown} that are not fitted "
                           f"({', '.join(names)})")
    theta0, lo, hi, priors = [], [], [], []
    for i in idx:
        nm = ps.names[i]
        opt = popts.get(nm, {})
        start = float(opt.get("initial", ps.theta0[i]))
        dlo, dhi = default_bounds(nm, start)
        theta0.append(start)
        lo.append(float(opt.get("lower", dlo)))
        hi.append(float(opt.get("upper", dhi)))
        priors.append(opt.get("prior"))
    if args.method == "nuts":
        _check_nuts(args, names, theta0, lo, hi, priors)
    elif any(pr is not None for pr in priors):
        prog.line("note: the priors of the targets file are used by --method nuts only")
    prob = SensitivityProblem(ps, settings, initial=periodic_start(args, cm, settings, info,
                                                                   prog))
    residual, targets, predictions = make_fit_problem(prob, idx, meas)
    import jax

    predict = jax.jit(predictions)
    pred0 = predict(jnp.asarray(theta0))
    for name, (v, _) in meas.items():
        if name not in pred0:
            raise CommandError(f"the model has no output {name!r} (lesions: {len(ps.names)})")
        if np.shape(pred0[name]) != v.shape:
            raise CommandError(f"target {name!r} has shape {v.shape}, the model's "
                               f"{np.shape(pred0[name])} (--samples sets the waveform length)")
    t_build = time.perf_counter() - t0
    if args.method == "nuts":
        from ._posterior import run_nuts

        return run_nuts(args, prog, info, names, theta0, lo, hi, priors, residual, targets,
                        predict, meas, t_build)
    t1 = time.perf_counter()
    prog.stage("fit", f"fit: Levenberg–Marquardt over {len(idx)} parameters, at most "
               f"{args.max_steps} steps (each a forward-mode Jacobian of the runs) …")
    def step_line(k: int, cost: float) -> None:
        prog.line(f"evaluation {k} (at most {args.max_steps} steps): cost ½‖r‖² = {cost:.6g}",
                  checkpoint=False)  # called from inside the jitted solve

    res = fit(residual, np.asarray(theta0), bounds=(np.asarray(lo), np.asarray(hi)),
              max_steps=int(args.max_steps), scale_covariance=not args.known_sigma,
              progress=None if args.quiet else step_line)
    prog.end_stage()
    t_fit = time.perf_counter() - t1
    pred = {k: np.asarray(v) for k, v in predict(jnp.asarray(res.theta)).items()}
    split = targets.split(res.residuals)
    ci = res.intervals(0.95, space="unconstrained")
    summary = dict(info)
    summary.update({
        "parameters": names, "estimate": res.theta, "standard_error": res.standard_errors,
        "interval95": ci, "initial": theta0, "lower": lo, "upper": hi,
        "at_bound": res.at_bound, "correlation": res.correlation, "cost": res.cost,
        "residual_variance": res.residual_variance, "dof": res.dof, "rank": res.rank,
        "condition_number": res.condition_number, "converged": res.converged,
        "message": res.message, "steps": res.num_steps,
        "targets": {k: {"value": meas[k][0], "sigma": meas[k][1], "model": pred[k],
                        "residual": split[k]} for k in meas},
        "build_time_s": t_build, "fit_time_s": t_fit,
    })  # fmt: skip
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        if out is not None:
            rows = ["parameter,estimate,standard_error,low95,high95,initial,lower,upper,at_bound"]
            for k, nm in enumerate(names):
                rows.append(",".join([nm] + [f"{x:.10g}" for x in (
                    res.theta[k], res.standard_errors[k], ci[k, 0], ci[k, 1], theta0[k],
                    lo[k], hi[k])] + [str(bool(res.at_bound[k])).lower()]))
            (out / "fit.csv").write_text("\n".join(rows) + "\n")
            cov = ["parameter," + ",".join(names)]
            cov += [nm + "," + ",".join(f"{x:.10g}" for x in res.covariance[k])
                    for k, nm in enumerate(names)]
            (out / "covariance.csv").write_text("\n".join(cov) + "\n")
            write_json(out / "fit.json", summary)
            _figure(out / "fit.png", meas, pred)
    if args.json:
        print_json(summary)
    else:
        print(res.summary(names))
    return 0 if res.converged else 1


def _check_nuts(args, names, theta0, lo, hi, priors) -> None:
    """The cheap checks of `--method nuts`, before any simulation (CommandError)."""
    from ..treatment.posterior import Prior, resolve_priors

    for k, nm in enumerate(names):
        pr = priors[k] or Prior()
        try:
            _, plo, phi = resolve_priors([pr], [lo[k]], [hi[k]], 1)
        except ValueError as exc:
            raise CommandError(f"parameter {nm}: {str(exc).replace('parameter 0: ', '')}") from None
        if pr.kind == "uniform" and not (np.isfinite(plo[0]) and np.isfinite(phi[0])):
            raise CommandError(f"parameter {nm}: a uniform prior on ({plo[0]:g}, {phi[0]:g}) is "
                               "improper; give finite 'lower' and 'upper' or a 'prior' for it in "
                               "the targets file's 'parameters' block")
        if not plo[0] < theta0[k] < phi[0]:
            raise CommandError(f"parameter {nm}: the start {theta0[k]:g} is not inside the "
                               f"prior's range ({plo[0]:g}, {phi[0]:g}); set its 'initial'")


def _figure(path, meas, pred) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scal = [k for k, (v, _) in meas.items() if v.ndim == 0]
    wave = [k for k, (v, _) in meas.items() if v.ndim > 0]
    ncol = 1 + bool(wave)
    fig, ax = plt.subplots(1, ncol, figsize=(5.5 * ncol, 4), squeeze=False)
    a = ax[0, 0]
    if scal:
        x = np.arange(len(scal))
        a.errorbar(x, [float(meas[k][0]) for k in scal], yerr=[2 * float(meas[k][1]) for k in scal],
                   fmt="o", color="k", label="target ± 2σ")
        a.plot(x, [float(pred[k]) for k in scal], "x", color="C3", ms=9, label="fit")
        a.set_xticks(x, scal)
        a.legend()
    a.set_title("scalar targets")
    if wave:
        b = ax[0, 1]
        for k in wave:
            b.plot(meas[k][0], "k.", ms=3, label=f"{k} target")
            b.plot(pred[k], color="C3", label=f"{k} fit")
        b.set_xlabel("sample")
        b.set_ylabel("mmHg")
        b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
