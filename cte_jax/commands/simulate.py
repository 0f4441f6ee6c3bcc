"""`cte-jax simulate`: run the network to periodic steady state and write the results."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..conventions import CONVENTIONS
from ..units import PERIOD
from ._common import (
    CommandError,
    add_anderson_argument,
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
from ._rundir import (
    add_analysis_arguments,
    analyse,
    check_analysis_arguments,
    prepare_analysis,
    write_run_outputs,
)

NAME = "simulate"
HELP = "simulate a network to periodic steady state (Lax–Wendroff, structured-tree outlets)"
EXAMPLE = "cte-jax simulate --network ../shared/data/colebank2021/inputs/normotensive " \
    "--inflow ../shared/data/colebank2021/inputs/QIN.dat --convention colebank2021 --out run/"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument(
        "--network", metavar="DIR|FILE.yaml",
        help="reference case directory or openBF YAML (default: the built-in network)",
    )
    p.add_argument(
        "--inflow", metavar="FILE",
        help="inflow: two columns t [s], q [ml/s], or one column over one period "
        "(default: the case's own / the built-in parametric inflow)",
    )
    p.add_argument("--convention", choices=sorted(CONVENTIONS), default=None,
                   help="model convention (default: colebank2021 for a reference "
                   "directory, consistent otherwise)")
    p.add_argument("--outlet", choices=("exact", "fast"), default="fast",
                   help="structured-tree outlet: fast (pole–residue IIR fit, default) or "
                   "exact (block-FFT one-period convolution)")
    add_dt_argument(p)
    p.add_argument("--max-periods", type=positive_int, default=20, help="cap of the convergence loop")
    p.add_argument(
        "--scenario", choices=("normotensive", "a", "b", "c", "d"), default=None,
        help="Colebank et al. (2021) scenario (Tables 1-3) applied to the base network: "
        "lesions, remodelling and outlet trees per case; outputs stay keyed by the base "
        "network's vessel ids",
    )  # fmt: skip
    p.add_argument(
        "--lesions", metavar="FILE",
        help="lesion CSV for --scenario: columns type (ring|web), vessel (base id), value "
        "(severity or K_perm cm^2)[, length cm] (default: the built-in network's 9 ring + "
        "11 web lesions, or lesions.csv next to a reference directory)",
    )  # fmt: skip
    add_out_argument(p, help="write summary.json, waveforms.npz, terminals.csv, "
                     "pressure_flow.png")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_anderson_argument(p)
    add_quiet_argument(p)
    add_analysis_arguments(p)


def _inflow(args, default):
    from ..inflow import read_inflow

    if args.inflow is None:
        return default
    period = None if default is None else default.period
    if period is None and _n_columns(args.inflow) == 1:
        # A one-column file carries no time: one period of the reference, both ends included.
        period = PERIOD
    return read_inflow(args.inflow, period=period)


def _n_columns(path) -> int:
    """Columns of the first data row of a text table (0 if unreadable; the reader reports)."""
    import re

    try:
        with open(path) as fh:
            for line in fh:
                line = line.split("#", 1)[0].strip()
                if line:
                    return len([t for t in re.split(r"[\s,;]+", line) if t])
    except OSError:
        return 0
    return 0


def _build(args):
    from ..default_case import default_case
    from ..model import Model, reference_model, tree_outlet
    from ..outlets import Windkessel

    steps = 16384
    if args.network is None:
        case = default_case()
        inflow = _inflow(args, case.inflow)
        conv = args.convention or "consistent"
        from ..wall import StiffnessLaw

        def cheap():
            from ..timestep import placeholder_outlet

            return Model.build(case.network, inflow=inflow, stiffness=StiffnessLaw(*case.k_large),
                               convention=conv, outlet=placeholder_outlet(
                                   len(case.network.topology.terminals)))

        steps = resolve_steps(args, inflow.period, conv, cheap, NAME)
        out = tree_outlet(
            case.network, inflow=inflow, steps_per_period=steps, k_sa=tuple(case.k_small),
            z_trm=case.z_terminal, alpha=case.alpha, beta=case.beta, r_min=case.r_min,
            convention=conv, kind=args.outlet,
        )
        model = Model.build(case.network, outlet=out, inflow=inflow,
                            stiffness=StiffnessLaw(*case.k_large), convention=conv)
        return model, steps
    path = Path(args.network)
    if path.is_dir():
        if args.inflow is None:
            raise CommandError("--inflow is required with a reference case directory "
                               "(e.g. inputs/QIN.dat)")
        inflow = _inflow(args, None)
        conv = args.convention or "colebank2021"

        def cheap():
            from ..io.reference_text import read_reference_inputs
            from ..timestep import placeholder_outlet

            inputs = read_reference_inputs(path)
            return reference_model(inputs, inflow, convention=conv, outlet=placeholder_outlet(
                len(inputs.network.topology.terminals)))

        steps = resolve_steps(args, inflow.period, conv, cheap, NAME)
        return reference_model(path, inflow, steps_per_period=steps, convention=conv,
                               outlet_kind=args.outlet), steps
    if path.suffix.lower() in (".yaml", ".yml"):
        import jax.numpy as jnp

        from ..io.openbf import read_openbf

        case = read_openbf(path)
        inflow = _inflow(args, case.inflow)
        wk = [case.windkessel[t] for t in case.network.terminals]
        out = Windkessel(r1=jnp.asarray([w[0] for w in wk]), r2=jnp.asarray([w[1] for w in wk]),
                         compliance=jnp.asarray([w[2] for w in wk]))
        conv = args.convention or "consistent"
        model = Model.build(case.network, outlet=out, inflow=inflow, ehr=case.ehr,
                            rho=case.rho, mu=case.mu, gamma_profile=case.gamma_profile,
                            convention=conv)
        # a Windkessel outlet does not depend on the step: the model itself sizes it
        steps = resolve_steps(args, inflow.period, conv, lambda: model, NAME)
        return model, steps
    raise CommandError(f"{path}: give a reference case directory or an openBF .yaml file")


def _build_scenario(args):
    """(CaseModel, steps) of `--scenario` on the base network (built-in or reference)."""
    from ..case_model import default_lesions, scenario
    from ..default_case import default_case
    from ..io import read_reference_network
    from ..scenarios import read_lesions

    lesions = read_lesions(args.lesions) if args.lesions else None
    if args.network is None:
        case = default_case()
        inflow = _inflow(args, case.inflow)
        base = case.network
        lesions = default_lesions() if lesions is None else lesions
        conv = args.convention or "consistent"
    else:
        path = Path(args.network)
        if not path.is_dir():
            raise CommandError(f"{path}: --scenario needs the built-in network or a reference "
                               "(normotensive) case directory")
        for name in ("Sten.txt", "Screen.txt"):
            f = path / name
            if f.exists() and f.read_text().strip():
                raise CommandError(f"{path} already carries lesions ({name}); give the base "
                                   "(normotensive) network with --scenario")
        if args.inflow is None:
            raise CommandError("--inflow is required with a reference case directory "
                               "(e.g. inputs/QIN.dat)")
        inflow = _inflow(args, None)
        base = read_reference_network(path)
        if lesions is None and args.scenario != "normotensive":
            near = [d / "lesions.csv" for d in (path, path.parent, path.parent.parent)]
            found = [f for f in near if f.exists()]
            if not found:
                raise CommandError(f"no lesions.csv next to {path}; give --lesions FILE")
            lesions = read_lesions(found[0])
        conv = args.convention or "colebank2021"
    lesions = () if lesions is None else lesions
    steps = resolve_steps(args, inflow.period, conv,
                          scenario_cfl_model(args.scenario, base, lesions, inflow, conv), NAME)
    cm = scenario(args.scenario, base, lesions, inflow=inflow,
                  steps_per_period=steps, convention=conv, outlet_kind=args.outlet)
    return cm, steps




def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    import jax

    from ..solver import SolverSettings, Status, compile_stepwise
    from ..timestep import refined_steps
    from ..units import MMHG

    check_analysis_arguments(args)
    if args.lesions and args.scenario is None:
        raise CommandError("--lesions needs --scenario")
    prog = Progress(NAME, quiet=args.quiet)
    prog.stage("setup", "setup: reading the network, building the model and its outlet "
               "trees …")
    t_compile = t_run = 0.0
    reruns: list[dict] = []
    while True:  # more than once only when an automatic step crosses the CFL limit
        cm = None
        if args.scenario is not None:
            cm, steps = _build_scenario(args)
            model = cm.model
        else:
            model, steps = _build(args)
        actx = prepare_analysis(args, model if cm is None else cm.base_model())
        jax.block_until_ready(model)
        prog.stage("compile", f"compile: the solver for {model.n_vessels} vessels, "
                   f"{steps} steps per period …")
        tol = SolverSettings().tol_mmhg2
        progress = prog.convergence(args.max_periods, tol)
        # The loop runs on the host, one compiled period at a time: the progress lines
        # need no callback inside a program, so every program goes into the persistent
        # compilation cache (a program with a host callback is never stored).
        settings = SolverSettings(steps_per_period=steps, max_periods=args.max_periods,
                                  anderson=anderson_depth(args, model.convention.name))
        t0 = time.perf_counter()
        run_periods = compile_stepwise(model, settings=settings)
        t_compile += time.perf_counter() - t0
        prog.stage("run", f"run: periods until the change per period is below {tol:.0e} "
                   f"mmHg² (cap --max-periods {args.max_periods}) …")
        t0 = time.perf_counter()
        try:
            sol = jax.block_until_ready(run_periods(None if args.quiet else progress))
        finally:
            progress.close()
        t_run += time.perf_counter() - t0
        if not (getattr(args, "dt_rule", None) == "auto" and len(reruns) < 3
                and int(sol.status) == Status.CFL_VIOLATED):
            break
        finer = refined_steps(steps, float(sol.stats.max_cfl), cfl_max=settings.cfl_max)
        reruns.append({"steps_per_period": steps, "max_cfl": float(sol.stats.max_cfl)})
        prog.line(f"the Courant number reached {float(sol.stats.max_cfl):.3f} > {settings.cfl_max} "
                  f"at dt = T/{steps}: rerunning at T/{finer} (--dt auto)")
        args.steps_override = finer
        prog.stage("setup", "setup: the model at the finer step …")
    prog.end_stage()
    t_setup = prog.marks.get("setup", 0.0)
    lesion_rows = []
    if cm is not None:  # report on the base network's vessels
        lesion_rows = cm.lesion_table(sol)
        model, sol = cm.base_model(), cm.base_solution(sol)
    topo = model.network.topology
    root = topo.root
    d = topo.daughters[root]
    p = np.asarray(sol.p_mmhg())
    q = np.asarray(sol.q)
    a = np.asarray(sol.area)
    qm = q.mean(axis=0)
    summary = {
        "mpa_mean_mmHg": float(p[:, 1, root].mean()),
        "mpa_systolic_mmHg": float(p[:, 1, root].max()),
        "mpa_diastolic_mmHg": float(p[:, 1, root].min()),
        "flow_fraction_lpa": float(qm[1, d[0]] / qm[1, root]) if d else None,
        "flow_fraction_rpa": float(qm[1, d[1]] / qm[1, root]) if len(d) > 1 else None,
        "cardiac_output_ml_s": float(np.mean(np.asarray(model.inflow.samples))),
        "periods": int(sol.periods),
        "converged": bool(sol.converged),
        "status": Status(int(sol.status)).name.lower(),
        "ok": int(sol.status) == 0,
        "setup_time_s": t_setup,
        "compile_time_s": t_compile,
        "run_time_s": t_run,
        "steps_per_period": steps,
        "dt_rule": getattr(args, "dt_rule", None) or "fixed",
        "max_cfl": float(sol.stats.max_cfl),
        "cfl_reruns": reruns,
        "convention": model.convention.name,
        "outlet": args.outlet,
        "n_vessels": topo.n_vessels,
    }
    if cm is not None:
        summary["scenario"] = args.scenario
        summary["n_vessels_simulated"] = cm.model.n_vessels
        summary["lesions"] = lesion_rows
    analysis = analyse(actx, sol)
    failure = None
    if int(sol.status) == 0:
        summary.update(analysis.metrics)
    else:
        failure = _mark_failed(summary, sol, analysis.metrics)
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        if out is not None:
            write_run_outputs(out, actx, sol, analysis, summary)
            write_json(out / "summary.json", summary)
            np.savez(out / "waveforms.npz", t_s=np.asarray(sol.t), p_mmHg=p, q_mls=q, A_cm2=a)
            rows = ["vessel_id,mean_flow_ml_s,mean_p_mmHg,min_p_mmHg,max_p_mmHg"]
            for t in topo.terminals:
                rows.append(f"{topo.labels[t]},{qm[2, t]:.8g},{p[:, 2, t].mean():.8g},"
                            f"{p[:, 2, t].min():.8g},{p[:, 2, t].max():.8g}")
            (out / "terminals.csv").write_text("\n".join(rows) + "\n")
            if failure is None:  # a failed run's arrays are its frozen state: not drawn
                _figure(out / "pressure_flow.png", np.asarray(sol.t), p, q, [root, *d[:2]])
    if args.json:
        print_json(summary)
    if failure is not None:
        where = f"; outputs marked failed in {args.out}" if args.out else ""
        raise CommandError(f"{failure}{where}")
    if not args.json:
        print(f"MPA {summary['mpa_systolic_mmHg']:.2f}/{summary['mpa_diastolic_mmHg']:.2f} "
              f"({summary['mpa_mean_mmHg']:.2f}) mmHg, {summary['periods']} periods, "
              f"status {summary['status']}; setup {t_setup:.1f} s, compile {t_compile:.1f} s, "
              f"run {t_run:.1f} s")
    del MMHG
    return 0


RESULT_KEYS = ("mpa_mean_mmHg", "mpa_systolic_mmHg", "mpa_diastolic_mmHg", "flow_fraction_lpa",
               "flow_fraction_rpa")
"""Scalar results of `summary.json` that a failed run reports as null."""


def _mark_failed(summary: dict, sol, metrics: dict) -> str:
    """Mark `summary` as a failed run's (in place) and return the one-line error.

    A failed run's arrays are the solver's state frozen at the failing step, not a
    periodic solution: its scalar results (`RESULT_KEYS`, the lesion FFRs) become null
    and the analysis metrics (reflection, WSS, perfusion, KL) are left out, so nothing
    reads them as a result; `ok` is false and `failure` says where it failed (status,
    time step, period). `waveforms.npz` still holds the frozen state (for diagnosis).
    """
    from ..solver import Status

    name = Status(int(sol.status)).name.lower()
    steps = int(summary["steps_per_period"])
    step = int(np.asarray(sol.stats.failed_step))
    summary.update(dict.fromkeys(RESULT_KEYS))
    for row in summary.get("lesions") or []:  # keep which lesion where, not its FFR
        row["ffr"] = None
    summary["failure"] = {"status": name, "failed_step": step,
                          "failed_period": step // steps + 1 if step >= 0 else None}  # fmt: skip
    notes = list(metrics.get("analysis_notes", []))
    notes.append("the run failed: results, analysis metrics and figures not reported")
    summary["analysis_notes"] = notes
    at = f" at step {step} (period {step // steps + 1})" if step >= 0 else ""
    hint = "; try a smaller --dt" if name in ("cfl_violated", "non_finite", "negative_area") else ""
    return f"the run FAILED (status {name}){at}{hint}"


def _figure(path, t, p, q, vessels):
    # A bare Figure with the Agg canvas: no pyplot (its import is ~0.5 s of the command)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 6))
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 1, sharex=True)
    for v, name in zip(vessels, ("MPA", "LPA", "RPA"), strict=False):
        ax[0].plot(t - t[0], p[:, 1, v], label=name)
        ax[1].plot(t - t[0], q[:, 1, v], label=name)
    ax[0].set_ylabel("pressure (mmHg)")
    ax[1].set_ylabel("flow (ml/s)")
    ax[1].set_xlabel("time in period (s)")
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
