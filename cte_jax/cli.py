"""The `cte-jax` command line.

Run `cte-jax --help` for the list of commands; each command's `--help` shows an
example. Errors exit with status 1 (2 for usage errors) and one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from .commands._common import CommandError

COMMANDS = (
    "simulate", "sweep", "bpa", "sensitivity", "select", "infer", "network", "tree", "export",
    "report",
)
"""Sub-command modules under `cte_jax.commands`, in the order `--help` lists them."""


def _load(name: str):
    return importlib.import_module(f"cte_jax.commands.{name}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command registered."""
    mods = [_load(n) for n in COMMANDS]
    epilog = "commands:\n" + "\n".join(
        f"  {m.NAME:<10} {m.HELP}\n{'':13}e.g. {m.EXAMPLE}" for m in mods
    )
    parser = argparse.ArgumentParser(
        prog="cte-jax",
        description="Differentiable pulmonary hemodynamics (Colebank et al. 2021) in JAX.",
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for m in mods:
        p = sub.add_parser(
            m.NAME,
            help=m.HELP,
            description=f"{m.HELP}\n\nexample:\n  {m.EXAMPLE}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        m.add_arguments(p)
        p.set_defaults(_run=m.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `cte-jax`; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (CommandError, ValueError, OSError) as exc:
        print(f"cte-jax {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
