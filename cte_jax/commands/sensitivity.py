"""`cte-jax sensitivity`: d(output)/d(parameter) of a scenario through one fixed-period run.

Outputs: mean MPA pressure (mmHg), the MPA reflection coefficient R (eq. 27), the
perfusion KL divergence against the normotensive scenario of the same network
(eq. 28) and the FFR of every lesion (eq. 14). Parameters: the groups of
[`cte_jax.sensitivity`][cte_jax.sensitivity] (`--params`, default every lesion's
severity / K_perm). The Jacobian is exact for the N-period discrete map (reverse
mode with the solver's checkpointing, `--mode rev`; forward mode with `--mode fwd`).

Writes `sensitivity.csv` (one row per output and parameter: value, derivative,
normalised sensitivity (θ/y)·∂y/∂θ), `jacobian.csv` and `normalised.csv` (outputs ×
parameters), `summary.json` and the figure `sensitivity.png`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ..conventions import CONVENTIONS
from ._common import (
    CommandError,
    add_dt_argument,
    anderson_depth,
    positive_int,
    print_json,
    resolve_steps,
    scenario_cfl_model,
    write_json,
)
from ._output import add_out_argument, atomic_output_dir, check_out_args
from ._progress import Progress, add_quiet_argument

NAME = "sensitivity"
HELP = "gradients of mPAP, R_MPA, KL and every FFR w.r.t. lesion, wall, tree and radius parameters"
EXAMPLE = "cte-jax sensitivity --scenario d --periods 6 --out sens/"


def _groups(text: str) -> tuple[str, ...]:
    from ..sensitivity import GROUPS

    vals = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [v for v in vals if v not in GROUPS]
    if not vals or bad:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated groups from {','.join(GROUPS)}, got {text!r}")
    return vals


def add_model_arguments(p: argparse.ArgumentParser, *, scenario_default: str = "d") -> None:
    """Options shared by `sensitivity`, `select` and `infer`: the scenario model and solver."""
    p.add_argument("--scenario", choices=("a", "b", "c", "d"), default=scenario_default,
                   help=f"CTEPH scenario (default {scenario_default})")
    p.add_argument("--network", metavar="DIR",
                   help="reference (normotensive) case directory (default: the built-in network)")
    p.add_argument("--inflow", metavar="FILE",
                   help="inflow (required with --network; default: the built-in inflow)")
    p.add_argument("--lesions", metavar="FILE",
                   help="lesion CSV (type,vessel,value[,length]); default: the built-in "
                   "network's 20 lesions or lesions.csv next to the reference directory")
    p.add_argument("--convention", choices=sorted(CONVENTIONS), default=None,
                   help="model convention (default: colebank2021 for a reference "
                   "directory, consistent otherwise)")
    add_dt_argument(p)
    p.add_argument("--start", choices=("periodic", "rest"), default="periodic",
                   help="what the differentiated periods start from: the periodic state "
                   "of the nominal model (default; one convergence-loop run first) or rest")
    p.add_argument("--periods", type=positive_int, default=None,
                   help="fixed number of simulated, differentiated periods (default "
                   f"{WARM_PERIODS} from the periodic state, {COLD_PERIODS} from rest)")
    p.add_argument("--samples", type=positive_int, default=256,
                   help="output samples per period (default 256)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    add_model_arguments(p)
    p.add_argument("--params", type=_groups, default=("severity", "k_perm"),
                   help="parameter groups, comma separated, from severity,k_perm,k_la,k_sa,"
                   "k3_sa,z_trm,radius (default severity,k_perm: every lesion)")
    p.add_argument("--mode", choices=("auto", "rev", "fwd"), default="auto",
                   help="reverse (one sweep per output) or forward mode (one tangent per "
                   "parameter); auto (default): forward when there are no more parameters "
                   "than outputs")
    p.add_argument("--no-kl", action="store_true",
                   help="skip the KL output (saves the normotensive baseline run)")
    p.add_argument("--check-truncation", action="store_true",
                   help="also measure how far the N-period derivative is from the periodic "
                   "state's: J_N v against J_(N+1) v along v = θ (two forward-mode runs; "
                   "summary.json 'truncation')")
    add_out_argument(p, help="write sensitivity.csv, jacobian.csv, normalised.csv, "
                     "summary.json, sensitivity.png")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_quiet_argument(p)


WARM_PERIODS = 2
"""Default `--periods` from the periodic state (measured: the derivative within 5e-4
of central differences of converged runs, tests/test_science_cli.py)."""
COLD_PERIODS = 6
"""Default `--periods` from rest."""


def periods_of(args) -> int:
    """`--periods`, or its default for `--start`."""
    if args.periods is not None:
        return int(args.periods)
    return WARM_PERIODS if getattr(args, "start", "rest") == "periodic" else COLD_PERIODS


def settings_from(args, inflow, convention: str, cheap_model):
    """(steps per period, SolverSettings) from --dt, --periods, --samples.

    `cheap_model() -> Model` sizes `--dt auto` (see `resolve_steps`).
    """
    from ..solver import SolverSettings

    periods = periods_of(args)
    if periods < 1:
        raise CommandError(f"--periods must be ≥ 1, got {periods}")
    steps = resolve_steps(args, inflow.period, convention, cheap_model, getattr(args, "command", None) or NAME)
    samples = int(args.samples)
    if samples < 1 or steps % samples:
        raise CommandError(f"--samples ({samples}) must divide the {steps} steps per period")
    block = next(b for b in (32, 16, 8, 4, 2, 1) if samples % b == 0)
    try:
        settings = SolverSettings(steps_per_period=steps, samples_per_period=samples,
                                  block_samples=block, fixed_periods=periods)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    return steps, settings


def build_models(args, *, baseline: bool):
    """(case model, KL baseline or None, settings, description) from the arguments."""
    from ..case_model import scenario
    from .sweep import _base

    base, lesions, inflow, conv = _base(args)
    steps, settings = settings_from(
        args, inflow, conv, scenario_cfl_model(args.scenario, base, lesions, inflow, conv))
    cm = scenario(args.scenario, base, lesions, inflow=inflow, steps_per_period=steps,
                  convention=conv, outlet_kind="fast")
    info = {"scenario": args.scenario, "convention": conv, "steps_per_period": steps,
            "samples_per_period": settings.samples_per_period,
            "fixed_periods": settings.fixed_periods, "n_lesions": len(lesions),
            "network": args.network or "built-in"}
    bl = kl_baseline_run(args, settings, info) if baseline else None
    return cm, bl, settings, info


def kl_baseline_run(args, settings, info):
    """The KL baseline: the normotensive scenario of the same network run to its own
    periodic state (the convergence loop, whatever `--periods` says); notes in `info`."""
    from ..case_model import scenario
    from ..sensitivity import kl_baseline
    from ..solver import Status, simulate
    from .sweep import _base

    base, _, inflow, conv = _base(args)
    steps = info["steps_per_period"]
    normo = scenario("normotensive", base, (), inflow=inflow, steps_per_period=steps,
                     convention=conv, outlet_kind="fast")
    # its own periodic state (the convergence loop), whatever --periods says
    loop = settings.replace(fixed_periods=None, anderson=anderson_depth(args, conv))
    sol = simulate(normo.model, settings=loop)
    if int(sol.status) != Status.OK:
        raise CommandError(f"the normotensive baseline run failed: "
                           f"{Status(int(sol.status)).name}")
    tissue = ends = None
    if base.distal is not None and args.network is None:
        from ..analysis.perfusion import terminal_end_points
        from ..default_case import default_lung_points

        tissue, ends = default_lung_points(), terminal_end_points(base)
        info["kl_tissue"] = "built-in lung points (20000), nearest terminal"
    else:
        info["kl_tissue"] = "none: every terminal one region of equal weight"
    bl = kl_baseline(normo.model, sol, tissue_points=tissue, terminal_points=ends)
    info["kl_baseline"] = "normotensive scenario of the same network"
    return bl


def periodic_start(args, cm, settings, info, prog):
    """The nominal model's periodic state (a convergence-loop run), the warm start of
    every differentiated run with `--start periodic`; None with `--start rest`."""
    import jax

    from ..solver import Status, simulate

    info["start"] = args.start
    if args.start != "periodic":
        return None
    prog.line("setup: the nominal model to its periodic state (the start of every "
              "differentiated run) …")
    loop = settings.replace(fixed_periods=None, anderson=anderson_depth(args, info["convention"]))
    pre = jax.jit(lambda m: simulate(m, settings=loop))(cm.model)
    if int(pre.status) != Status.OK:
        raise CommandError(f"the nominal case {args.scenario} failed (status "
                           f"{Status(int(pre.status)).name}); try a smaller --dt")
    info["start_periods"] = int(pre.periods)
    info["start_converged"] = bool(pre.converged)
    return pre.final_state


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    from ..sensitivity import SensitivityProblem, case_parameters
    t0 = time.perf_counter()
    prog = Progress(NAME, quiet=args.quiet)
    prog.stage("setup", f"setup: case {args.scenario} and its parameters "
               f"({', '.join(args.params)}) …")
    cm, bl, settings, info = build_models(args, baseline=not args.no_kl)
    ps = case_parameters(cm, args.params, steps_per_period=info["steps_per_period"])
    prob = SensitivityProblem(ps, settings, bl, initial=periodic_start(args, cm, settings,
                                                                       info, prog))
    t_build = time.perf_counter() - t0
    mode = prob.auto_mode() if args.mode == "auto" else args.mode
    prog.stage("jacobian", f"jacobian: {ps.size} parameters × {len(prob.output_names)} "
               f"outputs, {mode} mode over {settings.fixed_periods} periods (one "
               "compilation, then one run) …")
    res = prob.jacobian(mode=mode)
    trunc = None
    if args.check_truncation:
        prog.stage("truncation", f"truncation: J v over {settings.fixed_periods} and "
                   f"{settings.fixed_periods + 1} periods (two forward-mode runs) …")
        trunc = prob.truncation()
    prog.end_stage()
    labels = cm.case.base_network.topology.labels
    lesion_info = [{"index": i, "type": les.kind, "vessel": labels[les.vessel],
                    "value": les.value} for i, les in enumerate(cm.case.lesions)]
    how = "jax.jacrev, checkpointed reverse mode" if res.mode == "rev" else "jax.jacfwd"
    summary = dict(info)
    summary.update({
        "parameter_groups": list(args.params), "n_parameters": ps.size,
        "outputs": list(res.output_names), "values": dict(zip(res.output_names, res.values)),
        "mode": res.mode, "method": "exact derivative of the fixed-period discrete map "
        f"({settings.fixed_periods} periods from "
        f"{'the nominal periodic state' if args.start == 'periodic' else 'rest'}; "
        f"{how}; "
        f"Newton solves: {settings.newton_gradient} derivative)",
        "ring_length": "moves with severity by the convention's rule (L_s = 0.25·s·L), "
        "also for rings whose length the lesion file gives (d/d severity includes "
        "the change of L_s)",
        "status": res.status, "last_sse_mmhg2": res.last_sse_mmhg2,
        "truncation": trunc,
        "build_time_s": t_build, "jacobian_time_s": res.wall_time_s, "lesions": lesion_info,
    })  # fmt: skip
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        if out is not None:
            _write_tables(out, res, ps)
            write_json(out / "summary.json", summary)
            _figure(out / "sensitivity.png", res, ps)
    if args.json:
        print_json(summary)
    else:
        print(f"{ps.size} parameters × {len(res.output_names)} outputs, {res.mode} mode, "
              f"{settings.fixed_periods} periods, status {res.status}, "
              f"{res.wall_time_s:.1f} s; mPAP {res.values[0]:.3f} mmHg")
        if trunc is not None:
            print(f"  periodic-state truncation along θ ({trunc['periods']} vs "
                  f"{trunc['periods'] + 1} periods): largest relative "
                  f"{trunc['max_relative']:.2e}, mPAP {trunc['relative']['mpap']:.2e}")
        order = np.argsort(-np.abs(res.normalised[0]))[:5]
        for j in order:
            print(f"  d ln mPAP / d ln {ps.names[j]:<18} {res.normalised[0, j]: .4g}")
    return 0 if res.status == "ok" else 1


def _write_tables(out, res, ps) -> None:
    units = ps.units
    from ..sensitivity import OUTPUT_UNITS

    lines = ["output,output_unit,parameter,group,parameter_unit,theta,value,derivative,normalised"]
    for i, o in enumerate(res.output_names):
        for j, p in enumerate(res.parameter_names):
            lines.append(",".join([
                o, OUTPUT_UNITS[o.split("[")[0]], p, res.parameter_groups[j], units[j],
                f"{res.theta[j]:.10g}", f"{res.values[i]:.10g}", f"{res.jacobian[i, j]:.10g}",
                f"{res.normalised[i, j]:.10g}"]))  # fmt: skip
    (out / "sensitivity.csv").write_text("\n".join(lines) + "\n")
    for name, arr in (("jacobian.csv", res.jacobian), ("normalised.csv", res.normalised)):
        rows = ["output," + ",".join(res.parameter_names)]
        rows += [o + "," + ",".join(f"{x:.10g}" for x in arr[i])
                 for i, o in enumerate(res.output_names)]
        (out / name).write_text("\n".join(rows) + "\n")


def _figure(path, res, ps) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = len(res.parameter_names)
    fig, ax = plt.subplots(2, 1, figsize=(max(7, 0.35 * p + 3), 8),
                           gridspec_kw={"height_ratios": [1, 1.4]})
    ax[0].bar(np.arange(p), res.normalised[0], color="k")
    ax[0].axhline(0, color="0.5", lw=0.8)
    ax[0].set_ylabel("(θ/mPAP) ∂mPAP/∂θ")
    ax[0].set_xticks(np.arange(p), [])
    ax[0].set_title("normalised sensitivity of mean MPA pressure")
    s = res.normalised
    lim = float(np.nanmax(np.abs(s))) or 1.0
    im = ax[1].imshow(s, aspect="auto", cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax[1].set_yticks(np.arange(len(res.output_names)), res.output_names, fontsize=7)
    ax[1].set_xticks(np.arange(p), res.parameter_names, rotation=90, fontsize=7)
    fig.colorbar(im, ax=ax[1], label="(θ/y) ∂y/∂θ")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
