"""The `cte-jax` command line.

Run `cte-jax --help` for the list of commands; each command's `--help` shows an
example. Errors exit with status 1 (2 for usage errors) and one line on stderr;
Ctrl-C (SIGINT) and SIGTERM exit with status 130 and one line, leaving no partial
output (a resumable command keeps what it finished and says so).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import tempfile
import threading
import warnings
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path

from .commands import _interrupt, _output
from .commands._common import CommandError

COMMANDS = (
    "simulate", "sweep", "bpa", "sensitivity", "gsa", "select", "infer", "network", "tree",
    "export", "report",
)
"""Sub-command modules under `cte_jax.commands`, in the order `--help` lists them."""


NO_CACHE_ENV = "CTE_JAX_NO_COMPILE_CACHE"
"""Environment variable that turns the persistent compilation cache off (any non-empty
value but `0`), like `--no-compile-cache`."""


def _load(name: str):
    return importlib.import_module(f"cte_jax.commands.{name}")


def compile_cache_dir() -> Path:
    """Where the command line keeps JAX's persistent compilation cache.

    `$XDG_CACHE_HOME/cte-jax/jax`, or `~/.cache/cte-jax/jax` when XDG_CACHE_HOME is
    unset (the XDG base-directory convention).
    """
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cte-jax" / "jax"


def tree_cache_dir() -> Path:
    """Where the command line keeps the structured-tree cache
    ([`cte_jax.setup_cache`][cte_jax.setup_cache]): `$XDG_CACHE_HOME/cte-jax/trees`,
    beside the compilation cache."""
    return compile_cache_dir().parent / "trees"


def enable_tree_cache(disabled: bool = False) -> Path | None:
    """Turn on the persistent structured-tree cache for this process; return its directory.

    The outlets' impedances and pole fits of a case (the largest part of a command's
    setup) are then read back by the next command that builds the same trees. Off
    (None) under the same switches as the compilation cache (`disabled`,
    `CTE_JAX_NO_COMPILE_CACHE`); a directory that cannot be written leaves it off with
    one warning line.
    """
    from . import setup_cache

    env = os.environ.get(NO_CACHE_ENV, "").strip()
    if disabled or (env and env != "0"):
        return setup_cache.set_tree_cache(None)
    return setup_cache.set_tree_cache(tree_cache_dir())


def enable_compile_cache(disabled: bool = False) -> Path | None:
    """Turn on JAX's persistent compilation cache for this process; return its directory.

    Compiled programs (the solver: several seconds each; the setup's smaller ones)
    are then read back by later runs instead of compiled again. Every compilation
    is kept (no minimum compile time): the setup's many small programs are what a
    repeat run would otherwise compile again. Nothing is done (None) when
    `disabled`, when the environment variable `CTE_JAX_NO_COMPILE_CACHE` is set, or
    when JAX's own `JAX_COMPILATION_CACHE_DIR` already chose a directory (that one
    is used as it is). A directory that cannot be created or written leaves the
    cache off with one warning line on stderr; the command runs as without it.
    """
    import jax

    env = os.environ.get(NO_CACHE_ENV, "").strip()
    if disabled or (env and env != "0"):
        return None
    if jax.config.jax_compilation_cache_dir:
        return Path(jax.config.jax_compilation_cache_dir)
    path = compile_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        print(f"cte-jax: warning: compilation cache off ({path} is not writable: "
              f"{_one_line(exc)})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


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
    from . import __version__

    parser.add_argument("--version", action="version", version=f"cte-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for m in mods:
        p = sub.add_parser(
            m.NAME,
            help=m.HELP,
            description=f"{m.HELP}\n\nexample:\n  {m.EXAMPLE}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        m.add_arguments(p)
        p.add_argument("--no-compile-cache", action="store_true",
                       help="do not read or write the persistent caches: compiled "
                       f"programs ({compile_cache_dir()}) and structured-tree fits "
                       f"({tree_cache_dir()}); also: {NO_CACHE_ENV}=1")
        p.set_defaults(_run=m.run)
    return parser


EXIT_INTERRUPTED = 130
"""Exit status after SIGINT or SIGTERM (128 + SIGINT, the shell's convention)."""


def _one_line_warning(message, category, filename, lineno, line=None):  # noqa: ARG001
    return f"warning: {message}\n"


@contextlib.contextmanager
def _cli_environment() -> Iterator[None]:
    """SIGINT/SIGTERM as recorded interrupts (`_interrupt`) and warnings as one line,
    restored afterwards."""
    old_fmt = warnings.formatwarning
    warnings.formatwarning = _one_line_warning
    try:
        with _interrupt.installed():
            yield
    finally:
        warnings.formatwarning = old_fmt


def _end_startup_handler() -> None:
    """Give Ctrl-C back to Python (KeyboardInterrupt, cleanup) after the import phase."""
    import cte_jax

    startup = getattr(cte_jax, "_interrupted_while_starting", None)
    if threading.current_thread() is not threading.main_thread() or startup is None:
        return
    if signal.getsignal(signal.SIGINT) is startup:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `cte-jax`; returns the exit status."""
    _end_startup_handler()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("cte-jax: interrupted; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    name = f"cte-jax {args.command}"
    _output.INSTALLED.clear()
    enable_compile_cache(disabled=args.no_compile_cache)
    enable_tree_cache(disabled=args.no_compile_cache)
    with _cli_environment():
        try:
            code = int(args._run(args) or 0)
            if _interrupt.pending() is None:
                return code
            # the interrupt was swallowed after the last checkpoint: the work is done
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            print(f"{name}: interrupted; {_interrupted_how(args.command)}", file=sys.stderr)
            return EXIT_INTERRUPTED
        except (CommandError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            print(f"{name}: error: {_one_line(exc)}", file=sys.stderr)
            return 1


def entry(argv: Sequence[str] | None = None) -> None:
    """The `cte-jax` console script: `main`, then exit with its status.

    After an interrupt the process ends with `os._exit` once everything is cleaned up
    and flushed: XLA's runtime threads, stopped mid-compilation or mid-run by the
    interrupt, can crash the interpreter's normal shutdown (seen as SIGSEGV instead
    of status 130).
    """
    code = main(argv)
    if code == EXIT_INTERRUPTED:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def _interrupted_how(command: str) -> str:
    """What an interrupted command leaves behind, for its last line."""
    if _output.INSTALLED:
        done = ", ".join(str(p) for p in _output.INSTALLED)
        return f"{done} had already been written in full"
    if getattr(_load(command), "RESUMABLE", False):
        return "rerun the same command to resume"
    return "nothing was written"


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":  # pragma: no cover
    entry()
