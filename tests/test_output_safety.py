"""Nothing a user owns is destroyed: the `--out` rule, interrupts and damaged run files.

- Hypothesis draws output-path states (missing, empty directory, file, non-empty
  directory, a previous cte-jax run with and without `--overwrite`, a run with a user
  file added, the current directory, the home directory, symbolic links to each) and
  runs the real `cte-jax network --out` command on them: every file that existed
  before is unchanged afterwards unless it belonged to a run that `--overwrite`
  replaced, refusals are one line with exit status 1, and no temporary or `.old`
  entry is left anywhere.
- SIGINT and SIGTERM sent to a real `cte-jax` process while it writes: exit 130, one
  line, no partial output.
- Damaged `summary.json` / `waveforms.npz` / `model.npz` of a run directory: export and
  report give one line naming the file.
- `cte-jax bpa`: a damaged chunk is recomputed on resume, not trusted; a different
  search in the same directory needs `--overwrite`; Ctrl-C at random points of the
  search (slow) resumes to the CSV of an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from conftest import cli_cache_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cte_jax import cli
from cte_jax.commands._output import RUN_MARKER, atomic_output_dir, check_out

STATES = ("missing", "missing_parent", "empty", "file", "nonempty", "run", "run_plus_user",
          "cwd", "home", "root", "broken_link")  # fmt: skip


def _snapshot(root: Path) -> dict[str, tuple[str, bytes | str]]:
    """Every entry under `root` (not following links): relative path -> (kind, content)."""
    out: dict[str, tuple[str, bytes | str]] = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_dir():
                out[rel] = ("dir", b"")
            else:
                out[rel] = ("file", p.read_bytes())
    return out


def _make_run(path: Path) -> None:
    """A previous cte-jax run directory (written by the real helper)."""
    with atomic_output_dir(path, command="network") as d:
        (d / "summary.json").write_text('{"old": true}\n')
        (d / "network").mkdir()
        (d / "network" / "Dimensions.txt").write_text("old\n")


def _setup(sandbox: Path, state: str, link: bool) -> tuple[str, Path, set[str]]:
    """Create the state; return (the --out argument, the cwd to run in, entries that a
    successful --overwrite may replace)."""
    home = sandbox / "home"
    work = home / "work"
    work.mkdir(parents=True)
    (home / "thesis.txt").write_text("my thesis\n")
    (work / "notes.txt").write_text("keep me\n")
    target = work / "out"
    replaceable: set[str] = set()
    if state == "missing_parent":
        target = work / "a" / "b" / "out"
    elif state == "empty":
        target.mkdir()
    elif state == "file":
        target.write_text("a user's file\n")
    elif state == "nonempty":
        (target / "figures").mkdir(parents=True)
        (target / "notes.txt").write_text("user notes\n")
        (target / "figures" / "keep.png").write_bytes(b"\x89PNG user")
    elif state in ("run", "run_plus_user"):
        _make_run(target)
        replaceable = {str(p.relative_to(sandbox)) for p in [target, *target.rglob("*")]}
        if state == "run_plus_user":
            (target / "mine.txt").write_text("added by the user\n")
            replaceable = set()
    elif state == "cwd":
        return ".", work, replaceable
    elif state == "home":
        return str(home), work, replaceable
    elif state == "root":
        return "/", work, replaceable
    elif state == "broken_link":
        (work / "dangling").symlink_to(work / "nowhere")
        return str(work / "dangling"), work, replaceable
    if link and state != "missing_parent":
        ln = work / "link"
        ln.symlink_to(target, target_is_directory=True)
        return str(ln), work, replaceable
    return str(target), work, replaceable


@contextlib.contextmanager
def _in(cwd: Path, home: Path):
    old_cwd, old_home = os.getcwd(), os.environ.get("HOME")
    os.chdir(cwd)
    os.environ["HOME"] = str(home)
    try:
        yield
    finally:
        os.chdir(old_cwd)
        if old_home is None:
            os.environ.pop("HOME", None)
        else:
            os.environ["HOME"] = old_home


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(state=st.sampled_from(STATES), overwrite=st.booleans(), link=st.booleans())
def test_out_rule_never_loses_a_user_file(state, overwrite, link):
    with tempfile.TemporaryDirectory() as tmp:
        sandbox = Path(tmp)
        out_arg, cwd, replaceable = _setup(sandbox, state, link)
        before = _snapshot(sandbox)
        argv = ["network", "--out", out_arg] + (["--overwrite"] if overwrite else [])
        err = tempfile.TemporaryFile(mode="w+")
        with _in(cwd, sandbox / "home"), contextlib.redirect_stderr(err), \
                contextlib.redirect_stdout(open(os.devnull, "w")):  # noqa: SIM115
            code = cli.main(argv)
        err.seek(0)
        message = err.read()
        after = _snapshot(sandbox)
        expect_ok = state in ("missing", "missing_parent", "empty") or (
            state == "run" and overwrite)
        if link and state == "missing":  # a link to nothing: refused, never followed
            expect_ok = False
        assert code == (0 if expect_ok else 1), (state, overwrite, link, message)
        if not expect_ok:
            assert message.count("\n") == 1 and "error:" in message, message
            assert after == before  # a refusal changes nothing at all
        for rel, entry in before.items():
            if rel in replaceable:
                continue
            assert after.get(rel) == entry, f"{rel} changed ({state}, overwrite={overwrite})"
        leftovers = [r for r in after if ".tmp-" in r or ".old-" in r]
        assert leftovers == []
        if expect_ok:
            real = (cwd / out_arg).resolve()
            assert json.loads((real / RUN_MARKER).read_text())["command"] == "network"
            assert (real / "summary.json").is_file()


def test_refusals_name_the_cause(tmp_path, monkeypatch):
    from cte_jax.commands._common import CommandError

    monkeypatch.chdir(tmp_path)
    (tmp_path / "f.txt").write_text("x")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "a").write_text("x")
    _make_run(tmp_path / "r")
    cases = {"f.txt": "not a directory", "d": "not a cte-jax run", ".": "current directory",
             "r": "pass --overwrite", "/": "filesystem root"}
    for arg, why in cases.items():
        with pytest.raises(CommandError, match=why):
            check_out(arg)
    assert check_out("r", overwrite=True).state == "run"
    assert check_out("new/deeper").state == "missing"
    # a damaged marker is not a run: refused even with --overwrite
    (tmp_path / "r" / RUN_MARKER).write_text("{not json")
    with pytest.raises(CommandError, match="not a cte-jax run"):
        check_out("r", overwrite=True)


def test_failed_write_leaves_the_previous_run(tmp_path):
    out = tmp_path / "o"
    with atomic_output_dir(out, command="t") as d:
        (d / "a.txt").write_text("first")
    for exc in (RuntimeError("boom"), KeyboardInterrupt()):
        with pytest.raises(type(exc)), atomic_output_dir(out, command="t", overwrite=True) as d:
            (d / "a.txt").write_text("partial")
            raise exc
        assert (out / "a.txt").read_text() == "first"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]
    with atomic_output_dir(out, command="t", overwrite=True) as d:
        (d / "b.txt").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt", RUN_MARKER]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_state_changed_during_the_run_is_rechecked(tmp_path):
    """A directory the user filled while the command ran is not replaced."""
    from cte_jax.commands._common import CommandError

    out = tmp_path / "o"
    with pytest.raises(CommandError, match="not a cte-jax run"):
        with atomic_output_dir(out, command="t") as d:
            (d / "a.txt").write_text("result")
            out.mkdir()
            (out / "user.txt").write_text("mine")
    assert (out / "user.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_interrupt_in_process_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch):
    from cte_jax.commands import network

    def stop(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(network, "write_reference_inputs", stop)
    code = cli.main(["network", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 130
    assert err == "cte-jax network: interrupted; nothing was written\n"
    assert list(tmp_path.iterdir()) == []


_SLOW_WRITE = """
import sys, time
import cte_jax.commands.network as n
def slow(*a, **k):
    print("writing", flush=True)
    time.sleep(120)
