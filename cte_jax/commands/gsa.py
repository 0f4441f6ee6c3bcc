"""`cte-jax gsa`: Sobol' global sensitivity of mPAP, R_MPA, KL and FFR over parameter ranges.

The chosen parameters ([`cte_jax.sensitivity`][cte_jax.sensitivity] groups or names)
vary over boxes (default [`default_range`][cte_jax.gsa.default_range]; `--bounds`),
sampled by Saltelli's scheme on a scrambled Sobol' sequence (N(p + 2) runs,
[`cte_jax.gsa`][cte_jax.gsa]). Every run is the fixed `--periods` of the model at its
θ from the nominal periodic state (as `cte-jax sensitivity`), evaluated in batched,
resumable chunks ([`run_search`][cte_jax.treatment.search.run_search]; `--chunk`,
`--scheduler`). First-order and total indices with bootstrap intervals
(SALib). Writes into `--out`:

- `samples.csv`: the design (parameter values, cgs);
- `gsa_results.csv`, `chunks/`, `search.json`: the per-run outputs and status
  (the resumable search state);
- `sobol.csv`: output, parameter, S1, S1_conf, ST, ST_conf;
- `gsa.json`: settings, design, failures, the indices;
- `sobol.png`: S1 and ST with intervals per output.

A failed run (solver status ≠ 0 or a non-finite output) is listed in `gsa.json`; the
indices are then not computed (exit status 1) unless `--drop-failed` (each base
sample with a failed run is dropped: the indices are conditional on the model
running, and the summary says so). Rerunning the same command continues an
interrupted search (`--overwrite` starts over); a rerun that changes only the
analysis (`--outputs` of the same runs, `kl` kept in or out; `--drop-failed`,
`--resamples`, `--conf`) reuses every chunk.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ._common import (
    CommandError,
    add_anderson_argument,
    anderson_depth,
    positive_float,
    positive_int,
    print_json,
    to_jsonable,
)
from ._output import add_out_argument, check_out, claim_resumable_dir, read_marker, write_marker
from ._progress import Progress, add_quiet_argument
from .sensitivity import add_model_arguments

NAME = "gsa"
HELP = "Sobol' global sensitivity (S1, ST) of mPAP, R_MPA, KL and FFR over parameter ranges"
EXAMPLE = "cte-jax gsa --scenario d --params z_trm,k3_sa --outputs mpap,r_mpa --n 64 --out gsa/"
RESUMABLE = True
"""An interrupted search continues from its chunk files when rerun."""

OUTPUT_KINDS = ("mpap", "r_mpa", "kl", "ffr")
ENTRIES = ("chunks", "search.json", "gsa_results.csv", "samples.csv", "sobol.csv", "gsa.json",
           "sobol.png", ".jax-cache")
"""Everything `cte-jax gsa` may write into its `--out` directory (besides the marker)."""
SMALL_N = 16
"""Below this N the command warns: the estimates and their bootstrap are unreliable."""
_ALIASES = {"k1_la": "k_la", "k2_la": "k_la", "k3_la": "k_la", "k1_sa": "k_sa",
            "k2_sa": "k_sa"}  # fmt: skip


def _tokens(text: str) -> tuple[str, ...]:
    vals = tuple(x.strip() for x in text.split(",") if x.strip())
    if not vals:
        raise argparse.ArgumentTypeError("expected a comma-separated list")
    return vals


def _outputs(text: str) -> tuple[str, ...]:
    vals = _tokens(text)
    bad = [v for v in vals if v not in OUTPUT_KINDS and not _is_ffr_name(v)]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown output(s) {', '.join(bad)}; choose from "
                                         f"{','.join(OUTPUT_KINDS)} or ffr[i]")
    return vals


def _is_ffr_name(v: str) -> bool:
    return v.startswith("ffr[") and v.endswith("]") and v[4:-1].isdigit()


def parse_bounds(text: str | None) -> dict[str, tuple[float, float, str | None]]:
    """`NAME=LO:HI[:log|:uniform],…` → {name or group: (lo, hi, distribution or None)}.

    Raises:
        CommandError: for a malformed entry or inverted / non-finite bounds.
    """
    out: dict[str, tuple[float, float, str | None]] = {}
    if not text:
        return out
    # split on commas outside brackets (names hold no commas, but be strict)
    for item in (x.strip() for x in text.split(",") if x.strip()):
        key, sep, rng = item.partition("=")
        parts = rng.split(":")
        if not sep or not key.strip() or len(parts) not in (2, 3):
            raise CommandError(f"--bounds {item!r}: write NAME=LO:HI or NAME=LO:HI:log")
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            raise CommandError(f"--bounds {item!r}: LO and HI must be numbers") from None
        dist = None
        if len(parts) == 3:
            dist = {"log": "loguniform", "loguniform": "loguniform",
                    "uniform": "uniform", "lin": "uniform"}.get(parts[2].strip())  # fmt: skip
            if dist is None:
                raise CommandError(f"--bounds {item!r}: distribution must be log or uniform")
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            raise CommandError(f"--bounds {item!r}: need finite LO < HI")
        if dist == "loguniform" and lo <= 0:
            raise CommandError(f"--bounds {item!r}: a log range needs LO > 0")
        out[key.strip()] = (lo, hi, dist)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    add_model_arguments(p)
    p.add_argument("--params", type=_tokens, default=("z_trm", "k3_sa"),
                   help="parameters to vary: groups (severity,k_perm,k_la,k_sa,k3_sa,z_trm,"
                   "radius) and/or names such as z_trm[downstream], severity[3] (default "
                   "z_trm,k3_sa)")
    p.add_argument("--outputs", type=_outputs, default=("mpap", "r_mpa", "kl", "ffr"),
                   help="outputs to analyse: mpap,r_mpa,kl,ffr (every lesion) or ffr[i] "
                   "(default all)")
    p.add_argument("--n", type=positive_int, default=64,
                   help="base samples N, a power of 2: N(p + 2) runs (default 64)")
    p.add_argument("--bounds", metavar="NAME=LO:HI[:log],…", default=None,
                   help="ranges of parameters or whole groups (cgs; :log log-uniform, "
                   ":uniform uniform, no suffix: the parameter's default distribution), "
                   "e.g. 'severity=0.3:0.9,z_trm[downstream]=5e3:5e4:log'; the rest: "
                   "severity uniform on (0, 0.99), others θ⁰/F … θ⁰·F (--range)")
    p.add_argument("--range", dest="factor", type=positive_float, default=1.5, metavar="F",
                   help="factor F > 1 of the default ranges θ⁰/F … θ⁰·F (default 1.5; "
                   "log-uniform but for k2, uniform)")
    p.add_argument("--max-periods", type=positive_int, default=10, metavar="M",
                   help="without --periods: each run converges to its own periodic state "
                   "(warm-started, see --start) in at most M periods (default 10)")
    add_anderson_argument(p)
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the scrambled Sobol' sequence (bootstrap: seed + 1; default 0)")
    p.add_argument("--resamples", type=positive_int, default=100,
                   help="bootstrap resamples of the confidence intervals (default 100)")
    p.add_argument("--conf", type=positive_float, default=0.95,
                   help="confidence level of the intervals (default 0.95)")
    p.add_argument("--drop-failed", action="store_true",
                   help="drop the base samples with a failed run instead of refusing the "
                   "analysis (biased: the indices are conditional on the model running)")
    p.add_argument("--chunk", type=positive_int, default=None,
                   help="runs per batched chunk (default: one per device on the CPU, 8 per "
                   "device on an accelerator, as bpa)")
    p.add_argument("--cpu-devices", type=int, default=0, metavar="N",
                   help="split the CPU into N JAX devices (default 0: one per core, as bpa)")
    p.add_argument("--scheduler", metavar="local:N|ADDRESS", default=None,
                   help="run each chunk as a task on a Dask cluster (as bpa: local:N or a "
                   "scheduler address; needs pip install 'cte_jax[cluster]')")
    p.add_argument("--pin-workers", action="store_true",
                   help="with --scheduler local:N: run each worker on its own cores (measured "
                   "1.7x faster per member on 2 cores; pinned workers compile for their cores "
                   "and agree with the in-process search to round-off, ~1e-13, not bit for bit)")
    p.add_argument("--compile-cache", metavar="DIR", default=None,
                   help="with --scheduler: the workers' shared compilation cache (default "
                   "OUT/.jax-cache)")
    p.add_argument("--no-figure", action="store_true", help="skip sobol.png")
    add_out_argument(p, required=True,
                     help="output directory; rerunning the same search there resumes it")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_quiet_argument(p)


def _groups_of(tokens) -> list[str]:
    from ..sensitivity import GROUPS

    groups = set()
    for t in tokens:
        g = t.split("[")[0]
        g = _ALIASES.get(g, g)
        if g not in GROUPS:
            raise CommandError(f"unknown parameter {t!r}; groups are {', '.join(GROUPS)}")
        groups.add(g)
    if "k_sa" in groups and "k3_sa" in groups:
        raise CommandError("--params: give either k_sa (global tree k1, k2, k3) or k3_sa "
                           "(tree k3 per region), not both")
    return sorted(groups)


def _check_early(args) -> dict:
    """Cheap checks before any model is built; returns the parsed --bounds."""
    from ..gsa import _is_power_of_two

    if not _is_power_of_two(int(args.n)):
        raise CommandError(f"--n {args.n}: N must be a power of 2 (≥ 2), e.g. 32, 64, 128")
    if args.seed < 0:
        raise CommandError(f"--seed must be ≥ 0, got {args.seed}")
    if not args.factor > 1:
        raise CommandError(f"--range must be > 1, got {args.factor:g}")
    if not 0 < args.conf < 1:
        raise CommandError(f"--conf must lie in (0, 1), got {args.conf:g}")
    if args.resamples < 2:
        raise CommandError(f"--resamples must be ≥ 2, got {args.resamples}")
    if args.cpu_devices < 0:
        raise CommandError(f"--cpu-devices must be ≥ 0, got {args.cpu_devices}")
    if args.scheduler is None and args.compile_cache is not None:
        raise CommandError("--compile-cache is for the workers of --scheduler")
    if args.scheduler is not None:
        from ..treatment import cluster

        try:
            cluster.parse_scheduler(args.scheduler)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
    _groups_of(args.params)
    bounds = parse_bounds(args.bounds)
    # check the out rule now (a foreign directory is refused before any work); whether a
    # previous gsa run there is the same search is known once the design is
    check_out(args.out, overwrite=args.overwrite, allow_run=lambda m: m.get("command") == NAME)
    return bounds


def build_design(ps, tokens, bounds, *, n, factor, seed):
    """(design, index into θ) of the varied parameters: `--bounds` by name, then by
    group, else [`default_range`][cte_jax.gsa.default_range].

    Raises:
        CommandError: for an unknown name, a `--bounds` key that names no varied
            parameter, or a design [`sobol_design`][cte_jax.gsa.sobol_design] refuses.
    """
    from ..gsa import GSAError, default_range, sobol_design
    from .infer import select_parameters

    idx = select_parameters(ps, tokens)
    names = [ps.names[i] for i in idx]
    used = set()
    lo, hi, dist = [], [], []
    for i in idx:
        nm, g = ps.names[i], ps.groups[i]
        key = nm if nm in bounds else (g if g in bounds else None)
        try:
            dlo, dhi, ddist = default_range(nm, float(ps.theta0[i]), factor)
        except GSAError as exc:
            if key is None:
                raise CommandError(str(exc)) from None
            ddist = "uniform"
        if key is not None:
            used.add(key)
            a, b, d = bounds[key]
            dlo, dhi, ddist = a, b, (d or ddist)
        lo.append(dlo)
        hi.append(dhi)
        dist.append(ddist)
    unused = [k for k in bounds if k not in used]
    if unused:
        raise CommandError(f"--bounds {', '.join(unused)}: not among the varied parameters "
                           f"({', '.join(names)})")
    try:
        design = sobol_design(names, lo, hi, n=n, distributions=dist, seed=seed)
    except GSAError as exc:
        raise CommandError(str(exc)) from None
    return design, idx


def _output_selection(tokens, available) -> list[str]:
    out = []
    for t in tokens:
        if t == "ffr":
            out += [o for o in available if o.startswith("ffr[")]
        elif t not in available:
            raise CommandError(f"--outputs {t}: not an output of this case "
                               f"({', '.join(available)})")
        else:
            out.append(t)
    return list(dict.fromkeys(out))


def _settings(args, info, design_names) -> dict:
    """What besides the design determines the runs (kept in search.json)."""

    def where(f):
        return None if f is None else str(Path(f).resolve())

    return {
        "scenario": args.scenario, "network": where(args.network), "inflow": where(args.inflow),
        "lesions": where(args.lesions), "convention": info["convention"],
        "steps_per_period": info["steps_per_period"],
        "samples_per_period": info["samples_per_period"],
        "fixed_periods": args.periods, "start": args.start,
        **({} if args.periods else {"max_periods": args.max_periods,
                                    "anderson": anderson_depth(args, info["convention"])}),
        "kl": "kl" in args.outputs, "parameters": list(design_names),
    }  # fmt: skip


def _check_resume(args, planned) -> object:
    """The `--out` rule for the resumable search (as bpa): the same search resumes,
    another gsa run needs `--overwrite`."""
    from ..treatment.search import resumable

    out = Path(args.out)
    diff = resumable(out, planned) if out.is_dir() else None
    try:
        return check_out(out, overwrite=args.overwrite,
                         allow_run=lambda m: m.get("command") == NAME and diff == [])
    except CommandError:
        marker = read_marker(out) if out.is_dir() else None
        if marker is None or args.overwrite or marker.get("command") != NAME:
            raise
        what = f"differs in {', '.join(diff)}" if diff else "its search.json is unreadable"
        raise CommandError(f"--out {args.out}: holds a different gsa search ({what}); pass "
                           "--overwrite to replace it or name another directory") from None


def _write(path: Path, text: str) -> None:
    from ..treatment.combos import atomic_write_bytes

    atomic_write_bytes(path, text.encode())


def _samples_csv(design) -> str:
    theta = np.asarray(design.to_values(design.unit_samples()))
    lines = ["sample," + ",".join(design.names)]
    lines += [f"{r}," + ",".join(f"{x:.12g}" for x in row) for r, row in enumerate(theta)]
    return "\n".join(lines) + "\n"


def _sobol_csv(res) -> str:
    lines = ["output,parameter,S1,S1_conf,ST,ST_conf"]
    for row in res.rows():
        lines.append(",".join([row["output"], row["parameter"]] +
                              [f"{row[k]:.6g}" for k in ("S1", "S1_conf", "ST", "ST_conf")]))
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    """Execute the command (in this process, or its chunks on a Dask cluster)."""
    bounds = _check_early(args)
    if args.scheduler is None:
        return _run(args, bounds, None)
    from ..treatment import cluster

    try:
        opened = cluster.open_client(args.scheduler)
        client = opened.__enter__()
    except ImportError as exc:
        raise CommandError(str(exc)) from None
    except OSError as exc:
        raise CommandError(f"--scheduler {args.scheduler}: {exc}") from None
    with contextlib.ExitStack() as stack:
        stack.push(opened.__exit__)
        # (local:N: each worker pinned to its own cores, cluster.local_setup)
        setup = cluster.local_setup(args.scheduler, cpu_devices=args.cpu_devices or 1,
                                    pin=args.pin_workers)
        return _run(args, bounds, cluster.DaskChunks(client, setup))


def _run(args: argparse.Namespace, bounds: dict, executor) -> int:
    import jax

    from ..gsa import (
        GSA_RESULTS_CSV,
        GSAError,
        design_record,
        gsa_metric_fn,
        model_output_columns,
        run_gsa,
        sobol_indices,
    )
    from ..sensitivity import OUTPUT_UNITS, SensitivityProblem, case_parameters, output_names
    from ..treatment.search import planned_manifest
    from .bpa import _use_cpu_devices, default_chunk
    from .sensitivity import build_models, kl_baseline_run, periodic_start

    t0 = time.perf_counter()
    _use_cpu_devices(args.cpu_devices)
    if args.chunk is None:
        args.chunk = (default_chunk(jax.devices()) if executor is None else
                      executor.n_devices * (1 if executor.platform == "cpu" else 8))
    n_devices = len(jax.devices()) if executor is None else executor.n_devices
    prog = Progress(NAME, quiet=args.quiet)
    prog.stage("setup", f"setup: case {args.scenario} and its parameters "
               f"({', '.join(args.params)}) …")
    cm, _, settings, info = build_models(args, baseline=False)
    info["fixed_periods"] = args.periods  # None: each run converges (--max-periods)
    if not args.periods:
        info["max_periods"] = args.max_periods
    try:
        ps = case_parameters(cm, _groups_of(args.params),
                             steps_per_period=info["steps_per_period"])
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    design, idx = build_design(ps, args.params, bounds, n=args.n, factor=args.factor,
                               seed=args.seed)
    outputs = _output_selection(args.outputs, output_names(cm.model, kl="kl" in args.outputs))
    search_settings = _settings(args, info, design.names)
    recorded = {**search_settings, "design": design_record(design)}
    planned = planned_manifest(design.unit_samples(), chunk_size=args.chunk,
                               n_devices=n_devices, settings=recorded)
    target = _check_resume(args, planned)
    if design.n < SMALL_N:
        print(f"cte-jax gsa: warning: N = {design.n} base samples are too few for stable "
              f"indices or intervals (use N ≥ {SMALL_N}; the error decays like N^-1/2)",
              file=sys.stderr)
    periods = (f"{args.periods} periods" if args.periods else
               f"at most {args.max_periods} periods (converged)")
    prog.line(f"setup: {design.size} parameters, N = {design.n}: {design.n_runs} runs of "
              f"{periods}")
    bl = None
    if "kl" in args.outputs:
        prog.line("setup: the normotensive run for the KL baseline …")
        bl = kl_baseline_run(args, settings, info)
    prob = SensitivityProblem(ps, settings, bl,
                              initial=periodic_start(args, cm, settings, info, prog))
    loop = None if args.periods else settings.replace(
        fixed_periods=None, max_periods=args.max_periods,
        anderson=anderson_depth(args, info["convention"]))
    fn = gsa_metric_fn(prob, design, idx, loop)
    t_setup = time.perf_counter() - t0
    out = claim_resumable_dir(target, NAME, ENTRIES)
    _write(out / "samples.csv", _samples_csv(design))
    if executor is None:
        prog.stage("runs", f"runs: compiling one chunk of {args.chunk}, then every chunk "
                   f"(results in {out}/chunks, resumable) …")
    else:
        _prepare_workers(args, executor, out, prob, design, idx, loop)
        prog.stage("runs", f"runs: chunks of {args.chunk} as tasks on {args.scheduler} "
                   f"(results in {out}/chunks, resumable) …")
    counter = prog.counter(design.n_runs, "runs")
    try:
        res = run_gsa(fn, design, chunk_size=args.chunk, out_dir=out, resume=target.resume,
                      settings=search_settings, on_chunk=counter, executor=executor)
    finally:
        counter.close()
    lost = res.stats.get("chunks_failed") or []
    for c in lost:
        print(f"cte-jax gsa: warning: chunk {c['chunk']} (runs {c['rows'][0]}–"
              f"{c['rows'][1] - 1}) failed on every try: {c['error']}", file=sys.stderr)
    prog.stage("analysis", "analysis: Sobol' indices with bootstrap intervals …")
    columns = model_output_columns(res.metrics, prob.output_names)
    failed = res.failed
    sse = np.asarray(res.metrics["last_sse_mmhg2"])
    summary = dict(info)
    summary.update({
        "parameters": [{"name": nm, "group": ps.groups[i], "unit": ps.units[i],
                        "nominal": float(ps.theta0[i]), "lower": lo, "upper": hi,
                        "distribution": d}
                       for nm, i, lo, hi, d in zip(design.names, idx, design.lower,
                                                   design.upper, design.distributions)],
        "outputs": outputs, "output_units": {o: OUTPUT_UNITS[o.split("[")[0]] for o in outputs},
        "design": design_record(design),
        "method": "Saltelli sampling of a scrambled Sobol' sequence (SALib), N(p + 2) runs; "
        "S1 (Saltelli 2010) and ST (Jansen) with bootstrap intervals; each run: "
        f"{periods} from "
        f"{'the nominal periodic state' if args.start == 'periodic' else 'rest'}",
        "n_not_converged": int(np.sum(res.ok & ~np.asarray(res.metrics["converged"]))),
        "n_runs": design.n_runs, "n_failed": int(failed.size),
        "failed": [{"sample": int(r), "status": _status_name(int(res.status[r]))}
                   for r in failed[:100]],
        "last_sse_mmhg2": {"median": float(np.nanmedian(sse)) if np.isfinite(sse).any()
                           else None,
                           "max": float(np.nanmax(sse)) if np.isfinite(sse).any() else None},
        "search": res.stats, "setup_s": t_setup,
    })  # fmt: skip
    code = 0
    try:
        sob = sobol_indices(design, {o: columns[o] for o in outputs}, res.ok,
                            num_resamples=args.resamples, conf_level=args.conf,
                            drop_failed=args.drop_failed)
    except GSAError as exc:
        sob = None
        summary["analysis"] = f"refused: {exc}"
        msg = str(exc).replace("drop_failed / --drop-failed", "--drop-failed")
        code = 1
    else:
        summary["analysis"] = ("ok" if sob.n_dropped == 0 else
                               f"{sob.n_dropped} of {design.n} base samples dropped for a "
                               "failed run: the indices are conditional on the model running "
                               "(biased)")  # fmt: skip
        summary["n_base_used"] = sob.n_base
        summary["conf_level"] = sob.conf_level
        summary["resamples"] = sob.num_resamples
        summary["constant_outputs"] = list(sob.constant)
        summary["indices"] = {  # null for a constant output (no variance to split)
            o: {p: {k: _finite(getattr(sob, k)[i, j]) for k in ("S1", "S1_conf", "ST",
                                                                  "ST_conf")}
                for j, p in enumerate(design.names)}
            for i, o in enumerate(outputs)}  # fmt: skip
        _write(out / "sobol.csv", _sobol_csv(sob))
        if not args.no_figure:
            _figure(out / "sobol.png", sob, summary["analysis"])
    summary["total_s"] = time.perf_counter() - t0
    for stale in ("sobol.csv", "sobol.png"):  # a refused analysis leaves no old indices
        if sob is None:
            with contextlib.suppress(FileNotFoundError):
                (out / stale).unlink()
    if sob is not None and args.no_figure:
        with contextlib.suppress(FileNotFoundError):
            (out / "sobol.png").unlink()
    _write(out / "gsa.json", json.dumps(to_jsonable(summary), indent=1) + "\n")
    write_marker(out, NAME, entries=ENTRIES, complete=not lost)
    assert res.path is not None and res.path.name == GSA_RESULTS_CSV
    if lost:
        rows = sum(c["rows"][1] - c["rows"][0] for c in lost)
        raise CommandError(f"{len(lost)} chunk(s) failed on every try: their {rows} run(s) "
                           "have status task_failed in gsa_results.csv; rerun the same command "
                           "to compute them")
    if code:
        raise CommandError(f"{msg}; the runs are in {out}/gsa_results.csv (gsa.json lists "
                           "the failures)")
    if args.json:
        print_json(summary)
    else:
        print(f"{design.n_runs} runs ({design.size} parameters, N = {design.n}), "
              f"{failed.size} failed; setup {t_setup:.1f} s, runs "
              f"{res.stats.get('run_s', 0.0):.1f} s; {summary['analysis']}")
        if summary["n_not_converged"] and not args.periods:
            print(f"  warning: {summary['n_not_converged']} run(s) not converged within "
                  f"--max-periods {args.max_periods} (their outputs are of the last period)")
        elif summary["n_not_converged"]:
            print(f"  note: {summary['n_not_converged']} run(s) still change over the last of "
                  f"the --periods {args.periods} periods by more than the solver tolerance "
                  "(omit --periods for each run's own periodic state)")
        for i, o in enumerate(outputs[:4]):
            j = int(np.nanargmax(sob.ST[i])) if np.isfinite(sob.ST[i]).any() else 0
            print(f"  {o:<10} largest ST: {design.names[j]} {sob.ST[i, j]:.3f} ± "
                  f"{sob.ST_conf[i, j]:.3f} (S1 {sob.S1[i, j]:.3f} ± {sob.S1_conf[i, j]:.3f})")
    return 0


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _status_name(code: int) -> str:
    """The solver status of a failed run; `ok` there means a non-finite output."""
    from ..treatment.search import TASK_FAILED
    from ._rundir import status_name

    if code == TASK_FAILED:
        return "task_failed"
    return "non_finite_output" if code == 0 else status_name(code)


def _prepare_workers(args, executor, out: Path, prob, design, idx, loop) -> None:
    """Give the workers the recipe of the chunk function (the driver's data: problem,
    design, parameter positions) and the compilation cache."""
    from ..gsa import gsa_metric_fn
    from ..treatment import cluster

    cache = Path(args.compile_cache).resolve() if args.compile_cache else out / ".jax-cache"
    cache.mkdir(parents=True, exist_ok=True)
    recipe = cluster.Recipe(gsa_metric_fn, (prob, design, tuple(int(i) for i in idx), loop))
    executor.prepare(recipe, dataclasses.replace(executor.setup, compile_cache=str(cache)))


def _figure(path: Path, res, note: str) -> None:
    """S1 and ST (bars) with their intervals (error bars) per output, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m, p = len(res.output_names), len(res.parameter_names)
    ncol = min(3, m)
    nrow = math.ceil(m / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(max(4.5, 0.45 * p + 2) * ncol, 3.2 * nrow),
                             squeeze=False)
    x = np.arange(p)
    w = 0.38
    for i, o in enumerate(res.output_names):
        ax = axes[i // ncol][i % ncol]
        if o in res.constant:
            ax.text(0.5, 0.5, "constant output: no indices", ha="center",
                    transform=ax.transAxes)
        ax.bar(x - w / 2, res.S1[i], w, yerr=res.S1_conf[i], capsize=2, color="0.35",
               label="S1 (first order)")
        ax.bar(x + w / 2, res.ST[i], w, yerr=res.ST_conf[i], capsize=2, color="tab:red",
               label="ST (total)")
        ax.axhline(0, color="0.5", lw=0.8)
        ax.set_ylim(min(-0.05, float(np.nanmin(res.S1[i] - res.S1_conf[i]))
                        if np.isfinite(res.S1[i]).any() else -0.05), 1.05)
        ax.set_title(o, fontsize=9)
        ax.set_xticks(x, res.parameter_names, rotation=60, ha="right", fontsize=7)
        if i == 0:
            ax.legend(fontsize=7)
    for k in range(m, nrow * ncol):
        axes[k // ncol][k % ncol].set_axis_off()
    fig.suptitle(f"Sobol' indices, {int(res.conf_level * 100)} % bootstrap intervals"
                 + ("" if note == "ok" else f" — {note}"), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
