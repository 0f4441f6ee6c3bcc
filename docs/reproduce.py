"""Generate docs/reproduction.md: every number Colebank et al. (2021) report, side by side.

For the published network (../shared/data/colebank2021) this script runs the
normotensive case and CTEPH cases a–d in the reference convention (`colebank2021`)
and in the physically consistent default, plus the end points of the Fig. 2 lesion
sweeps, and writes one Markdown page with, for each quantity, the paper's printed
value, this library in the reference convention, the authors' solver (from
../shared/reference/ where available) and this library in the consistent convention.
Nothing on the page is typed by hand: every library number comes from the run made
by this script, every paper number from `PAPER` below (with its location in the
paper), every reference-solver number from the reference files.

Usage:
    python docs/reproduce.py [--size full|small] [--out docs/reproduction.md]
        [--json results.json]

`full`: Δt = T/16384 and the periodic convergence loop (the reference's settings;
~20 min on a 2-core CPU). `small` (what the test suite runs): Δt = T/8192, two
fixed periods, normotensive and case a in the reference convention only — the page
is then marked as a reduced-size run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared"

PAPER = {
    # Results, "Large vessel hemodynamics" and Fig. 4 text
    ("mpa_mean", "a"): (22.5, "Results: case (a) mean MPA pressure"),
    ("mpa_sys", "d"): (45.0, "Results: case (d) systolic ≈ 45 mmHg"),
    ("mpa_dia", "d"): (5.0, "Results: case (d) diastolic ≈ 5 mmHg"),
    ("lpa_split", "normotensive"): (0.43, "Results: 43/57 LPA/RPA split"),
    ("lpa_split", "d"): (0.22, "Results: case (d) 22/78 split"),
    # Fig. 5 text: FFR statistics
    ("ring_ffr_mean", "a"): (0.33, "Results (Fig. 5): case (a) ring FFR mean"),
    ("ring_ffr_min", "a"): (0.16, "range [0.16, 0.95]"),
    ("ring_ffr_max", "a"): (0.95, "range [0.16, 0.95]"),
    ("web_ffr_mean", "a"): (0.95, "case (a) web FFR mean (range printed [0.88, 0.94])"),
    ("web_ffr_min", "a"): (0.88, "range [0.88, 0.94]"),
    ("web_ffr_max", "a"): (0.94, "range [0.88, 0.94]"),
    ("ring_ffr_mean", "d"): (0.37, "case (d) ring FFR mean"),
    ("ring_ffr_min", "d"): (0.19, "range [0.19, 0.95]"),
    ("ring_ffr_max", "d"): (0.95, "range [0.19, 0.95]"),
    ("web_ffr_mean", "d"): (0.94, "case (d) web FFR mean"),
    ("web_ffr_min", "d"): (0.81, "range [0.81, 0.99]"),
    ("web_ffr_max", "d"): (0.99, "range [0.81, 0.99]"),
    # Table 4
    **{("r_" + v, c): (x, "Table 4") for c, row in {
        "normotensive": (0.47, 0.76, 0.89), "a": (0.74, 0.88, 0.86), "b": (0.68, 0.88, 0.83),
        "c": (0.74, 0.90, 0.86), "d": (0.49, 0.83, 0.67)}.items()
       for v, x in zip(("mpa", "lpa", "rpa"), row, strict=True)},
    # BPA section: pre-BPA case d KL
    ("kl", "d"): (3.05, "BPA therapy: pre-BPA (case d) KL divergence"),
    # Fig. 2 text
    ("sweep_ring_mpa_0", "a"): (12.0, "Fig. 2: ring severity 0 % → mPAP 12 mmHg"),
    ("sweep_ring_mpa_90", "a"): (18.0, "Fig. 2: ring severity 90 % → ≈ 18 mmHg"),
    ("sweep_ring_ffr_min", "a"): (0.16, "Fig. 2: minimum ring FFR at 90 %"),
    ("sweep_ring_ffr_mean", "a"): (0.25, "Fig. 2: mean ring FFR at 90 %"),
    ("sweep_web_dmpa", "a"): (0.5, "Fig. 2: webs raise mPAP by ≈ 0.5 mmHg"),
    ("sweep_web_ffr_min", "a"): (0.66, "Fig. 2: minimum web FFR at K_perm = 0.003"),
    ("sweep_web_ffr_mean", "a"): (0.86, "Fig. 2: mean web FFR at K_perm = 0.003"),
}
"""(quantity, scenario) → (printed value, where the paper prints it)."""

SCENARIOS = ("normotensive", "a", "b", "c", "d")


def _inputs(shared: Path):
    from cte_jax import read_inflow
    from cte_jax.io import (
        attach_centerlines,
        read_centerlines,
        read_lung_points,
        read_reference_network,
    )
    from cte_jax.scenarios import read_lesions

    c = shared / "data" / "colebank2021"
    base = read_reference_network(c / "inputs" / "normotensive")
    lesions = read_lesions(c / "lesions.csv")
    inflow = read_inflow(c / "inputs" / "QIN.dat", 0.85)
    geo = attach_centerlines(base, read_centerlines(c / "centerlines.csv"))
    lungs = read_lung_points(c / "lung_points.csv")
    return base, lesions, inflow, geo, lungs


def _metrics(cm, sol, conv) -> dict:
    from cte_jax.analysis.wia import reflection_index
    from cte_jax.units import MMHG

    p = np.asarray(sol.p_mmhg())
    q, a = np.asarray(sol.q), np.asarray(sol.area)
    mid = np.s_[:, 1, :3]
    r = np.asarray(reflection_index(p[mid] * MMHG, q[mid], a[mid],
                                    np.asarray(cm.model.network.area0)[:3],
                                    np.asarray(cm.model.ehr)[:3], convention=conv))  # fmt: skip
    out = {
        "mpa_mean": float(p[:, 1, 0].mean()), "mpa_sys": float(p[:, 1, 0].max()),
        "mpa_dia": float(p[:, 1, 0].min()),
        "lpa_split": float(q[:, 1, 1].mean() / q[:, 1, 0].mean()),
        "r_mpa": float(r[0]), "r_lpa": float(r[1]), "r_rpa": float(r[2]),
        "periods": int(sol.periods), "status": int(sol.status),
        "converged": bool(sol.converged),
    }  # fmt: skip
    if cm.case.lesions:
        ffr = np.asarray(cm.lesion_ffr(sol))
        kinds = np.array([les.kind for les in cm.case.lesions])
        for k in ("ring", "web"):
            f = ffr[kinds == k]
            if f.size:
                out |= {f"{k}_ffr_mean": float(f.mean()), f"{k}_ffr_min": float(f.min()),
                        f"{k}_ffr_max": float(f.max())}  # fmt: skip
    base_sol = cm.base_solution(sol)
    term = np.asarray(cm.case.base_network.terminals)
    out["terminal_q"] = np.asarray(base_sol.q)[:, 2, term].mean(axis=0).tolist()
    return out


def compute(size: str = "full", shared: Path = SHARED, log=print, scenarios=None) -> dict:
    """Run the scenarios (default: all at `full`, normotensive and a at `small`).

    Returns the results dictionary rendered by `render`.
    """
    import jax

    from cte_jax.analysis.perfusion import assign_tissue, perfusion_kl, terminal_end_points
    from cte_jax.case_model import lesion_sweep, scenario
    from cte_jax.solver import SolverSettings, simulate

    base, lesions, inflow, geo, lungs = _inputs(shared)
    small = size == "small"
    steps = 8192 if small else 16384
    settings = (SolverSettings(steps_per_period=steps, fixed_periods=2) if small
                else SolverSettings(steps_per_period=steps))  # fmt: skip
    conventions = ("colebank2021",) if small else ("colebank2021", "consistent")
    if scenarios is None:
        scenarios = ("normotensive", "a") if small else SCENARIOS
    run = jax.jit(lambda m: simulate(m, settings=settings))
    assignment = assign_tissue(lungs, terminal_end_points(geo))
    res: dict = {"size": size, "steps_per_period": steps, "settings": repr(settings),
                 "conventions": {}}  # fmt: skip
    for conv in conventions:
        rc: dict = {}
        for name in scenarios:
            t0 = time.perf_counter()
            cm = scenario(name, base, () if name == "normotensive" else lesions, inflow=inflow,
                          steps_per_period=steps, convention=conv)  # fmt: skip
            sol = jax.block_until_ready(run(cm.model))
            rc[name] = _metrics(cm, sol, conv)
            rc[name]["time_s"] = time.perf_counter() - t0
            log(f"{conv} {name}: mPAP {rc[name]['mpa_mean']:.3f} mmHg, "
                f"{rc[name]['periods']} periods, {rc[name]['time_s']:.0f} s")
        f0 = np.asarray(rc["normotensive"]["terminal_q"])
        for name in scenarios:
            f = np.asarray(rc[name]["terminal_q"])
            rc[name]["kl"] = float(perfusion_kl(f0 / f0.sum(), f / f.sum(), assignment))
        if not small and "a" in scenarios:  # Fig. 2 end points: all rings 0 → 0.9 (no webs), webs 1.5 → 0.003
            for kind, vals in (("ring", [0.0, 0.9]), ("web", [1.5, 0.003])):
                sub = tuple(x for x in lesions if x.kind == kind)
                cm = scenario("a", base, sub, inflow=inflow, steps_per_period=steps,
                              convention=conv)  # fmt: skip
                sw = jax.block_until_ready(lesion_sweep(cm.model, np.array(vals), kind=kind,
                                                        settings=settings))  # fmt: skip
                m, ffr = np.asarray(sw.mpa_mean_mmhg), np.asarray(sw.ffr)
                if kind == "ring":
                    rc["a"] |= {"sweep_ring_mpa_0": float(m[0]), "sweep_ring_mpa_90": float(m[1]),
                                "sweep_ring_ffr_min": float(ffr[1].min()),
                                "sweep_ring_ffr_mean": float(ffr[1].mean())}  # fmt: skip
                else:
                    rc["a"] |= {"sweep_web_dmpa": float(m[1] - m[0]),
                                "sweep_web_ffr_min": float(ffr[1].min()),
                                "sweep_web_ffr_mean": float(ffr[1].mean())}  # fmt: skip
                log(f"{conv} sweep {kind}: mPAP {m[0]:.2f} → {m[1]:.2f}")
        for name in scenarios:
            del rc[name]["terminal_q"]
        res["conventions"][conv] = rc
    res["reference_solver"] = reference_solver_values(shared)
    return res


def reference_solver_values(shared: Path = SHARED) -> dict:
    """The same quantities from the authors' solver outputs in ../shared/reference/."""
    import csv

    from cte_jax.analysis.wia import reflection_index
    from cte_jax.units import MMHG
    from cte_jax.wall import StiffnessLaw

    out: dict = {}
    law = StiffnessLaw(2.5e6, -15.0, 6.4e4)
    r0 = np.array([1.28, 1.27, 1.20])  # MPA, LPA, RPA (Dimensions.txt)
    for name, folder in (("normotensive", "normotensive"), ("a", "case_a")):
        d = shared / "reference" / folder
        if not d.exists():
            continue
        s = json.loads((d / "summary.json").read_text())
        w = np.genfromtxt(d / "waveforms_MPA_LPA_RPA.csv", delimiter=",", names=True)
        p, q, a = (np.stack([w[f"{v}_mid_{k}"] for v in ("MPA", "LPA", "RPA")], axis=1)
                   for k in ("p_mmHg", "q_mls", "A_cm2"))  # fmt: skip
        r = np.asarray(reflection_index(p * MMHG, q, a, np.pi * r0**2, np.asarray(law(r0)),
                                        convention="colebank2021"))  # fmt: skip
        row = {"mpa_mean": s["MPA_mid_p_mean_mmHg"], "mpa_sys": s["MPA_mid_p_sys_mmHg"],
               "mpa_dia": s["MPA_mid_p_dia_mmHg"], "lpa_split": s["LPA_fraction"],
               "r_mpa": float(r[0]), "r_lpa": float(r[1]), "r_rpa": float(r[2])}  # fmt: skip
        ffr_file = d / "lesions_FFR.csv"
        if ffr_file.exists():
            rows = list(csv.DictReader(open(ffr_file)))
            for k in ("ring", "web"):
                f = np.array([float(x["FFR_local"]) for x in rows if x["type"] == k])
                if not f.size:
                    continue
                row |= {f"{k}_ffr_mean": float(f.mean()), f"{k}_ffr_min": float(f.min()),
                        f"{k}_ffr_max": float(f.max())}  # fmt: skip
        out[name] = row
    return out


