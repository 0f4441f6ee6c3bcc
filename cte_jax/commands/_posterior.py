"""`cte-jax infer --method nuts`: the sampling stage, its outputs and its status rule.

Host-side glue between [`infer`][cte_jax.commands.infer] and
[`sample_posterior`][cte_jax.treatment.posterior.sample_posterior]: progress lines per
block of iterations with an ETA, the files of the run directory (`draws.npz`,
`draws.csv`, `posterior.json`, `trace.png`, `pair.png`) and the exit code of the
status rule ([`PosteriorResult.status`][cte_jax.treatment.posterior.PosteriorResult.status]).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ._common import print_json, write_json
from ._output import atomic_output_dir
from ._progress import _clock

STATUS_RULE = ("ok: every R-hat <= 1.01, no divergence, every bulk and tail ESS >= 100; "
               "warn (exit 0): R-hat <= 1.05 and at most 1 % of the draws divergent; "
               "failed (exit 1): anything worse or a non-finite draw (draws then written as "
               "draws_failed.*, no estimates)")
"""The status rule, as written into `posterior.json`."""


def _progress_lines(prog, chains: int, warmup: int, draws: int):
    """progress(phase, done, total, info) → one line per block with an ETA (the first
    block, which compiles, is left out of the rate)."""
    state: dict[str, Any] = {"iters": 0, "secs": 0.0, "blocks": 0}

    def callback(phase: str, done: int, total: int, info: dict) -> None:
        n_before = state.get(phase, 0)
        state[phase] = done
        state["blocks"] += 1
        if state["blocks"] > 1:
            state["iters"] += done - n_before
            state["secs"] += info["seconds"]
        left = (warmup - done + draws) if phase == "warmup" else (total - done)
        rate = state["iters"] / state["secs"] if state["secs"] > 0 else 0.0
        eta = _clock(left / rate) if rate > 0 else "?"
        extra = f", {int(info['divergences'])} divergences" if phase == "sampling" else ""
        prog.line(f"{phase} {done}/{total} iterations ({chains} chains): step size "
                  f"{info['step_size']:.3g}, acceptance {info['accept']:.2f}{extra}; ETA {eta}")

    return callback


def run_nuts(args, prog, info, names, theta0, lo, hi, priors, residual, targets, predict, meas,
             t_build, data=None) -> int:
    """Sample, write the run directory, print the summary; the exit code of the status rule.

    `residual(θ, data)` are the whitened residuals, `predict(θ)` the model's predictions
    of the targets `meas` ({name: (value, sigma)}).
    """
    import jax.numpy as jnp

    from ..treatment.posterior import sample_posterior, write_draws

    prog.stage("nuts", f"nuts: {args.chains} chains x ({args.warmup} warmup + {args.draws} "
               f"draws) over {len(names)} parameters (each leapfrog step a forward-mode "
               "Jacobian of the runs; the first block compiles) …")
    t1 = time.perf_counter()
    res = sample_posterior(
        residual, np.asarray(theta0), bounds=(np.asarray(lo), np.asarray(hi)), priors=priors, args=data,
        chains=int(args.chains), warmup=int(args.warmup), draws=int(args.draws),
        seed=int(args.seed), names=names, max_tree_depth=int(args.max_tree_depth),
        progress=_progress_lines(prog, int(args.chains), int(args.warmup), int(args.draws)))
    prog.end_stage()
    t_nuts = time.perf_counter() - t1
    status, reason = res.status()
    q = res.quantiles((0.05, 0.5, 0.95))
    summary: dict[str, Any] = dict(info)
    summary.update({
        "method": "nuts", "status": status, "status_reason": reason, "status_rule": STATUS_RULE,
        "parameters": list(names), "initial": theta0, "lower": lo, "upper": hi,
        "priors": [p.to_dict() for p in res.priors],
        "rhat": res.rhat, "ess_bulk": res.ess_bulk, "ess_tail": res.ess_tail,
        "divergences": res.divergences, "acceptance": res.acceptance,
        "step_size": res.step_size, "leapfrog_steps_per_draw": float(np.mean(res.num_steps)),
        "settings": res.settings, "build_time_s": t_build, "warmup_time_s": res.warmup_time_s,
        "sampling_time_s": res.sampling_time_s, "nuts_time_s": t_nuts,
    })  # fmt: skip
    if status != "failed":
        pred = {k: np.asarray(v) for k, v in predict(jnp.asarray(q[1])).items()}
        summary.update({
            "mean": res.mean, "sd": res.sd, "q05": q[0], "q50": q[1], "q95": q[2],
            "correlation": np.corrcoef(res.flat, rowvar=False) if len(names) > 1 else [[1.0]],
            "targets": {k: {"value": meas[k][0], "sigma": meas[k][1],
                            "model_at_median": pred[k]} for k in meas},
        })  # fmt: skip
    stem = "draws" if status != "failed" else "draws_failed"
    with atomic_output_dir(args.out, command="infer", overwrite=args.overwrite) as out:
        if out is not None:
            write_draws(out, names, res.theta, res.log_density, res.diverging, stem=stem)
            write_json(out / "posterior.json", summary)
            trace_figure(out / "trace.png", names, res.theta, res.diverging)
            if status != "failed":
                pair_figure(out / "pair.png", names, res.theta, res.diverging)
    if args.json:
        print_json(summary)
    else:
        print(res.summary())
        if status == "ok":
            print("status: ok (R-hat <= 1.01, no divergences, ESS >= 100)")
        elif status == "warn":
            print(f"status: warn ({reason}); usable with care, more --warmup/--draws advised")
        else:
            print(f"status: failed ({reason}); the draws are not a posterior sample"
                  + (" (written as draws_failed.*)" if args.out else ""))
    return 1 if status == "failed" else 0


def trace_figure(path, names, theta, diverging) -> None:
    """Per parameter: each chain's trace (divergent draws marked) and its histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c, _, p = theta.shape
    fig, ax = plt.subplots(p, 2, figsize=(10, 2.2 * p + 0.6), squeeze=False,
                           gridspec_kw={"width_ratios": [3, 1]})
    for i, nm in enumerate(names):
        for k in range(c):
            ax[i, 0].plot(theta[k, :, i], lw=0.6, color=f"C{k % 10}")
            ax[i, 1].hist(theta[k, :, i], bins=30, histtype="step", color=f"C{k % 10}",
                          orientation="horizontal")
            d = np.flatnonzero(diverging[k])
            if d.size:
                ax[i, 0].plot(d, theta[k, d, i], "x", color="k", ms=4)
        ax[i, 0].set_ylabel(nm)
    ax[-1, 0].set_xlabel("draw (after warmup)")
    ax[0, 0].set_title("traces per chain (x: divergent)")
    ax[0, 1].set_title("per chain")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def pair_figure(path, names, theta, diverging) -> None:
    """Pooled draws: histograms on the diagonal, pairwise scatter below (divergent red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = theta.shape[-1]
    x = theta.reshape(-1, p)
    dv = diverging.reshape(-1)
    fig, ax = plt.subplots(p, p, figsize=(2.6 * p + 0.8, 2.6 * p + 0.8), squeeze=False)
    for i in range(p):
        for j in range(p):
            a = ax[i, j]
            if j > i:
                a.axis("off")
            elif i == j:
                a.hist(x[:, i], bins=40, color="C0")
            else:
                a.plot(x[~dv, j], x[~dv, i], ".", ms=1.5, alpha=0.4, color="C0")
                if dv.any():
                    a.plot(x[dv, j], x[dv, i], ".", ms=3, color="C3")
            if i == p - 1:
                a.set_xlabel(names[j])
            if j == 0 and i > 0:
                a.set_ylabel(names[i])
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
