"""Helpers shared by the sub-commands: the one-line error, JSON output.

Output directories (the `--out` rule) are in `cte_jax.commands._output`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np


class CommandError(Exception):
    """An error to report as one line on stderr with a non-zero exit status."""


def to_jsonable(obj: Any) -> Any:
    """Convert numpy / JAX scalars and arrays inside `obj` to plain Python."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "__array__") and not isinstance(obj, str | bytes):
        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    return obj


def write_json(path: Path, data: Any) -> None:
    """Write `data` as indented JSON."""
    path.write_text(json.dumps(to_jsonable(data), indent=2) + "\n")


def print_json(data: Any) -> None:
    """Print `data` as JSON on stdout."""
    sys.stdout.write(json.dumps(to_jsonable(data), indent=2) + "\n")


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1 (checked while parsing, before any work)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """argparse type: an integer ≥ 0 (checked while parsing, before any work)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or a positive integer, got {value}")
    return value


ANDERSON_DEFAULT = 2
"""Anderson mixing depth of the convergence loop for the consistent convention."""


def add_anderson_argument(p: argparse.ArgumentParser) -> None:
    """Register `--anderson M` (see `anderson_depth`)."""
    p.add_argument("--anderson", type=nonnegative_int, default=None, metavar="M",
                   help="Anderson mixing depth of the periodic-state loop (0: off; default "
                   f"{ANDERSON_DEFAULT}, and 0 with --convention colebank2021, which keeps "
                   "the reference's plain period loop)")


def anderson_depth(args: argparse.Namespace, convention: str) -> int:
    """`--anderson`, or its default for the convention (0 for colebank2021: the
    reference's plain loop, whose periodic state the reference tests match)."""
    value = getattr(args, "anderson", None)
    if value is not None:
        return int(value)
    return 0 if convention == "colebank2021" else ANDERSON_DEFAULT


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (checked while parsing, before any work)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


REFERENCE_STEPS = 16384
"""The reference solver's steps per period (dt = T/16384), colebank2021's default."""


def dt_value(text: str) -> float | str:
    """argparse type of `--dt`: `auto` or a time step in seconds (> 0)."""
    if text.strip().lower() == "auto":
        return "auto"
    return positive_float(text)


def add_dt_argument(p: argparse.ArgumentParser) -> None:
    """Register `--dt SECONDS|auto` (the rule is in `resolve_steps`)."""
    p.add_argument("--dt", type=dt_value, default=None, metavar="SECONDS|auto",
                   help="time step in s, or 'auto': the largest T/n (n a multiple of 1024) "
                   "whose Courant number stays ≤ 0.9 of the stability limit over the run "
                   "(docs/solver.md); default auto for the consistent convention, T/16384 "
                   "(the reference) for colebank2021")


def resolve_steps(args: argparse.Namespace, period: float, convention: str, cheap_model,
                  command: str) -> int:
    """Steps per period from `--dt` (an explicit step is rounded to a multiple of 1024).

    Arguments:
        args: With `dt` (None, "auto" or seconds) and optionally `steps_override` (set
            by a rerun after a CFL violation).
        period: Inflow period T (s).
        convention: Convention name: its default is auto for "consistent", T/16384 for
            "colebank2021".
        cheap_model: `() -> Model` with the run's network, Eh/r0 and grid (a
            placeholder outlet is enough), called only for auto.
        command: For the messages.
    """
    from ..timestep import courant_steps, rest_courant

    override = getattr(args, "steps_override", None)
    if override is not None:
        return int(override)
    dt = args.dt
    if dt is None:
        dt = "auto" if convention == "consistent" else None
    if dt is None:
        return REFERENCE_STEPS
    if dt == "auto":
        try:
            model = cheap_model()
            steps = courant_steps(model)
        except ValueError as exc:
            raise CommandError(f"--dt auto: {exc}") from None
        args.dt_rule = "auto"
        if not getattr(args, "quiet", False):
            print(f"cte-jax {command}: dt auto = T/{steps} = {period / steps:.4e} s (Courant "
                  f"number {rest_courant(model, steps):.2f} at rest; 0.9 of the limit "
                  "expected over the run)", file=sys.stderr)
        return steps
    steps = int(round(period / dt))
    if steps % 1024:
        steps = max(1024, int(round(steps / 1024)) * 1024)
        print(f"cte-jax {command}: dt rounded to T/{steps} = {period / steps:.4e} s "
              "(a multiple of 1024 steps per period)", file=sys.stderr)
    return steps


def scenario_cfl_model(name: str, base, lesions, inflow, convention: str):
    """`() -> Model` of a scenario with a placeholder outlet (for `resolve_steps`)."""

    def build():
        from ..case_model import case_model
        from ..scenarios import build_case
        from ..timestep import placeholder_outlet

        case = build_case(base, name, tuple(lesions))
        return case_model(case, inflow=inflow, convention=convention,
                          outlet=placeholder_outlet(len(case.network.topology.terminals))).model

    return build


def deprecated(convert, old: str, new: str):
    """argparse type for an old spelling kept for one release: converts like `convert`
    and prints one deprecation line on stderr."""

    def parse(text: str):
        print(f"cte-jax: note: {old} is deprecated and will be removed; use {new}",
              file=sys.stderr)
        return convert(text)

    parse.__name__ = getattr(convert, "__name__", "value")
    return parse