ROWS = (
    ("Mean MPA pressure (mmHg)", "mpa_mean", 2),
    ("Systolic MPA pressure (mmHg)", "mpa_sys", 2),
    ("Diastolic MPA pressure (mmHg)", "mpa_dia", 2),
    ("LPA flow fraction", "lpa_split", 3),
    ("R, MPA (Table 4)", "r_mpa", 3),
    ("R, LPA (Table 4)", "r_lpa", 3),
    ("R, RPA (Table 4)", "r_rpa", 3),
    ("Ring FFR mean", "ring_ffr_mean", 3),
    ("Ring FFR min", "ring_ffr_min", 3),
    ("Ring FFR max", "ring_ffr_max", 3),
    ("Web FFR mean", "web_ffr_mean", 3),
    ("Web FFR min", "web_ffr_min", 3),
    ("Web FFR max", "web_ffr_max", 3),
    ("KL(normotensive ‖ case), nats", "kl", 3),
    ("Periods to converge", "periods", 0),
)

SWEEP_ROWS = (
    ("Fig. 2: mPAP, all rings at severity 0 (mmHg)", "sweep_ring_mpa_0", 2),
    ("Fig. 2: mPAP, all rings at severity 0.9 (mmHg)", "sweep_ring_mpa_90", 2),
    ("Fig. 2: min ring FFR at 0.9", "sweep_ring_ffr_min", 3),
    ("Fig. 2: mean ring FFR at 0.9", "sweep_ring_ffr_mean", 3),
    ("Fig. 2: mPAP rise, webs K_perm 1.5 → 0.003 (mmHg)", "sweep_web_dmpa", 2),
    ("Fig. 2: min web FFR at 0.003", "sweep_web_ffr_min", 3),
    ("Fig. 2: mean web FFR at 0.003", "sweep_web_ffr_mean", 3),
)


