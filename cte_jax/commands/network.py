"""`cte-jax network`: read, validate and summarise a network."""

from __future__ import annotations

import argparse

from ..io import read_network, write_reference_inputs
from ._common import print_json, write_json
from ._output import add_out_argument, atomic_output_dir, check_out_args

NAME = "network"
HELP = "read, validate and summarise a network (default: the built-in one)"
EXAMPLE = "cte-jax network --network ../shared/data/colebank2021/inputs/normotensive --json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument(
        "--network",
        metavar="DIR|FILE.yaml",
        help="reference case directory or openBF YAML file (default: built-in network)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_out_argument(p, help="write summary.json and the network in the reference text format")


def load(path: str | None):
    """The network at `path`, or the built-in default network."""
    if path is None:
        from ..default_case import default_network

        return default_network()
    return read_network(path)


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    net = load(args.network)
    summary = {"source": args.network or "built-in", **net.summary()}
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        if out is not None:
            write_json(out / "summary.json", summary)
            write_reference_inputs(net, out / "network")
    if args.json:
        print_json(summary)
    else:
        width = max(len(k) for k in summary)
        for k, v in summary.items():
            print(f"{k:<{width}}  {v:.6g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    return 0
