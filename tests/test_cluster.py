"""Searches on a Dask cluster (issue 24): `cte_jax.treatment.cluster`, `bpa --scheduler`.

Every check compares with the in-process search: the files must be the same bytes.
The machinery test uses a synthetic metric function (as test_treatment_search); the
slow test runs `cte-jax bpa --scheduler local:2` on the small network of
test_bpa_physics, kills a worker mid-run, interrupts the driver and resumes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("distributed", reason="Dask is not installed (pip install 'cte_jax[cluster]')")

from cte_jax.treatment import combination_weights, lesion_combinations, run_search  # noqa: E402
from cte_jax.treatment.cluster import (  # noqa: E402
    DaskChunks,
    Recipe,
    WorkerSetup,
    open_client,
    parse_scheduler,
)
from cte_jax.treatment.search import TASK_FAILED, read_results_csv  # noqa: E402

N = 6
EFFECT = np.linspace(0.3, 1.4, N)


def toy_metrics(poison: tuple[float, ...] | None = None):
    """Builder (imported by the workers): a member-wise metric function; the row equal
    to `poison` raises at run time, on every try."""

    def check(w):
        if poison is not None and np.any(np.all(np.asarray(w) == np.asarray(poison), axis=-1)):
            raise RuntimeError("poisoned treatment")
        return np.zeros(np.shape(w)[:-1])

    def member(w):
        zero = jax.pure_callback(check, jax.ShapeDtypeStruct((), w.dtype), w,
                                 vmap_method="sequential")  # fmt: skip
        relief = w @ jnp.asarray(EFFECT)
        return {"mpap": 22.0 - relief + 0.01 * relief**2 + zero, "ffr": 0.3 + 0.6 * w,
                "status": jnp.zeros((), jnp.int32)}  # fmt: skip

    return jax.vmap(member)


def _worker_setup():
    from cte_jax.treatment import cluster

    return cluster._CONFIGURED.get("setup")


def test_parse_scheduler():
    assert parse_scheduler("local:3") == ("local", 3)
    assert parse_scheduler("tcp://10.0.0.1:8786") == ("address", "tcp://10.0.0.1:8786")
    for bad in ("local", "local:0", "local:x"):
        with pytest.raises(ValueError, match="local:N"):
            parse_scheduler(bad)


def test_bpa_scheduler_argument_errors_are_one_line(tmp_path, capsys):
    from cte_jax import cli

    base = ["bpa", "--k", "2", "--out", str(tmp_path / "o")]
    assert cli.main([*base, "--compile-cache", str(tmp_path / "c")]) == 1
    assert "--compile-cache is for the workers of --scheduler" in capsys.readouterr().err
    assert cli.main([*base, "--scheduler", "local:0"]) == 1
    assert "write local:N with N ≥ 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


def test_local_cluster_search_equals_in_process_and_keeps_failed_chunks(tmp_path):
    """One worker process (the slow test runs two): the same CSV bytes as in process; a chunk failing on every
    retry is kept as rows with status task_failed (not written, so a rerun computes it)."""
    w = combination_weights(lesion_combinations(N, 2), N)  # 15 treatments
    ref = run_search(toy_metrics(), w, chunk_size=2, out_dir=tmp_path / "ref",
                     devices=jax.devices()[:1], progress=False)  # fmt: skip
    poison = tuple(float(x) for x in w[5])
    with open_client("local:1") as client:
        setup = WorkerSetup(str(tmp_path / "cache"))
        ex = DaskChunks(client, setup, retries=1)
        assert ex.n_devices == 1 and ex.platform == jax.devices()[0].platform
        assert list(client.run(_worker_setup).values()) == [setup]  # configured
        ex.prepare(Recipe(toy_metrics))
        res = run_search(toy_metrics(), w, chunk_size=2, out_dir=tmp_path / "dask",
                         executor=ex, progress=False)  # fmt: skip
        assert (tmp_path / "dask" / "bpa_results.csv").read_bytes() == ref.path.read_bytes()
        assert sorted(os.listdir(tmp_path / "dask" / "chunks")) == sorted(
            os.listdir(tmp_path / "ref" / "chunks"))
        assert res.stats["executor"]["tasks"] == 8 and res.stats["chunks_failed"] == []
        assert any((tmp_path / "cache").iterdir())  # the workers' compilation cache
        bad = tmp_path / "bad"
        ex.prepare(Recipe(toy_metrics, (poison,)))
        res = run_search(toy_metrics(), w, chunk_size=2, out_dir=bad, executor=ex,
                         progress=False)  # fmt: skip
    assert [c["chunk"] for c in res.stats["chunks_failed"]] == [2]  # rows 4, 5
    assert "poisoned treatment" in res.stats["chunks_failed"][0]["error"]
    got = read_results_csv(bad / "bpa_results.csv")
    assert len(got["treatment"]) == 15
    assert list(got["status"][4:6]) == [TASK_FAILED] * 2 and not got["ok"][4:6].any()
    assert np.isnan(got["mpap"][4:6]).all()
    keep = np.r_[0:4, 6:15]
    assert np.array_equal(got["mpap"][keep], read_results_csv(ref.path)["mpap"][keep])
    assert not (bad / "chunks" / "chunk_00002.npz").exists()


# ------------------------------------------------------------------ bpa --scheduler

_SMALL = """
import sys
sys.path.insert(0, {tests!r})
from test_bpa_physics import LESIONS, small_base
from cte_jax.inflow import parametric_inflow
from cte_jax.commands import sweep
from cte_jax.scenarios import Lesion
LESIONS5 = (*LESIONS, Lesion("web", 12, 0.009))  # 5 lesions: 8 of the 10 pairs below
sweep._base = lambda args: (small_base(), LESIONS5, parametric_inflow(), "consistent")
print('ready', flush=True)
from cte_jax.cli import entry
entry(sys.argv[1:])
"""
BPA_ARGS = ["bpa", "--k", "2", "--chunk", "1", "--cpu-devices", "1", "--dt", repr(0.85 / 4096),
            "--periods", "1", "--pre-max-periods", "2", "--no-figures"]  # fmt: skip
COMBOS = "lesion_1,lesion_2\n0,1\n1,2\n2,3\n0,3\n0,4\n1,3\n2,4\n3,4\n"


def _workers(pid: int) -> list[int]:
    """PIDs of the Dask worker processes a driver started (multiprocessing children)."""
    import psutil

    found = []
    for p in psutil.Process(pid).children(recursive=True):
        try:
            cmd = " ".join(p.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in cmd and "resource_tracker" not in cmd:
            found.append(p.pid)
    return found


def _wait(cond, proc, timeout=400.0) -> bool:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_bpa_on_local_cluster_survives_a_killed_worker_and_an_interrupt(tmp_path):
    """`bpa --scheduler local:2`, 8 treatments, against the in-process run: a worker
    killed (SIGKILL) mid-run, then the driver interrupted (SIGINT) once half the chunks
    are written; the rerun resumes and its bpa_results.csv is the in-process one, byte
    for byte, and its fresh workers load the chunk program from the compilation cache
    instead of compiling it (one cache for all runs; it also spares the drivers' setup
    compilations)."""
    import psutil

    combos = tmp_path / "combos.csv"
    combos.write_text(COMBOS)
    cache = tmp_path / "jax-cache"
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache),
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]),
                                          os.environ.get("PYTHONPATH", "")])}  # fmt: skip
    cmd = [sys.executable, "-c", _SMALL.format(tests=str(Path(__file__).parent)), *BPA_ARGS,
           "--combos", str(combos)]  # fmt: skip
    t0 = time.perf_counter()

    def mark(what: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {what}", flush=True)

    ref = tmp_path / "ref"
    subprocess.run([*cmd, "--out", str(ref)], check=True, capture_output=True, env=env)
    expected = (ref / "bpa_results.csv").read_text()
    mark("in-process run")

    out = tmp_path / "dask"
    dask_cmd = [*cmd, "--scheduler", "local:2", "--compile-cache", str(cache), "--out", str(out)]
    proc = subprocess.Popen(dask_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)  # fmt: skip
    chunks = out / "chunks"

    def written() -> int:
        return len(list(chunks.glob("chunk_*.npz"))) if chunks.is_dir() else 0

    try:
        assert proc.stdout.readline().strip() == "ready"
        assert _wait(lambda: written() >= 1, proc), proc.communicate()[1]
        mark("first chunk on the cluster")
        workers = _workers(proc.pid)
        assert len(workers) == 2, workers
        os.kill(workers[0], signal.SIGKILL)  # mid-run: the other chunks are in flight
        assert _wait(lambda: written() >= 4, proc), proc.communicate()[1]
        alive = _workers(proc.pid)
        assert workers[0] not in alive
        mark("4 chunks; SIGINT")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        mark("driver ended")
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode != 0:  # else it finished before the interrupt arrived
        assert proc.returncode == 130, err
        assert err.strip().splitlines()[-1] == (
            "cte-jax bpa: interrupted; rerun the same command to resume"), err
    assert "Traceback" not in err, err
    assert not [p for p in alive if psutil.pid_exists(p)
                and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]  # workers ended
    n_before = written()
    assert 4 <= n_before <= 8
    programs = sorted(cache.glob("jit_checked-*"))  # the chunk program, compiled once
    assert programs

    rerun = subprocess.run(dask_cmd, capture_output=True, text=True, env=env)
    mark("resumed")
    assert rerun.returncode == 0, rerun.stderr
    assert (out / "bpa_results.csv").read_text() == expected
    stats = json.loads((out / "summary.json").read_text())["search"]
    assert stats["chunks_resumed"] == n_before and stats["chunks_failed"] == []
    assert stats["executor"]["tasks"] == 8 - n_before
    # the new workers loaded the program from the cache: nothing new compiled
    assert sorted(cache.glob("jit_checked-*")) == programs
    assert sorted(p.name for p in chunks.iterdir()) == sorted(
        p.name for p in (ref / "chunks").iterdir())
    for f in (ref / "chunks").iterdir():  # every chunk's arrays, bit for bit
        with np.load(f) as a, np.load(chunks / f.name) as b:
            assert sorted(a.files) == sorted(b.files)
            assert all(np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f")
                       for k in a.files), f.name
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]


@pytest.mark.slow  # a scheduler, a worker and two small searches: ≈ 1–2 min on 2 cores
def test_bpa_on_a_separately_started_scheduler_equals_in_process(tmp_path):
    """`--scheduler ADDRESS`: a `dask scheduler` and a `dask worker` started as their own
    processes (as on a cluster); the search's CSV is the in-process one, byte for byte,
    and the worker is not pinned (only `local:N` pins)."""
    combos = tmp_path / "combos.csv"
    combos.write_text(COMBOS)
    # one compilation cache for every process: the worker loads the chunk program the
    # in-process run compiled (the bits are the same either way)
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax-cache"),
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]),
                                          os.environ.get("PYTHONPATH", "")])}  # fmt: skip
    cmd = [sys.executable, "-c", _SMALL.format(tests=str(Path(__file__).parent)), *BPA_ARGS,
           "--combos", str(combos)]  # fmt: skip
    ref = tmp_path / "ref"
    subprocess.run([*cmd, "--out", str(ref)], check=True, capture_output=True, env=env)
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        t0 = time.perf_counter()
        while not sched_file.is_file() and time.perf_counter() - t0 < 120:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
             "--nworkers", "1", "--no-dashboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))  # fmt: skip
        out = tmp_path / "dask"
        r = subprocess.run([*cmd, "--scheduler", address, "--out", str(out)],
                           capture_output=True, text=True, env=env, timeout=600)  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
        assert (out / "bpa_results.csv").read_bytes() == (ref / "bpa_results.csv").read_bytes()
        stats = json.loads((out / "summary.json").read_text())["search"]
        assert stats["executor"]["tasks"] == 8 and stats["chunks_failed"] == []
        from distributed import Client

        if hasattr(os, "sched_getaffinity"):
            with Client(address, timeout=30) as client:
                masks = list(client.run(lambda: sorted(os.sched_getaffinity(0))).values())
            assert masks == [sorted(os.sched_getaffinity(0))]  # not pinned
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