n.write_reference_inputs = slow
from cte_jax.cli import main
sys.exit(main(["network", "--out", sys.argv[1]]))
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_to_a_real_process(tmp_path, sig):
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITE, str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"  # inside the atomic write
        assert [p.name for p in tmp_path.iterdir() if ".tmp-" in p.name]  # work in progress
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert err == "cte-jax network: interrupted; nothing was written\n"
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------ damaged run files


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    from test_analysis_cli import make_case, simulate_case

    base = tmp_path_factory.mktemp("damaged")
    out = base / "run"
    simulate_case(make_case(base / "case"), out)
    return out


def _damaged_copy(run_dir: Path, dest: Path, name: str, how: str) -> Path:
    import shutil

    shutil.copytree(run_dir, dest)
    f = dest / name
    data = f.read_bytes()
    f.write_bytes(b"" if how == "empty" else data[: len(data) // 2])
    return dest


@pytest.mark.parametrize("name", ["summary.json", "waveforms.npz", "model.npz"])
@pytest.mark.parametrize("how", ["empty", "truncated"])
def test_damaged_run_files_give_one_line_naming_the_file(run_dir, tmp_path, capsys, name, how):
    bad = _damaged_copy(run_dir, tmp_path / "bad", name, how)
    for argv in (["export", str(bad), "--csv", str(tmp_path / "csv")],
                 ["report", str(bad), "--out", str(tmp_path / "rep")]):
        code = cli.main(argv)
        err = capsys.readouterr().err
        assert code == 1, argv
        assert err.count("\n") == 1 and name in err and "Traceback" not in err, err
        assert not (tmp_path / "csv").exists() and not (tmp_path / "rep").exists()


def test_damaged_baseline_is_one_line(run_dir, tmp_path, capsys):
    from cte_jax.analysis.summary import load_baseline

    bad = _damaged_copy(run_dir, tmp_path / "bad", "analysis.npz", "truncated")
    with pytest.raises(ValueError, match="analysis.npz"):
        load_baseline(bad)


# ------------------------------------------------------------------ bpa chunks

# The small coarse network of test_bpa_physics (15 vessels, h = 0.5 cm, 2 ring + 2 web
# lesions) in place of the built-in one: a treatment takes a fraction of a second.
_SMALL = """
import sys
sys.path.insert(0, {tests!r})
from test_bpa_physics import LESIONS, small_base
from cte_jax.inflow import parametric_inflow
from cte_jax.commands import sweep
sweep._base = lambda args: (small_base(), LESIONS, parametric_inflow(), "consistent")
"""
BPA_ARGS = ["bpa", "--k", "2", "--chunk", "1", "--cpu-devices", "1", "--dt", repr(0.85 / 4096),
            "--periods", "1", "--pre-max-periods", "2", "--no-figures"]  # fmt: skip
COMBOS = "lesion_1,lesion_2\n0,1\n1,2\n2,3\n0,3\n"


@pytest.fixture
def small_bpa(tmp_path, monkeypatch):
    """The bpa arguments (with --combos) for the small network, substituted in process."""
    from test_bpa_physics import LESIONS, small_base

    from cte_jax.commands import sweep
    from cte_jax.inflow import parametric_inflow

    monkeypatch.setattr(sweep, "_base", lambda args: (small_base(), LESIONS,
                                                      parametric_inflow(), "consistent"))
    combos = tmp_path / "combos.csv"
    combos.write_text(COMBOS)
    return [*BPA_ARGS, "--combos", str(combos)]


def _fake_bpa_run(out: Path) -> dict[str, bytes]:
    """A previous bpa search directory of some other search (marker, manifest, a chunk)."""
    from cte_jax.commands._output import write_marker

    (out / "chunks").mkdir(parents=True)
    (out / "chunks" / "chunk_00000.npz").write_bytes(b"earlier results")
    (out / "search.json").write_text(json.dumps({"format": "cte_jax.treatment.search/1",
                                                 "settings": {"steps_per_period": 1}}))
    write_marker(out, "bpa", entries=("chunks", "search.json"), complete=False)
    return {str(f): f.read_bytes() for f in out.rglob("*") if f.is_file()}


def test_bpa_refusals_come_before_any_model_is_built(small_bpa, tmp_path, capsys, monkeypatch):
    from cte_jax import case_model

    def no_model(*a, **k):
        raise AssertionError("a model was built before the --out check")

    monkeypatch.setattr(case_model, "scenario", no_model)
    out = tmp_path / "bpa"
    out.mkdir()
    (out / "mine.txt").write_text("x")
    assert cli.main([*small_bpa, "--out", str(out)]) == 1
    assert "not a cte-jax run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]
    other = tmp_path / "other"
    before = _fake_bpa_run(other)
    assert cli.main([*small_bpa, "--out", str(other)]) == 1
    err = capsys.readouterr().err
    assert "holds a different bpa search (differs in" in err and "--overwrite" in err
    assert cli.main([*small_bpa, "--no-resume", "--out", str(other)]) == 1
    assert "--no-resume would discard" in capsys.readouterr().err
    assert {str(f): f.read_bytes() for f in other.rglob("*") if f.is_file()} == before
    _make_run(tmp_path / "sim")  # another command's run: --overwrite needed as everywhere
    assert cli.main([*small_bpa, "--out", str(tmp_path / "sim")]) == 1
    assert "pass --overwrite" in capsys.readouterr().err


@pytest.mark.slow
def test_bpa_out_rule_and_damaged_chunk(small_bpa, tmp_path, capsys):
    argv = small_bpa
    out = tmp_path / "bpa"
    # a non-run directory is refused before any model is built
    out.mkdir()
    (out / "mine.txt").write_text("x")
    assert cli.main([*argv, "--out", str(out)]) == 1
    assert "not a cte-jax run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]
    (out / "mine.txt").unlink()
    assert cli.main([*argv, "--out", str(out)]) == 0
    csv1 = (out / "bpa_results.csv").read_text()
    marker = json.loads((out / RUN_MARKER).read_text())
    assert marker["command"] == "bpa" and marker["complete"]
    capsys.readouterr()
    # a damaged chunk is recomputed, not trusted; the resumed CSV is the same
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 4
    data = chunks[1].read_bytes()
    chunks[1].write_bytes(data[: len(data) // 3])
    chunks[2].write_bytes(b"")
    with pytest.warns(UserWarning, match="recomputing this chunk") as warned:
        assert cli.main([*argv, "--out", str(out)]) == 0
    named = " ".join(str(w.message) for w in warned)
    assert chunks[1].name in named and chunks[2].name in named
    assert "Traceback" not in capsys.readouterr().err
    assert (out / "bpa_results.csv").read_text() == csv1
    # another search (other dt) in the same directory needs --overwrite
    other = [a if a != repr(0.85 / 4096) else repr(0.85 / 5120) for a in argv]
    assert cli.main([*other, "--out", str(out)]) == 1
    assert "differs in settings" in capsys.readouterr().err
    assert (out / "bpa_results.csv").read_text() == csv1
    # --no-resume discards the chunks: it needs --overwrite too
    assert cli.main([*argv, "--no-resume", "--out", str(out)]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "bpa_results.csv").read_text() == csv1
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name or ".old-" in p.name]
    # with --overwrite the other search replaces it
    assert cli.main([*other, "--overwrite", "--out", str(out)]) == 0
    assert (out / "bpa_results.csv").read_text() != csv1


def test_interrupt_while_importing_is_one_line(tmp_path):
    script = Path(sys.executable).parent / "cte-jax"
    if not script.exists():
        pytest.skip("the cte-jax console script is not installed (pip install -e .)")
    proc = subprocess.Popen([str(script), "network", "--out", str(tmp_path / "o")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)  # Python is up; the package import (seconds) is under way
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err == "cte-jax: interrupted while starting; nothing was written\n"
    assert list(tmp_path.iterdir()) == []


def _wait_for(cond, proc, timeout=300.0) -> bool:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


@pytest.mark.slow
def test_bpa_sigint_at_random_points_resumes_to_the_same_csv(tmp_path):
    """SIGINT in setup, in the first chunk and between chunks (random delays); each rerun
    ends with the CSV of an uninterrupted run."""
    import random

    combos = tmp_path / "combos.csv"
    combos.write_text(COMBOS)
    argv = [*BPA_ARGS, "--combos", str(combos)]
    prog = _SMALL.format(tests=str(Path(__file__).parent)) + (
        "print('ready', flush=True)\n"
        "from cte_jax.cli import entry\n"
        "entry(sys.argv[1:])\n"
    )
    cmd = [sys.executable, "-c", prog, *argv]
    # the user's default: the compilation cache on (one cache for the seven runs, so
    # only the first compiles; an interrupt may come while it is being written)
    env = cli_cache_env(tmp_path)
    ref = tmp_path / "ref"
    subprocess.run([*cmd, "--out", str(ref)], check=True, capture_output=True, env=env)
    expected = (ref / "bpa_results.csv").read_text()
    assert any((tmp_path / "xdg-cache" / "cte-jax" / "jax").iterdir())
    rng = random.Random(20)
    for point in ("setup", "first chunk", "between chunks"):
        out = tmp_path / point.replace(" ", "_")
        proc = subprocess.Popen([*cmd, "--out", str(out)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env)
        try:
            assert proc.stdout.readline().strip() == "ready"
            if point == "setup":
                time.sleep(rng.uniform(0.0, 3.0))
            elif point == "first chunk":
                assert _wait_for(lambda o=out: (o / "search.json").exists(), proc)
            else:
                k = rng.randint(1, 3)
                assert _wait_for(
                    lambda o=out, k=k: len(list((o / "chunks").glob("chunk_*.npz"))) >= k, proc)
            interrupted = proc.poll() is None
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
        if interrupted:
            assert proc.returncode == 130, err
            # SIGINT sent in the last instant, after the output was in place, is
            # reported as such (and the rerun below is then a plain resume)
            assert err.strip().splitlines()[-1] in (
                "cte-jax bpa: interrupted; rerun the same command to resume",
                f"cte-jax bpa: interrupted; {out} had already been written in full"), err
            assert "Traceback" not in err
        rerun = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True,
                               env=env)
        assert rerun.returncode == 0, rerun.stderr
        assert (out / "bpa_results.csv").read_text() == expected, point
        assert not [p for p in out.rglob("*") if ".tmp-" in p.name or ".old-" in p.name]


def test_old_option_spelling_is_accepted_with_one_deprecation_line(capsys):
    from cte_jax.commands import bpa

    p = __import__("argparse").ArgumentParser()
    bpa.add_arguments(p)
    new = p.parse_args(["--periods", "3", "--out", "x"])
    assert capsys.readouterr().err == ""
    old = p.parse_args(["--fixed-periods", "3", "--out", "x"])
    assert old.fixed_periods == new.fixed_periods == 3
    err = capsys.readouterr().err
    assert err == "cte-jax: note: --fixed-periods is deprecated and will be removed; use --periods\n"