def _fmt(x, digits: int) -> str:
    if x is None:
        return "–"
    return f"{x:.{digits}f}" if digits else f"{int(x)}"


def _run_note(run: dict) -> str:
    """'' for a converged successful run, else what went wrong."""
    from cte_jax.solver import Status

    if not run or "status" not in run:
        return ""
    if run["status"] != 0:
        return (f"failed with status {Status(run['status']).name.lower()} in period "
                f"{run['periods']} (no values reported)")  # fmt: skip
    if not run.get("converged", True):
        return f"not converged after {run['periods']} periods (values of the last period)"
    return ""


def _case_b_note(ref: dict) -> str:
    """The paper's case-(a) FFR statistics set against this library's case (b)."""
    b = ref.get("b", {})
    keys = ("ring_ffr_mean", "ring_ffr_min", "ring_ffr_max", "web_ffr_mean", "web_ffr_min",
            "web_ffr_max")  # fmt: skip
    if b.get("status", 1) != 0 or any(k not in b for k in keys):
        return ""
    worst = max(abs(PAPER[(k, "a")][0] - b[k]) for k in keys if k != "web_ffr_max")
    return (
        " The FFR statistics the paper prints for case (a) — ring mean 0.33, range "
        "[0.16, 0.95]; web mean 0.95, range [0.88, 0.94] — match this library's case (b) "
        f"in the reference convention (ring {b['ring_ffr_mean']:.3f} "
        f"[{b['ring_ffr_min']:.3f}, {b['ring_ffr_max']:.3f}], web {b['web_ffr_mean']:.3f} "
        f"[{b['web_ffr_min']:.3f}, {b['web_ffr_max']:.3f}]) to {worst:.3f}, except the "
        "printed web maximum, which lies below the printed web mean; case (a) itself "
        "gives much lower FFRs."
    )


