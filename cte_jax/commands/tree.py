"""`cte-jax tree`: input impedance Z(ω) of one structured tree."""

from __future__ import annotations

import argparse

import numpy as np

from ..conventions import CONVENTIONS, get_convention
from ..units import PERIOD
from ._common import CommandError, print_json, write_json
from ._output import add_out_argument, atomic_output_dir, check_out_args

NAME = "tree"
HELP = "input impedance Z(ω) at the root of one structured tree"
EXAMPLE = "cte-jax tree --r-root 0.13 --z-trm 1e5 --harmonics 8 --convention colebank2021 --json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument("--r-root", type=float, default=0.1, help="root radius r_root (cm); default %(default)s")
    p.add_argument(
        "--k-sa",
        type=float,
        nargs=3,
        metavar=("K1", "K2", "K3"),
        default=(2.5e7, -15.0, 8e5),
        help="small-artery stiffness k1 (g/cm/s²), k2 (1/cm), k3 (g/cm/s²) of eq. 8; default %(default)s",
    )
    p.add_argument("--z-trm", type=float, default=1e5, help="terminal impedance Z_trm (g/cm⁴/s); default %(default)s")
    p.add_argument("--alpha", type=float, default=0.88, help="radius scaling α (0 < α < 1); default %(default)s")
    p.add_argument("--beta", type=float, default=0.68, help="radius scaling β (0 < β ≤ α); default %(default)s")
    p.add_argument("--r-min", type=float, default=0.00075, help="minimum radius r_min (cm); default %(default)s")
    p.add_argument("--harmonics", type=int, default=16, help="number of harmonics N (0…N−1); default %(default)s")
    p.add_argument("--period", type=float, default=PERIOD, help="cardiac period T (s); default %(default)s")
    p.add_argument(
        "--convention", choices=sorted(CONVENTIONS), default="consistent", help="model convention; default %(default)s"
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    add_out_argument(p, help="write impedance.json and impedance.csv there")


def _check(args: argparse.Namespace) -> None:
    if not args.r_root > 0:
        raise CommandError(f"--r-root must be positive, got {args.r_root}")
    if not args.r_min > 0:
        raise CommandError(f"--r-min must be positive, got {args.r_min}")
    if not 0 < args.beta <= args.alpha < 1:
        raise CommandError(f"need 0 < beta ≤ alpha < 1, got alpha={args.alpha}, beta={args.beta}")
    if not args.z_trm >= 0:
        raise CommandError(f"--z-trm must be non-negative, got {args.z_trm}")
    if args.harmonics < 1:
        raise CommandError(f"--harmonics must be at least 1, got {args.harmonics}")
    if not args.period > 0:
        raise CommandError(f"--period must be positive, got {args.period}")


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    from ..tree import StructuredTree, harmonic_frequencies, root_impedance, tree_table_stats

    _check(args)
    conv = get_convention(args.convention)
    tree = StructuredTree(
        r_root=args.r_root,
        k1=args.k_sa[0],
        k2=args.k_sa[1],
        k3=args.k_sa[2],
        z_trm=args.z_trm,
        alpha=args.alpha,
        beta=args.beta,
        r_min=args.r_min,
    )
    z = np.asarray(root_impedance(tree, args.harmonics, args.period, convention=conv))
    n_seg, a_max, b_max = tree_table_stats(args.r_root, args.alpha, args.beta, args.r_min)
    omega = 2 * np.pi * np.arange(args.harmonics) / args.period
    result = {
        "convention": conv.name,
        "r_root_cm": args.r_root,
        "period_s": args.period,
        "n_segments": int(n_seg),
        "alpha_max": int(a_max),
        "beta_max": int(b_max),
        "harmonic": list(range(args.harmonics)),
        "omega_rad_s": omega,
        "omega_evaluated_rad_s": np.asarray(harmonic_frequencies(args.harmonics, args.period, conv)),
        "re": z.real,
        "im": z.imag,
    }
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        if out is not None:
            write_json(out / "impedance.json", result)
            np.savetxt(
                out / "impedance.csv",
                np.c_[np.arange(args.harmonics), omega, z.real, z.imag],
                delimiter=",",
                header="harmonic,omega_rad_s,re_g_cm4_s,im_g_cm4_s",
                comments="",
            )
    if args.json:
        print_json(result)
    else:
        print(
            f"structured tree: r_root {args.r_root} cm, {n_seg} segments, "
            f"alpha_max {a_max}, beta_max {b_max} ({conv.name} convention)"
        )
        print(f"{'j':>4} {'omega (rad/s)':>14} {'Re Z (g/cm4/s)':>16} {'Im Z (g/cm4/s)':>16}")
        for j in range(args.harmonics):
            print(f"{j:>4} {omega[j]:>14.6g} {z.real[j]:>16.8g} {z.imag[j]:>16.8g}")
    return 0
