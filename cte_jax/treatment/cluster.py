"""Chunks of a search as Dask tasks: an embedded `LocalCluster` or an existing scheduler.

[`run_search`][cte_jax.treatment.search.run_search] with
`executor=DaskChunks(...)` sends each chunk to a Dask cluster as one task and writes
the results itself, as they come back, in the usual `chunks/` layout: resume,
`--overwrite` and `bpa_results.csv` are those of the in-process search.

- **What travels**: a compiled program cannot be pickled, so the workers get a
  [`Recipe`][cte_jax.treatment.cluster.Recipe], a module-level builder and its
  arguments (for `cte-jax bpa`: `make_batch_metrics` and the treatment plan, solver
  settings, warm start and KL baseline the driver computed), pickled once into bytes.
  The task function unpickles it after the worker's JAX is configured and builds the
  chunk program once per process (`functools.lru_cache` keyed on the recipe's digest
  and the chunk shape): every later chunk on that worker reuses the compiled program.
- **Compilation cache**: every worker points `jax_compilation_cache_dir` at one
  directory ([`WorkerSetup`][cte_jax.treatment.cluster.WorkerSetup], applied by a
  worker plugin when a worker starts and again at the start of each task), so a
  restarted or added worker loads the program instead of compiling it.
- **Faults**: a worker that dies mid-chunk is replaced (the nanny) and its task run
  elsewhere (Dask's `allowed-failures`); a task that raises is retried `retries`
  times; a chunk that fails on every try is reported back as an exception (its rows
  get status `TASK_FAILED`, not dropped). At most about two tasks per worker thread
  are in flight, so an interrupted driver loses little and the scheduler holds few
  copies of the recipe.

Dask (`pip install "cte_jax[cluster]"`) is imported only here, only when used.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import logging
import os
import pickle
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from .search import ChunkExecutor, ChunkProgram

__all__ = [
    "DaskChunks", "JaxSetupPlugin", "Recipe", "WorkerSetup", "configure_worker", "local_setup",
    "open_client", "parse_scheduler", "pin_worker", "probe", "run_chunk",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class WorkerSetup:
    """How a worker process configures JAX before its first chunk.

    Attributes:
        compile_cache: Directory of JAX's persistent compilation cache (shared by all
            workers; on a cluster it must be on a filesystem every node sees), or None.
        cpu_devices: JAX CPU devices per worker process (ignored on GPU/TPU).
        pin_cores: Cores per worker when the workers share one machine (`local:N`): worker
            i is pinned to cores `[i·pin_cores, (i+1)·pin_cores)` of the ones the driver
            may use, before its JAX starts; 0 (default, and for an existing scheduler):
            no pinning. Why: an unpinned XLA CPU client sizes its thread pool to every
            core of the machine, and a single-device program then passes each time step
            between pool threads; two such processes on two cores turned those hand-offs
            into ~7000 context switches per treatment and ~1.6× the CPU time of the
            same member in one process (measured, benchmarks/README.md "run F"). Pinned,
            XLA sizes the pool to the worker's own cores.
    """

    compile_cache: str | None = None
    cpu_devices: int = 1
    pin_cores: int = 0


@dataclasses.dataclass(frozen=True)
class Recipe:
    """A picklable description of a metric function: `builder(*args, **kwargs)`.

    `builder` must be importable on the workers (a module-level function).
    """

    builder: Callable[..., Any]
    args: tuple = ()
    kwargs: dict = dataclasses.field(default_factory=dict)

    def pack(self) -> tuple[str, bytes]:
        """(sha256 digest, pickled bytes): what each task carries."""
        blob = pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL)
        return hashlib.sha256(blob).hexdigest(), blob


_CONFIGURED: dict[str, Any] = {}


def local_setup(
    scheduler: str, cpu_devices: int = 1, compile_cache: str | None = None, *, pin: bool = False
) -> WorkerSetup:
    """The worker setup for `--scheduler`: for `local:N` with N no more than the cores
    this process may use (and `pin`), each worker pinned to its own ⌊cores/N⌋ of them.

    A pinned worker's XLA compiles for its own cores (it splits fewer loops over
    threads), so its results agree with an unpinned in-process search to round-off
    (≤ 3e-13 mmHg measured), not bit for bit; `pin=False` keeps bit-identity.
    """
    kind, value = parse_scheduler(scheduler)
    cores_each = 0
    if pin and kind == "local" and hasattr(os, "sched_getaffinity"):
        cores = len(os.sched_getaffinity(0))
        if int(value) <= cores:
            cores_each = cores // int(value)
    return WorkerSetup(compile_cache, cpu_devices=cpu_devices, pin_cores=cores_each)


def pin_worker(setup: WorkerSetup, index: int) -> tuple[int, ...] | None:
    """Pin every thread of this process to worker `index`'s block of `setup.pin_cores`
    cores (of those the process may use); returns them, or None when not pinning.

    Every existing thread is moved (Linux applies an affinity per thread, and the
    worker's task thread, which starts JAX, already exists); threads started later
    inherit it. Must run before JAX's CPU backend starts to size XLA's thread pool.
    """
    if setup.pin_cores <= 0 or not hasattr(os, "sched_setaffinity"):
        return None
    avail = sorted(os.sched_getaffinity(0))
    blocks = max(len(avail) // setup.pin_cores, 1)
    start = (int(index) % blocks) * setup.pin_cores
    mine = set(avail[start:start + setup.pin_cores]) or set(avail)
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setaffinity(tid, mine)
    return tuple(sorted(mine))


def configure_worker(setup: WorkerSetup) -> None:
    """Apply `setup` to this process's JAX (once; later calls only check it)."""
    if _CONFIGURED.get("setup") == setup:
        return
    import jax

    with contextlib.suppress(RuntimeError):  # the backend already runs: keep its devices
        jax.config.update("jax_num_cpu_devices", int(setup.cpu_devices))
    if setup.compile_cache:  # JAX creates it at the first compilation
        jax.config.update("jax_compilation_cache_dir", str(setup.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import cte_jax  # noqa: F401  (float64, as in the driver)

    _CONFIGURED["setup"] = setup


class _Packed:
    """A recipe's bytes, hashed and compared by digest (the lru_cache key)."""

    __slots__ = ("blob", "digest")

    def __init__(self, digest: str, blob: bytes):
        self.digest, self.blob = digest, blob

    def __hash__(self) -> int:
        return hash(self.digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Packed) and other.digest == self.digest


@functools.lru_cache(maxsize=4)
def _program(packed: _Packed, size: int, n_lesions: int) -> tuple[ChunkProgram, float]:
    """The worker's chunk program for a recipe and chunk shape (built once per process)."""
    import jax

    t0 = time.perf_counter()
    recipe: Recipe = pickle.loads(packed.blob)
    fn = recipe.builder(*recipe.args, **recipe.kwargs)
    program = ChunkProgram(fn, size, n_lesions, jax.devices())
    program.compile()
    return program, time.perf_counter() - t0


def run_chunk(
    setup: WorkerSetup, digest: str, blob: bytes, size: int, rows: np.ndarray
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The task: one chunk's outputs and facts (seconds computing, build seconds, pid)."""
    configure_worker(setup)
    misses = _program.cache_info().misses
    program, build_s = _program(_Packed(digest, blob), int(size), int(rows.shape[1]))
    built = _program.cache_info().misses > misses
    out, seconds = program(rows)
    return out, {"compute_s": seconds, "build_s": build_s if built else 0.0,
                 "pid": os.getpid()}


def probe(setup: WorkerSetup) -> dict[str, Any]:
    """The task run first: the worker's JAX platform and device count."""
    configure_worker(setup)
    import jax

    devs = jax.devices()
    return {"platform": devs[0].platform, "n_devices": len(devs), "jax": jax.__version__,
            "pid": os.getpid(), "cores": _CONFIGURED.get("pinned")}  # fmt: skip


try:  # the plugin must be a WorkerPlugin; Dask is optional
    from distributed import WorkerPlugin as _PluginBase
except ImportError:  # pragma: no cover - without Dask nothing here is used
    _PluginBase = object  # type: ignore[assignment,misc]


class JaxSetupPlugin(_PluginBase):  # type: ignore[misc,valid-type]
    """Configures JAX (devices, compilation cache) when a worker starts (every worker,
    also those that join or restart later)."""

    name = "cte-jax-setup"

    def __init__(self, setup: WorkerSetup):
        self.worker_setup = setup

    def setup(self, worker) -> None:
        index = _worker_index(getattr(worker, "name", None))
        if index is not None and "pinned" not in _CONFIGURED:
            _CONFIGURED["pinned"] = pin_worker(self.worker_setup, index)
        configure_worker(self.worker_setup)


def _worker_index(name: Any) -> int | None:
    """A `LocalCluster` worker's number (its name), or None."""
    try:
        return int(name)
    except (TypeError, ValueError):
        return None


def parse_scheduler(text: str) -> tuple[str, int | str]:
    """`"local:N"` → ("local", N); anything else → ("address", text).

    Raises:
        ValueError: for `local:` without a positive worker count.
    """
    if text.startswith("local"):
        rest = text[len("local"):]
        if not rest.startswith(":") or not rest[1:].isdigit() or int(rest[1:]) < 1:
            raise ValueError(f"--scheduler {text}: write local:N with N ≥ 1 worker processes")
        return "local", int(rest[1:])
    if not text.strip():
        raise ValueError("--scheduler: empty address")
    return "address", text


class DaskChunks(ChunkExecutor):
    """Chunks as tasks on a `distributed.Client`.

    Construction registers the worker plugin for `setup` (current and future
    workers) and runs one probe task for the workers' platform and device count;
    [`prepare`][cte_jax.treatment.cluster.DaskChunks.prepare] then gives the recipe
    (and, e.g. once the output directory exists, the final setup).

    Arguments:
        client: A connected client.
        setup: Worker JAX configuration.
        retries: Extra tries of a task that raises (a worker that dies is Dask's
            `allowed-failures`, default 3).
        in_flight: Tasks in flight per worker thread (default 2).
    """

    def __init__(self, client: Any, setup: WorkerSetup, *, retries: int = 2, in_flight: int = 2):
        self.client, self.retries, self.in_flight = client, retries, in_flight
        self._register(setup)
        self.info = client.submit(probe, setup, pure=False).result()
        self.n_devices = int(self.info["n_devices"])
        self.platform = str(self.info["platform"])
        self.tasks: list[dict[str, Any]] = []
        self.digest: str | None = None
        self.blob = b""
        self._run = uuid.uuid4().hex[:8]

    def _register(self, setup: WorkerSetup) -> None:
        self.setup = setup
        self.client.register_plugin(JaxSetupPlugin(setup), name="cte-jax-setup")

    def prepare(self, recipe: Recipe, setup: WorkerSetup | None = None) -> None:
        """The metric function's recipe; a changed `setup` is applied to every worker."""
        if setup is not None and setup != self.setup:
            self._register(setup)
        self.digest, self.blob = recipe.pack()

    def _window(self) -> int:
        try:
            threads = sum(self.client.nthreads().values())
        except Exception:  # pragma: no cover - scheduler momentarily unreachable
            threads = 1
        return max(2, self.in_flight * max(threads, 1))

    def map_chunks(
        self, size: int, blocks: Sequence[tuple[int, np.ndarray]]
    ) -> Iterator[tuple[int, dict[str, np.ndarray] | BaseException, float]]:
        """See [`ChunkExecutor.map_chunks`][cte_jax.treatment.search.ChunkExecutor.map_chunks]."""
        from distributed import as_completed

        if self.digest is None:
            raise RuntimeError("DaskChunks.prepare(recipe) was not called")
        pending = list(blocks)[::-1]
        running: dict[str, tuple[int, float, Any]] = {}
        done = as_completed()

        def fill() -> None:
            limit = self._window()
            while pending and len(running) < limit:
                i, rows = pending.pop()
                fut = self.client.submit(
                    run_chunk, self.setup, self.digest, self.blob, size, np.asarray(rows),
                    key=f"cte-jax-chunk-{i:05d}-{self._run}", pure=False, retries=self.retries,
                )  # fmt: skip
                running[fut.key] = (i, time.perf_counter(), fut)
                done.add(fut)

        try:
            fill()
            for fut in done:
                i, t_sub, _ = running.pop(fut.key)
                try:
                    out, facts = fut.result()
                except Exception as exc:  # every try failed (or the worker died each time)
                    self.tasks.append({"chunk": i, "error": type(exc).__name__})
                    yield i, exc, 0.0
                else:
                    facts = {"chunk": i, "wall_s": time.perf_counter() - t_sub, **facts}
                    self.tasks.append(facts)
                    yield i, out, float(facts["compute_s"])
                fut.release()
                fill()
        finally:  # interrupted, or a failure in the consumer: cancel what is pending
            if running:
                with contextlib.suppress(Exception):
                    self.client.cancel([f for _, _, f in running.values()], force=True)

    def describe(self) -> dict[str, Any]:
        """Scheduler address, worker platform and devices, tasks (failed), workers used;
        seconds computing in all, each worker's start-up (building its chunk program:
        compiling or loading it from the cache) and the median seconds a task spent
        elsewhere than computing (queue, transfer, start-up)."""
        ok = [t for t in self.tasks if "compute_s" in t]
        info: dict[str, Any] = {
            "kind": "dask", "scheduler": self.client.scheduler.address,
            "platform": self.platform, "devices_per_worker": self.n_devices,
            "tasks": len(self.tasks), "tasks_failed": len(self.tasks) - len(ok),
            "workers_used": len({t["pid"] for t in ok}),
        }  # fmt: skip
        if ok:
            info["compute_s"] = float(sum(t["compute_s"] for t in ok))
            info["startup_s"] = [float(t["build_s"]) for t in ok if t["build_s"] > 0]
            info["median_s_outside_compute"] = float(
                np.median([t["wall_s"] - t["compute_s"] for t in ok])
            )
        return info


@contextlib.contextmanager
def open_client(scheduler: str, *, quiet_logs: bool = True) -> Iterator[Any]:
    """A `distributed.Client` for `--scheduler`, closed (with its cluster) on exit.

    `local:N` starts a `LocalCluster` of N worker processes (one thread each, no
    dashboard) for the duration; an address connects to a running scheduler (its
    workers must import the same cte_jax).

    Raises:
        ImportError: when Dask is not installed (`pip install "cte_jax[cluster]"`).
        ValueError: for a malformed `local:N`.
    """
    kind, value = parse_scheduler(scheduler)
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise ImportError(
            "--scheduler needs Dask: pip install 'cte_jax[cluster]' (dask[distributed])"
        ) from exc
    level = logging.ERROR if quiet_logs else logging.WARNING
    with contextlib.ExitStack() as stack:
        if kind == "local":
            cluster = stack.enter_context(LocalCluster(
                n_workers=int(value), processes=True, threads_per_worker=1,
                dashboard_address=None, silence_logs=level,
            ))  # fmt: skip
            client = stack.enter_context(Client(cluster))
        else:
            client = stack.enter_context(Client(str(value)))
        yield client