def _cell(run: dict, value, digits: int) -> str:
    if run.get("status", 0) != 0:
        return "failed"
    return _fmt(value, digits)


def render(res: dict) -> str:
    """The Markdown page for a results dictionary from `compute`."""
    convs = res["conventions"]
    ref = convs.get("colebank2021", {})
    cons = convs.get("consistent", {})
    sol = res["reference_solver"]
    lines = [
        "# Reproducing Colebank et al. 2021",
        "",
        "<!-- generated by docs/reproduce.py; do not edit by hand -->",
        "",
        "Every number below is produced by `python docs/reproduce.py` "
        f"(size `{res['size']}`, Δt = T/{res['steps_per_period']}): the paper's printed "
        "value (with where it is printed), this library in the reference convention "
        "(`colebank2021`), the authors' own solver (`../shared/reference/`, normotensive "
        "and case a only) and this library in the physically consistent default "
        "(`consistent`). Reference network: 226 vessels, 114 structured-tree outlets, "
        "the 9 ring + 11 web lesions of `lesions.csv`; fast (pole–residue) outlets.",
        "",
    ]
    if res["size"] != "full":
        lines += ["!!! warning \"Reduced-size run\"",
                  "    This page was generated at reduced size (coarse Δt, two periods, "
                  "normotensive and case a only). Run `python docs/reproduce.py` for the "
                  "full page.", ""]  # fmt: skip
    for name in SCENARIOS:
        if name not in ref and name not in cons:
            continue
        title = "Normotensive" if name == "normotensive" else f"Case ({name})"
        lines += [f"## {title}", "",
                  "| quantity | paper | cte_jax, colebank2021 | authors' solver | cte_jax, consistent |",
                  "|---|---|---|---|---|"]  # fmt: skip
        rows = ROWS + (SWEEP_ROWS if name == "a" else ())
        for label, key, digits in rows:
            paper = PAPER.get((key, name))
            runs = [ref.get(name, {}), sol.get(name, {}), cons.get(name, {})]
            vals = [r.get(key) for r in runs]
            if paper is None and all(v is None for v in vals):
                continue
            p = f"{paper[0]:g} ({paper[1]})" if paper else "–"
            cells = [_cell(r, v, digits) for r, v in zip(runs, vals, strict=True)]
            lines.append(f"| {label} | {p} | " + " | ".join(cells) + " |")
        notes = [f"{label}: {_run_note(r)}" for label, r in
                 (("colebank2021", ref.get(name, {})), ("consistent", cons.get(name, {})))
                 if _run_note(r)]  # fmt: skip
        if notes:
            lines += ["", "Run status — " + "; ".join(notes) + "."]
        lines.append("")
    lines += [
        "## Known discrepancies",
        "",
        "- **Case (a).** The paper prints 22.5 mmHg; the authors' driver, run unmodified, "
        f"gives {_fmt(sol.get('a', {}).get('mpa_mean'), 2)} mmHg for its scenario 2 "
        "(`reference/README.md`). This library "
        "reproduces the driver's number in the reference convention; the paper's case-a "
        "figures (Table 4 row, FFR statistics) come from a run that is not reproducible "
        "from the published inputs." + _case_b_note(ref),
        "- **Table 4, RPA.** The normotensive RPA value 0.89 is not reproduced by the "
        "authors' WIA definition "
        f"({_fmt(sol.get('normotensive', {}).get('r_rpa'), 3)} on the reference waveforms) "
        "nor by any other "
        "definition tried (DESIGN.md §7); MPA and LPA agree to two decimals.",
        "- **KL.** The paper's KL values (3.05 → 2.95 for case d) are not reproduced by "
        "any definition tried on the reference outputs; ours is D(normotensive ‖ case) "
        "= Σ A log(A/B) of the perfusion PDFs (bandwidth 0.009, reflection at 0, "
        "4001-point grid on [0, 0.5]; the printed eq. 28 has the ratio inverted).",
        "- **Consistent convention.** Physical loss coefficients (no 103.5×/10.35× unit "
        "factors, |u|u), the physical harmonic time scale and leaf impedance of the "
        "structured trees, the exact grid length, no print offset, and eq. 27 with the "
        "wall-law wave speed for R: lesions cost far less pressure, so its disease cases "
        "are milder ([Conventions](conventions.md)).",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=("full", "small"), default="full")
    ap.add_argument("--out", default=str(Path(__file__).with_name("reproduction.md")))
    ap.add_argument("--json", default=None)
    ap.add_argument("--shared", default=str(SHARED))
    args = ap.parse_args(argv)
    shared = Path(args.shared)
    if not (shared / "data" / "colebank2021").exists():
        sys.exit(f"third-party data not found under {shared}/data/colebank2021")
    res = compute(args.size, shared, log=lambda m: print(m, file=sys.stderr))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    Path(args.out).write_text(render(res))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
