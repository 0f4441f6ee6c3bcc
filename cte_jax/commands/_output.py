"""Output directories that cannot lose data: the one `--out` rule of every command.

The rule (README, `docs/cli.md`), checked by [`check_out`][cte_jax.commands._output.check_out]
before any model is built and again just before the result is moved into place:

| `--out` path | without `--overwrite` | with `--overwrite` |
|---|---|---|
| missing | created (parents too) | created |
| an empty directory | used | used |
| a previous cte-jax run (holds `cte-jax-run.json` and nothing else but what that run wrote) | refused: "pass --overwrite" | replaced |
| a file, a non-empty directory that is not a cte-jax run, a run with other files added, the current directory (or one above it), the home directory, a filesystem root | refused | refused |

Every run directory gets the marker file `cte-jax-run.json` (command, version, time,
the entries the run wrote). Writes are atomic: everything is written into a
temporary directory beside the target (`.NAME.tmp-XXXX`) and renamed into place; an
exception, Ctrl-C or SIGTERM removes the temporary directory and leaves the target as
it was. Replacing a previous run moves it aside for the instant of the swap, with
SIGINT/SIGTERM blocked, and removes it after; nothing hidden is left behind.

The resumable search of `cte-jax bpa` writes into its directory as it goes (the chunk
files must survive an interrupt); [`claim_resumable_dir`][cte_jax.commands._output.claim_resumable_dir]
applies the same rule to it, where continuing the same search is a resume, not an
overwrite.

Host-side only.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import shutil
import signal
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from . import _interrupt
from ._common import CommandError

RUN_MARKER = "cte-jax-run.json"
"""Marker file every command writes into its output directory."""
MARKER_FORMAT = "cte-jax-run/1"

INSTALLED: list[Path] = []
"""Output directories moved into place by this process (for the interrupt message)."""

__all__ = [
    "MARKER_FORMAT",
    "RUN_MARKER",
    "OutTarget",
    "add_out_argument",
    "atomic_output_dir",
    "atomic_subdir",
    "check_out",
    "check_out_args",
    "claim_resumable_dir",
    "read_marker",
    "write_marker",
]


def add_out_argument(
    p: argparse.ArgumentParser,
    *,
    required: bool = False,
    help: str = "output directory",
    option: str = "--out",
    overwrite: bool = True,
) -> None:
    """Register `--out DIR` (or another directory option) and, once, `--overwrite`."""
    rule = " (created; an existing cte-jax run is replaced only with --overwrite)"
    p.add_argument(option, metavar="DIR", required=required, help=help + rule)
    if overwrite:
        p.add_argument(
            "--overwrite", action="store_true",
            help="replace an output directory that holds a previous cte-jax run (never "
            "anything else: other files, the current or home directory are refused)",
        )  # fmt: skip


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("cte_jax")
    except Exception:  # pragma: no cover - not installed as a distribution
        return "unknown"


def write_marker(
    directory: Path, command: str, *, entries: Iterable[str] | None = None, complete: bool = True
) -> None:
    """Write `directory/cte-jax-run.json` (atomically).

    Arguments:
        directory: The run directory.
        command: The command that wrote it (e.g. `"simulate"`).
        entries: Top-level names the run may hold (default: what is there now).
        complete: False while a resumable run is still going.
    """
    names = sorted(set(os.listdir(directory) if entries is None else entries) - {RUN_MARKER})
    data = {
        "format": MARKER_FORMAT,
        "command": command,
        "version": _version(),
        "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "complete": bool(complete),
        "entries": names,
    }
    tmp = directory / f".{RUN_MARKER}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, directory / RUN_MARKER)


def read_marker(directory: Path) -> dict[str, Any] | None:
    """The marker of a run directory, or None when absent or not a valid marker."""
    f = directory / RUN_MARKER
    try:
        data = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != MARKER_FORMAT:
        return None
    if not isinstance(data.get("entries"), list):
        return None
    return data


class OutTarget:
    """A checked output path.

    Attributes:
        path: The absolute target (symbolic links resolved).
        state: `"missing"`, `"empty"` or `"run"` (a previous cte-jax run).
        marker: The previous run's marker when `state == "run"`.
        option: The option that named it (for messages).
        resume: A previous run that `allow_run` accepted, without `--overwrite`:
            continue it rather than replace it.
    """

    __slots__ = ("marker", "option", "path", "resume", "state")

    def __init__(
        self, path: Path, state: str, marker: dict | None, option: str, resume: bool = False
    ):
        self.path, self.state, self.marker, self.option = path, state, marker, option
        self.resume = resume

    def __repr__(self) -> str:
        return f"OutTarget({str(self.path)!r}, {self.state!r})"


def _protected(path: Path) -> str | None:
    """Why `path` may never be an output directory, or None."""
    if path.parent == path:
        return "is a filesystem root"
    try:
        cwd = Path.cwd().resolve()
    except OSError:
        cwd = None
    if cwd is not None and (path == cwd or path in cwd.parents):
        return "is the current directory" if path == cwd else "contains the current directory"
    with contextlib.suppress(RuntimeError, KeyError, OSError):
        home = Path.home().resolve()
        if path == home or path in home.parents:
            return "is the home directory" if path == home else "contains the home directory"
    return None


def _is_temp_name(name: str) -> bool:
    return name.startswith(".") and ".tmp-" in name


def check_out(
    out: str | os.PathLike,
    *,
    overwrite: bool = False,
    option: str = "--out",
    allow_run: Callable[[dict], bool] | None = None,
) -> OutTarget:
    """Check an output path against the `--out` rule (cheap; call before any work).

    Arguments:
        out: The path given.
        overwrite: `--overwrite` was given.
        option: The option name, for messages.
        allow_run: For resumable commands: a previous run whose marker this accepts
            (the same search) is resumed without `--overwrite` (with it, replaced).

    Returns:
        The [`OutTarget`][cte_jax.commands._output.OutTarget].

    Raises:
        CommandError: one line naming the path and the reason.
    """
    given = str(out)
    raw = Path(out).expanduser()
    if os.path.lexists(raw) and not raw.exists():
        raise CommandError(f"{option} {given}: a broken symbolic link; refusing to write there")
    path = raw.resolve()
    why = _protected(path)
    if why is not None:
        raise CommandError(f"{option} {given}: {why}; refusing to write there "
                           "(name a new or empty directory)")
    if not path.exists():
        anc = path.parent
        while not anc.exists():
            anc = anc.parent
        if not anc.is_dir():
            raise CommandError(f"{option} {given}: {anc} is not a directory")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise CommandError(f"{option} {given}: {anc} is not writable")
        return OutTarget(path, "missing", None, option)
    if not path.is_dir():
        raise CommandError(f"{option} {given}: exists and is not a directory; refusing to "
                           "replace it (name a new or empty directory)")
    entries = sorted(os.listdir(path))
    if not entries:
        if not os.access(path, os.W_OK | os.X_OK) or not os.access(path.parent, os.W_OK):
            raise CommandError(f"{option} {given}: not writable")
        return OutTarget(path, "empty", None, option)
    marker = read_marker(path)
    if marker is None:
        raise CommandError(f"{option} {given}: a non-empty directory that is not a cte-jax run "
                           f"({len(entries)} {'entry' if len(entries) == 1 else 'entries'}); refusing to touch it (name a new or "
                           "empty directory)")
    known = set(marker["entries"]) | {RUN_MARKER}
    extra = [e for e in entries if e not in known and not _is_temp_name(e)]
    if extra:
        shown = ", ".join(extra[:3]) + (", …" if len(extra) > 3 else "")
        raise CommandError(f"{option} {given}: holds a cte-jax run plus files it did not write "
                           f"({shown}); refusing to touch it (move them or name another "
                           "directory)")
    resume = allow_run is not None and not overwrite and bool(allow_run(marker))
    if not overwrite and not resume:
        raise CommandError(f"{option} {given}: holds a previous cte-jax {marker.get('command')} "
                           f"run (written {marker.get('written')}); pass --overwrite to "
                           "replace it")
    return OutTarget(path, "run", marker, option, resume)


def check_out_args(args: argparse.Namespace, *options: str) -> None:
    """[`check_out`][cte_jax.commands._output.check_out] each given output option of `args`.

    Arguments:
        args: The parsed arguments (reads `args.<option>` and `args.overwrite`).
        options: Attribute names (default `"out"`); unset ones are skipped.

    Raises:
        CommandError: for an output path the rule refuses.
    """
    overwrite = bool(getattr(args, "overwrite", False))
    seen = []
    for name in options or ("out",):
        value = getattr(args, name, None)
        if value is None:
            continue
        opt = "--" + name.replace("_", "-")
        t = check_out(value, overwrite=overwrite, option=opt)
        for other_opt, other in seen:
            if t.path == other or t.path in other.parents or other in t.path.parents:
                raise CommandError(f"{opt} {value} and {other_opt} overlap; name separate "
                                   "directories")
        seen.append((opt, t.path))


@contextlib.contextmanager
def _signals_blocked() -> Iterator[None]:
    """Hold SIGINT/SIGTERM for the few system calls of a directory swap."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    except (AttributeError, OSError, ValueError):  # pragma: no cover - not POSIX
        yield
        return
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o777 & ~mask


def _install(tmp: Path, target: OutTarget) -> None:
    """Move the finished temporary directory into place (signals blocked)."""
    path = target.path
    path.parent.mkdir(parents=True, exist_ok=True)
    with _signals_blocked():
        if target.state == "missing":
            os.rename(tmp, path)  # fails if something appeared there meanwhile
        elif target.state == "empty":
            os.rmdir(path)  # fails if it is no longer empty
            os.rename(tmp, path)
        else:
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.rmdir(old)
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
            if old.exists():
                raise OSError(f"could not remove the previous run (now at {old})")


@contextlib.contextmanager
def atomic_output_dir(
    out: str | os.PathLike | None,
    *,
    command: str = "cte-jax",
    overwrite: bool = False,
    option: str = "--out",
) -> Iterator[Path | None]:
    """Write a run directory atomically under the `--out` rule.

    Yields a temporary directory beside the target; on a normal exit the run marker
    is added and the directory moved into place (replacing a previous run only with
    `overwrite`); on any exception (Ctrl-C included) it is removed and the target is
    untouched. `out=None` yields None (nothing is written).

    Raises:
        CommandError: when the rule refuses the target (checked on entry and again
            before the swap, since a long run may outlive what was there).
    """
    if out is None:
        yield None
        return
    target = check_out(out, overwrite=overwrite, option=option)
    anc = target.path.parent
    anc.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.path.name}.tmp-", dir=anc))
    try:
        os.chmod(tmp, _umask_mode())
        yield tmp
        _interrupt.check()  # an interrupt swallowed by a callback still stops the swap
        write_marker(tmp, command)
        _install(tmp, check_out(out, overwrite=overwrite, option=option))
        INSTALLED.append(target.path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def atomic_subdir(path: Path) -> Iterator[Path]:
    """Replace a sub-directory of a run directory the command owns (e.g. `figures/`) atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        os.chmod(tmp, _umask_mode())
        yield tmp
        with _signals_blocked():
            if path.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
                os.rmdir(old)
                os.rename(path, old)
                os.rename(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def claim_resumable_dir(
    target: OutTarget, command: str, entries: Iterable[str]
) -> Path:
    """Take a checked target for a resumable run that writes into it as it goes.

    A missing or empty directory is created and marked (incomplete); a previous run
    of the same search is kept as it is (a resume); any other previous run (allowed
    only with `--overwrite` by [`check_out`][cte_jax.commands._output.check_out]) is
    removed first, with SIGINT/SIGTERM held. Call after the cheap checks and setup,
    just before the first result is written.

    Arguments:
        target: From `check_out(..., allow_run=...)`.
        command: The command name for the marker.
        entries: Every top-level name the run may write.

    Returns:
        The run directory.
    """
    path = target.path
    entries = list(entries)
    if target.state == "run":
        if target.resume:
            write_marker(path, command, entries=entries, complete=False)
            return path
        with _signals_blocked():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.rmdir(old)
            os.rename(path, old)
            path.mkdir()
            shutil.rmtree(old, ignore_errors=True)
    path.mkdir(parents=True, exist_ok=True)
    write_marker(path, command, entries=entries, complete=False)
    return path
