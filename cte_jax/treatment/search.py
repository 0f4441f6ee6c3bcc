"""Chunked, resumable, sharded evaluation of a batch of treatments.

[`run_search`][cte_jax.treatment.search.run_search] evaluates a physics model
`metric_fn(w[B, n]) -> {name: [B, ...] array}` on every row of a weight matrix
`[C, n]` (one row per treatment, see [`cte_jax.treatment.combos`][cte_jax.treatment.combos])
and writes one CSV row per treatment. It knows nothing about the physics:

- **chunks**: rows are evaluated `chunk_size` at a time; the chunk shape is static, so
  the batched function is traced and compiled once (ahead of time), the last chunk is
  padded with copies of its last row and the padding is dropped;
- **atomic, resumable output**: each chunk's raw outputs go to
  `out_dir/chunks/chunk_NNNNN.npz` through a temporary file and `os.replace`; a
  restarted search skips chunks already written (a file is trusted only if it records
  the same rows, checked by hash, and the same outputs), so an interrupted and resumed
  search ends with the same `bpa_results.csv` as an uninterrupted one. The CSV itself
  is assembled from the chunk files and written atomically at the end;
- **failures flagged, not fatal**: a member with `status != 0` or any non-finite
  floating-point output is marked `ok = 0`; its floating-point outputs are written as
  NaN, its status kept;
- **scale-out**: each chunk is split over all visible devices (a 1-D
  `jax.sharding.Mesh` with axis `"batch"`, inputs placed with a
  `jax.sharding.NamedSharding`, `jax.shard_map` so every device runs
  `metric_fn` on its own block with no communication); `chunk_size` is rounded up to a
  multiple of the device count. Under `jax.distributed.initialize()` the devices of all
  hosts take part; process 0 writes the files.

- **other machines**: with `executor` (e.g. a Dask cluster,
  [`cte_jax.treatment.cluster`][cte_jax.treatment.cluster]) each chunk is one task run
  elsewhere; this process still writes every chunk file and the CSV, so resume and the
  results are those of the in-process search. A chunk whose task fails on every retry
  is kept as rows with status [`TASK_FAILED`][cte_jax.treatment.search.TASK_FAILED]
  (not written as a chunk file: the next run computes it again).

`metric_fn` must be **member-wise**: output row i depends only on input row i (true of
`jax.vmap` of a per-treatment function). It is called with per-device blocks of
`chunk_size / n_devices` rows.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import os
import re
import sys
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .combos import atomic_write_bytes, combo_header, validate_combos, weights_to_combos

try:  # jax >= 0.7
    from jax import shard_map as _shard_map

    _SHARD_MAP_KW: dict[str, Any] = {"check_vma": False}
except ImportError:  # pragma: no cover - older jax
    from jax.experimental.shard_map import shard_map as _shard_map

    _SHARD_MAP_KW = {"check_rep": False}

__all__ = [
    "CHUNK_DIR",
    "MANIFEST",
    "RESULTS_CSV",
    "STATUS_KEY",
    "TASK_FAILED",
    "ChunkExecutor",
    "ChunkProgram",
    "SearchError",
    "SearchResult",
    "read_results_csv",
    "planned_manifest",
    "resumable",
    "run_search",
]

RESULTS_CSV = "bpa_results.csv"
"""File name of the assembled results (one row per treatment) in `out_dir`."""
MANIFEST = "search.json"
"""File name of the search description in `out_dir` (checked on resume)."""
CHUNK_DIR = "chunks"
"""Sub-directory of `out_dir` holding the per-chunk result files."""
STATUS_KEY = "status"
"""Output of `metric_fn` read as the member's integer status code (0 = success)."""
TASK_FAILED = -1
"""Status of the rows of a chunk whose task failed on every retry (executor runs only):
no result, `ok = 0`, floating-point outputs NaN, other outputs 0."""

_FORMAT = "cte_jax.treatment.search/1"
_AXIS = "batch"
_PREFIX = "m:"  # npz key prefix of a metric array


class SearchError(ValueError):
    """An invalid search request or an output directory that holds another search."""


MetricFn = Callable[[jax.Array], Mapping[str, jax.Array]]


@dataclasses.dataclass(frozen=True)
class SearchResult:
    """Outcome of [`run_search`][cte_jax.treatment.search.run_search].

    Attributes:
        weights: Float array `[C, n]`, the evaluated treatments.
        treatments: Int array `[C, k]` of lesion indices (0-based), or `None` when the
            weights are not 0/1 rows with the same number of treated lesions.
        metrics: Every output of `metric_fn` except the status, `name -> [C, ...]`;
            floating-point outputs of failed members are NaN (integer and boolean
            outputs are kept as computed).
        status: Int array `[C]`, the `status` output (0 where `metric_fn` has none).
        ok: Bool array `[C]`: status 0 and every floating-point output finite.
        path: The results CSV, or `None` for an in-memory search.
        stats: Run statistics: `n_devices`, `chunk_size` (after rounding),
            `n_chunks`, `chunks_computed`, `chunks_resumed`, `n_failed`,
            `compile_s`, `run_s` (seconds evaluating chunks in this call) and
            `treatments_per_s` (rows computed in this call per second of `run_s`).
    """

    weights: np.ndarray
    treatments: np.ndarray | None
    metrics: dict[str, np.ndarray]
    status: np.ndarray
    ok: np.ndarray
    path: Path | None
    stats: dict[str, Any]

    @property
    def failed(self) -> np.ndarray:
        """Row indices of the failed members (`ok` false)."""
        return np.flatnonzero(~self.ok)


class ChunkProgram:
    """`metric_fn` compiled for one chunk shape, sharded over `devices`.

    What one process runs per chunk: the in-process search and every worker of an
    executor use this class, so both compute with the same program.

    Attributes:
        size: Rows per chunk (a multiple of the device count).
        spec: Output structure `[[name, trailing shape, dtype]]`.
    """

    def __init__(
        self, metric_fn: MetricFn, size: int, n_lesions: int, devices: Sequence[jax.Device]
    ):
        n_dev = len(devices)
        if size % n_dev:
            raise SearchError(f"chunk size {size} is not a multiple of {n_dev} devices")
        self.size = size
        self.dtype = jnp.asarray(0.0).dtype
        mesh = Mesh(np.array(list(devices)), (_AXIS,))
        self.sharding = NamedSharding(mesh, PartitionSpec(_AXIS))
        local = size // n_dev

        def checked(x: jax.Array) -> dict[str, jax.Array]:
            out = metric_fn(x)
            _output_spec(out, local)  # static shape checks, before shard_map's own
            return dict(out)

        sharded = _shard_map(
            checked, mesh=mesh, in_specs=PartitionSpec(_AXIS), out_specs=PartitionSpec(_AXIS),
            **_SHARD_MAP_KW,
        )  # fmt: skip
        jitted = jax.jit(sharded, in_shardings=self.sharding, out_shardings=self.sharding)
        self._traced = jitted.trace(
            jax.ShapeDtypeStruct((size, n_lesions), self.dtype, sharding=self.sharding)
        )
        self.spec = _output_spec(self._traced.out_info, size)
        self._compiled: Any = None

    def compile(self) -> None:
        """Compile (once; also done by the first call)."""
        if self._compiled is None:
            self._compiled = self._traced.lower().compile()

    def __call__(self, rows: np.ndarray) -> tuple[dict[str, np.ndarray], float]:
        """Outputs for 1 … `size` weight rows (host arrays) and the seconds it took."""
        self.compile()
        n = len(rows)
        block = np.asarray(rows).astype(self.dtype)  # float64 under cte_jax (x64 enabled)
        if n < self.size:  # pad with copies of the last row; dropped below
            pad = np.repeat(block[-1:], self.size - n, axis=0)
            block = np.concatenate([block, pad])
        t1 = time.perf_counter()
        x = jax.make_array_from_callback(block.shape, self.sharding, lambda idx, v=block: v[idx])
        out = {k: v[:n] for k, v in _fetch(self._compiled(x)).items()}
        return out, time.perf_counter() - t1


def output_spec(metric_fn: MetricFn, size: int, n_devices: int, n_lesions: int) -> list[list[Any]]:
    """The output structure of `metric_fn` for chunks of `size` rows over `n_devices`
    (traced abstractly: nothing is compiled or run)."""
    local = size // n_devices
    dtype = jnp.asarray(0.0).dtype
    info = jax.eval_shape(lambda x: dict(metric_fn(x)),
                          jax.ShapeDtypeStruct((local, n_lesions), dtype))  # fmt: skip
    return _output_spec(info, local)


class ChunkExecutor:
    """Where the chunks of a search run when not in this process (interface).

    Attributes:
        n_devices: Devices each task shards its chunk over (the chunk size is rounded
            to a multiple of it).
    """

    n_devices: int = 1

    def map_chunks(
        self, size: int, blocks: Sequence[tuple[int, np.ndarray]]
    ) -> Iterator[tuple[int, dict[str, np.ndarray] | BaseException, float]]:
        """Evaluate chunks `(index, weight rows)`; yield `(index, outputs, seconds)` in
        any order as they finish, the outputs an exception for a chunk that failed on
        every retry. Closing the iterator cancels what is still pending."""
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable facts for the search statistics."""
        return {}


def _in_process(
    program: ChunkProgram, w: np.ndarray, bounds: list[tuple[int, int]], todo: np.ndarray
) -> Iterator[tuple[int, dict[str, np.ndarray], float]]:
    for i in todo:
        a, b = bounds[i]
        out, seconds = program(w[a:b])
        yield int(i), out, seconds


def _failed_rows(n: int, spec: list[list[Any]]) -> dict[str, np.ndarray]:
    """Outputs of rows with no result: NaN floats, zeros, status TASK_FAILED."""
    out = {}
    for name, shape, dtype in spec:
        a = np.zeros((n, *shape), dtype=np.dtype(dtype))
        if _is_float(dtype):
            a[...] = np.nan
        if name == STATUS_KEY:
            a[...] = TASK_FAILED
        out[name] = a
    if STATUS_KEY not in out:
        out[STATUS_KEY] = np.full(n, TASK_FAILED, dtype=np.int64)
    return out


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _round_chunk(chunk_size: int, n_rows: int, n_devices: int) -> int:
    if isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1:
        raise SearchError(f"chunk_size={chunk_size!r} must be a positive integer")
    size = min(int(chunk_size), n_rows)
    return n_devices * math.ceil(size / n_devices)


def _digest(array: np.ndarray) -> str:
    a = np.ascontiguousarray(array, dtype=np.float64)
    h = hashlib.sha256(repr(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _output_spec(out_info: Any, batch: int) -> list[list[Any]]:
    """Validate `metric_fn`'s output structure; return [[name, trailing shape, dtype]]."""
    if not isinstance(out_info, Mapping) or not out_info:
        raise SearchError(
            "metric_fn must return a non-empty dict of arrays with a leading batch axis, "
            f"got {type(out_info).__name__}"
        )
    spec = []
    for name in sorted(out_info):
        leaf = out_info[name]
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise SearchError(f"metric name {name!r} must be an identifier (letters, digits, _)")
        if not hasattr(leaf, "shape") or len(leaf.shape) == 0 or leaf.shape[0] != batch:
            shape = getattr(leaf, "shape", None)
            raise SearchError(
                f"metric {name!r} has shape {shape}; every output needs the batch axis first "
                f"(expected leading size {batch})"
            )
        dtype = np.dtype(leaf.dtype)
        if dtype.kind == "c":
            raise SearchError(f"metric {name!r} is complex; return real and imaginary parts")
        if name == STATUS_KEY and (dtype.kind not in "iub" or len(leaf.shape) != 1):
            raise SearchError(
                f"{STATUS_KEY!r} must be an integer array [B], got {dtype} {leaf.shape}"
            )
        spec.append([name, list(leaf.shape[1:]), dtype.str])
    return spec


def _is_float(dtype_str: str) -> bool:
    return np.dtype(dtype_str).kind == "f"


def _chunk_name(i: int, n_chunks: int) -> str:
    return f"chunk_{i:0{max(5, len(str(n_chunks - 1)))}d}.npz"


def _write_chunk(path: Path, start: int, stop: int, rows_hash: str, out: dict) -> None:
    buf = io.BytesIO()
    arrays = {_PREFIX + k: np.asarray(v) for k, v in out.items()}
    np.savez(buf, start=np.int64(start), stop=np.int64(stop), rows=np.array(rows_hash), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _read_chunk(
    path: Path, start: int, stop: int, rows_hash: str, spec: list[list[Any]]
) -> dict[str, np.ndarray] | None:
    """A chunk file's outputs, or None when absent, unreadable or not this chunk's."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if (int(z["start"]), int(z["stop"]), str(z["rows"])) != (start, stop, rows_hash):
                raise ValueError("it records other rows")
            out = {}
            for name, shape, dtype in spec:
                a = z[_PREFIX + name]
                if a.shape != (stop - start, *shape) or a.dtype.str != dtype:
                    raise ValueError(f"metric {name!r} has shape {a.shape} and dtype {a.dtype}")
                out[name] = a
            if len(z.files) != 3 + len(spec):
                raise ValueError("it holds other metrics")
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        # A truncated or foreign file is never trusted: the chunk is computed again.
        warnings.warn(f"{path}: unreadable or not this chunk ({exc or type(exc).__name__}); "
                      "recomputing this chunk", stacklevel=3)
        return None
    return out


def planned_manifest(
    weights: np.ndarray,
    *,
    chunk_size: int,
    n_devices: int,
    settings: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The part of a search's `search.json` known before anything is traced.

    Lets a command check cheaply, before building a model, whether an output
    directory holds the same search (a resume) or another one.

    Arguments:
        weights: Treatment weights `[C, n]`.
        chunk_size: Requested chunk size (rounded as `run_search` rounds it).
        n_devices: Number of devices the chunks are split over.
        settings: JSON-serialisable description of everything else that determines
            the results (the physics settings of the metric function); recorded in the
            manifest so that a search with other settings is never resumed from these
            chunks.

    Returns:
        The manifest entries `n_rows`, `n_lesions`, `chunk_size`, `weights_sha256` and
        (when given) `settings`.
    """
    w = np.asarray(weights, dtype=np.float64)
    out: dict[str, Any] = {
        "n_rows": int(w.shape[0]),
        "n_lesions": int(w.shape[1]),
        "chunk_size": _round_chunk(chunk_size, int(w.shape[0]), n_devices),
        "weights_sha256": _digest(w),
    }
    if settings is not None:
        out["settings"] = json.loads(json.dumps(dict(settings)))
    return out


def resumable(out_dir: str | os.PathLike, planned: Mapping[str, Any]) -> list[str] | None:
    """Compare `out_dir/search.json` with a [`planned_manifest`][cte_jax.treatment.search.planned_manifest].

    Returns:
        None when the directory holds no readable manifest, else the keys that differ
        (empty: the same search, safe to resume).
    """
    try:
        old = json.loads((Path(out_dir) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(old, dict) or old.get("format") != _FORMAT:
        return None
    return sorted(k for k in planned if old.get(k) != planned[k])


def _prepare_dir(
    out_dir: Path, manifest: dict, resume: bool, results_name: str, writer: bool
) -> None:
    """Create/check `out_dir`; remove stale temporaries, old results and foreign chunks."""
    chunk_dir = out_dir / CHUNK_DIR
    mpath = out_dir / MANIFEST
    old = None
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except (OSError, ValueError):
            old = None
    if resume and old is not None and old != manifest:
        keys = sorted(k for k in set(old) | set(manifest) if old.get(k) != manifest.get(k))
        raise SearchError(
            f"{out_dir} holds a different search (differs in {', '.join(keys)}); "
            "pass resume=False to overwrite it or choose another out_dir"
        )
    if not writer:
        return
    chunk_dir.mkdir(parents=True, exist_ok=True)
    for d in (out_dir, chunk_dir):
        for tmp in d.glob(".*.tmp-*"):
            with contextlib.suppress(OSError):
                tmp.unlink()
    with contextlib.suppress(FileNotFoundError):
        (out_dir / results_name).unlink()
    if not resume or old is None:
        for f in chunk_dir.glob("chunk_*.npz"):
            f.unlink()
    atomic_write_bytes(mpath, (json.dumps(manifest, indent=2) + "\n").encode())


def _fetch(out: Any) -> dict[str, np.ndarray]:
    """Copy a (possibly multi-host) sharded output pytree to host numpy arrays."""
    leaves = jax.tree_util.tree_leaves(out)
    if all(x.is_fully_addressable for x in leaves):
        return {k: np.asarray(v) for k, v in out.items()}
    from jax.experimental import multihost_utils

    return {k: np.asarray(v) for k, v in multihost_utils.process_allgather(out, tiled=True).items()}


def _failure_mask(
    out: Mapping[str, np.ndarray], spec: list[list[Any]]
) -> tuple[np.ndarray, np.ndarray]:
    n = len(next(iter(out.values())))
    status = out[STATUS_KEY].astype(np.int64) if STATUS_KEY in out else np.zeros(n, dtype=np.int64)
    ok = status == 0
    for name, _, dtype in spec:
        if _is_float(dtype):
            ok &= np.isfinite(out[name].reshape(n, -1)).all(axis=1)
    return status, ok


def run_search(
    metric_fn: MetricFn,
    weights: np.ndarray,
    *,
    chunk_size: int,
    out_dir: str | os.PathLike | None,
    resume: bool = True,
    progress: bool = True,
    devices: Sequence[jax.Device] | None = None,
    treatments: np.ndarray | None = None,
    results_name: str = RESULTS_CSV,
    settings: Mapping[str, Any] | None = None,
    on_chunk: Callable[..., None] | None = None,
    executor: ChunkExecutor | None = None,
    index_column: str = "treatment",
    progress_label: str = "BPA search",
) -> SearchResult:
    """Evaluate `metric_fn` on every treatment, in resumable chunks, over all devices.

    Arguments:
        metric_fn: Pure, jittable, member-wise function `w[B, n] -> {name: [B, ...]}`
            (e.g. mean and systolic MPA pressure in mmHg, reflection coefficients,
            KL divergence, FFR per lesion `[B, n]`, a `status` int code with 0 =
            success, a `converged` flag). It is traced once, with `B = chunk_size /
            n_devices`. Output names must be identifiers.
        weights: Float array `[C, n]` of treatment weights in [0, 1] (see
            [`combination_weights`][cte_jax.treatment.combos.combination_weights]).
        chunk_size: Rows evaluated at once over all devices (size it to memory:
            each device holds `chunk_size / n_devices` members). Clipped to `C` and
            rounded up to a multiple of the device count. Static: changing it needs a
            fresh `out_dir` (or `resume=False`).
        out_dir: Directory for `search.json`, `chunks/` and the results CSV; `None`
            keeps everything in memory (no files, no resume).
        resume: Reuse chunk files of the same search already in `out_dir`; if false,
            start over (existing chunk files and results are removed).
        progress: Show a tqdm progress bar (treatments/s) when stderr is a terminal.
        devices: Devices to shard the batch over (default `jax.devices()`: every
            device of every process).
        treatments: Int array `[C, k]` of lesion indices written as the CSV's
            `lesion_1 … lesion_k` columns (default: recovered from 0/1 weights; for
            fractional weights the CSV gets `w_0 … w_{n−1}` columns instead).
        results_name: File name of the results CSV in `out_dir`.
        settings: JSON-serialisable description of the physics behind `metric_fn`
            (time step, periods, scenario, …), stored in `search.json`: a resume with
            other settings is refused like one with other weights.
        on_chunk: Progress callback `f(rows_done, note)` (instead of the tqdm bar):
            called once before the first chunk with the rows already on disk, then
            after every chunk computed, `note` naming the failures so far.
        executor: Runs the chunks elsewhere (a
            [`ChunkExecutor`][cte_jax.treatment.search.ChunkExecutor], e.g.
            [`DaskChunks`][cte_jax.treatment.cluster.DaskChunks]); `metric_fn` is then
            only traced here, for its output shapes (the executor builds its own copy),
            `devices` is ignored and the chunk size is rounded to the executor's
            `n_devices`. Chunk files and the CSV are still written here. A chunk the
            executor reports failed gets status `TASK_FAILED` in every row and is
            listed in `stats["chunks_failed"]`.
        index_column: Name of the CSV's first column, the row index (`"treatment"`
            for a BPA search; e.g. `"sample"` for the rows of a sampling design,
            [`cte_jax.gsa`][cte_jax.gsa]).
        progress_label: Label of the tqdm progress bar.

    Returns:
        A [`SearchResult`][cte_jax.treatment.search.SearchResult]. The CSV has the
        columns `treatment` (row index; `index_column`), the lesion (or weight) columns, `ok` (1/0),
        `status`, then every other output in name order; an output `[C, m]` becomes
        `name_0 … name_{m−1}` (0-based, e.g. `ffr_j` for lesion j).

    Raises:
        SearchError: for bad weights or `chunk_size`, outputs without a leading batch
            axis, or an `out_dir` that holds a different search while `resume` is true.
        Exception: whatever `metric_fn` raises; chunks finished before are kept.
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", index_column):
        raise SearchError(f"index_column {index_column!r} must be an identifier")
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[0] == 0 or w.shape[1] == 0:
        raise SearchError(f"weights must be a non-empty 2-D array [C, n], got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any((w < 0) | (w > 1)):
        raise SearchError("weights must be finite and lie in [0, 1]")
    n_rows, n_lesions = w.shape
    if treatments is None:
        treatments = weights_to_combos(w)
    else:
        treatments = validate_combos(treatments, n_lesions)
        if treatments.shape[0] != n_rows:
            raise SearchError(f"{treatments.shape[0]} treatments for {n_rows} weight rows")
    if executor is not None:
        if jax.process_count() > 1:
            raise SearchError("an executor and jax.distributed cannot be combined")
        n_dev = int(executor.n_devices)
        size = _round_chunk(chunk_size, n_rows, n_dev)
        spec = output_spec(metric_fn, size, n_dev, n_lesions)
        program = None
    else:
        devices = list(jax.devices() if devices is None else devices)
        if not devices:
            raise SearchError("no devices to run on")
        n_dev = len(devices)
        size = _round_chunk(chunk_size, n_rows, n_dev)
        program = ChunkProgram(metric_fn, size, n_lesions, devices)
        spec = program.spec
    n_chunks = math.ceil(n_rows / size)

    bounds = [(i * size, min((i + 1) * size, n_rows)) for i in range(n_chunks)]
    hashes = [_digest(w[a:b]) for a, b in bounds]
    writer = jax.process_index() == 0
    out_path = None if out_dir is None else Path(out_dir)
    chunk_paths: list[Path | None] = [None] * n_chunks
    results: list[dict[str, np.ndarray] | None] = [None] * n_chunks
    if out_path is not None:
        manifest = {
            "format": _FORMAT,
            **planned_manifest(w, chunk_size=size, n_devices=n_dev, settings=settings),
            "n_chunks": n_chunks,
            "outputs": spec,
        }
        _prepare_dir(out_path, manifest, resume, results_name, writer)
        chunk_paths = [out_path / CHUNK_DIR / _chunk_name(i, n_chunks) for i in range(n_chunks)]
        if resume:
            for i, (a, b) in enumerate(bounds):
                results[i] = _read_chunk(chunk_paths[i], a, b, hashes[i], spec)
    todo = np.array([r is None for r in results])
    if jax.process_count() > 1:  # every process must run the same collective chunks
        from jax.experimental import multihost_utils

        todo = np.asarray(multihost_utils.broadcast_one_to_all(todo)).astype(bool)
        results = [None if t else r for t, r in zip(todo, results)]

    compile_s = run_s = task_s = 0.0
    n_computed = n_failed = 0
    failed_chunks: list[dict[str, Any]] = []
    if todo.any():
        done_rows = sum(b - a for (a, b), t in zip(bounds, todo) if not t)
        if program is not None:
            t0 = time.perf_counter()
            program.compile()
            compile_s = time.perf_counter() - t0
        bar = _progress_bar(progress and writer and on_chunk is None, n_rows, done_rows,
                            progress_label, index_column)
        if on_chunk is not None and writer:
            on_chunk(done_rows)
        if program is not None:
            outcomes = _in_process(program, w, bounds, np.flatnonzero(todo))
        else:
            outcomes = executor.map_chunks(
                size, [(int(i), w[bounds[i][0] : bounds[i][1]]) for i in np.flatnonzero(todo)]
            )
        t_loop = time.perf_counter()
        try:
            for i, out, seconds in outcomes:
                a, b = bounds[i]
                if isinstance(out, BaseException):  # no result: rows kept, not written
                    failed_chunks.append({"chunk": int(i), "rows": [a, b],
                                          "error": _one_line(out)})  # fmt: skip
                    out = _failed_rows(b - a, spec)
                else:
                    task_s += seconds
                    n_computed += b - a
                    if writer and chunk_paths[i] is not None:
                        _write_chunk(chunk_paths[i], a, b, hashes[i], out)
                results[i] = out
                n_failed += int((~_failure_mask(out, spec)[1]).sum())
                done_rows += b - a
                if bar is not None:
                    bar.update(b - a)
                    bar.set_postfix(failed=n_failed, refresh=False)
                if on_chunk is not None and writer:
                    on_chunk(done_rows, f"{n_failed} failed" if n_failed else "")
        finally:
            close = getattr(outcomes, "close", None)
            if close is not None:
                close()
            if bar is not None:
                bar.close()
        # in process: seconds computing; elsewhere: wall time of the search (the tasks'
        # own seconds are `task_s`)
        run_s = task_s if program is not None else time.perf_counter() - t_loop

    if jax.process_count() > 1 and out_path is not None:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("cte_jax.treatment.search: chunks written")
    for i, (a, b) in enumerate(bounds):  # chunks another process found done
        if results[i] is None and chunk_paths[i] is not None:
            results[i] = _read_chunk(chunk_paths[i], a, b, hashes[i], spec)
        if results[i] is None:
            raise SearchError(f"chunk {i} (rows {a}:{b}) is neither computed nor on disk")
    raw = {name: np.concatenate([r[name] for r in results]) for name, _, _ in spec}  # type: ignore[index]
    status, ok = _failure_mask(raw, spec)
    metrics = {}
    for name, _, dt in spec:
        if name == STATUS_KEY:
            continue
        a = raw[name]
        if _is_float(dt):
            a = a.copy()
            a[~ok] = np.nan
        metrics[name] = a
    csv_path = None
    if out_path is not None:
        csv_path = out_path / results_name
        if writer:
            atomic_write_bytes(csv_path, _results_csv(w, treatments, metrics, status, ok,
                                                      index_column).encode())
    stats = {
        "n_devices": n_dev,
        "chunk_size": size,
        "n_chunks": n_chunks,
        "chunks_computed": int(todo.sum()),
        "chunks_resumed": int(n_chunks - todo.sum()),
        "n_failed": int((~ok).sum()),
        "compile_s": compile_s,
        "run_s": run_s,
        "treatments_per_s": n_computed / run_s if run_s > 0 else float("nan"),
    }
    if executor is not None:
        stats["task_s"] = task_s
        stats["executor"] = executor.describe()
        stats["chunks_failed"] = failed_chunks
    return SearchResult(w, treatments, metrics, status, ok, csv_path, stats)


def _progress_bar(
    enabled: bool, total: int, initial: int, label: str = "BPA search", unit: str = "treatment"
) -> Any:
    if not enabled:
        return None
    from tqdm.auto import tqdm

    # disable=None: shown only when stderr is a terminal
    return tqdm(
        total=total, initial=initial, unit=f" {unit}s", desc=label, disable=None,
        file=sys.stderr, dynamic_ncols=True,
    )  # fmt: skip


def _columns(name: str, trailing: tuple[int, ...]) -> list[str]:
    if not trailing:
        return [name]
    return [name + "_" + "_".join(map(str, idx)) for idx in np.ndindex(*trailing)]


def _fmt(x: Any) -> str:
    if isinstance(x, np.bool_ | bool):
        return str(int(x))
    if isinstance(x, np.integer | int):
        return str(int(x))
    return repr(float(x))


def _results_csv(
    w: np.ndarray,
    treatments: np.ndarray | None,
    metrics: dict[str, np.ndarray],
    status: np.ndarray,
    ok: np.ndarray,
    index_column: str = "treatment",
) -> str:
    n_rows = w.shape[0]
    header = [index_column]
    blocks: list[np.ndarray] = []
    if treatments is not None:
        header += combo_header(treatments.shape[1])
        blocks.append(treatments.astype(object))
    else:
        header += [f"w_{j}" for j in range(w.shape[1])]
        blocks.append(w.astype(object))
    header += ["ok", STATUS_KEY]
    blocks += [ok.reshape(-1, 1).astype(object), status.reshape(-1, 1).astype(object)]
    for name, a in metrics.items():
        header += _columns(name, a.shape[1:])
        blocks.append(a.reshape(n_rows, -1).astype(object))
    lines = [",".join(header)]
    table = np.concatenate(blocks, axis=1)
    for r in range(n_rows):
        lines.append(",".join([str(r), *map(_fmt, table[r])]))
    return "\n".join(lines) + "\n"


def read_results_csv(
    path: str | os.PathLike, index_column: str = "treatment"
) -> dict[str, np.ndarray]:
    """Read a results CSV written by [`run_search`][cte_jax.treatment.search.run_search].

    Arguments:
        path: The CSV file.
        index_column: Name of its row-index column (`run_search`'s `index_column`).

    Returns:
        `column name -> [C]` array: `treatment` (`index_column`), `lesion_*`, `ok` and `status` as int64
        (`ok` as bool), every other column as float64 (NaN for failed members).

    Raises:
        SearchError: for a missing file, a missing index/`ok`/`status` column, a
            row of the wrong width or a non-numeric entry (naming the line).
    """
    p = Path(path)
    try:
        lines = [ln for ln in p.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise SearchError(f"{p}: cannot read ({exc.strerror or exc})") from None
    if not lines:
        raise SearchError(f"{p}: empty results file")
    header = lines[0].split(",")
    for col in (index_column, "ok", STATUS_KEY):
        if col not in header:
            raise SearchError(f"{p}:1: missing column {col!r}")
    values = np.empty((len(lines) - 1, len(header)), dtype=np.float64)
    for i, line in enumerate(lines[1:]):
        tokens = line.split(",")
        if len(tokens) != len(header):
            raise SearchError(f"{p}:{i + 2}: expected {len(header)} columns, found {len(tokens)}")
        try:
            values[i] = [float(t) for t in tokens]
        except ValueError:
            raise SearchError(f"{p}:{i + 2}: non-numeric entry") from None
    out: dict[str, np.ndarray] = {}
    for j, col in enumerate(header):
        if col in (index_column, STATUS_KEY) or col.startswith("lesion_"):
            out[col] = values[:, j].astype(np.int64)
        elif col == "ok":
            out[col] = values[:, j] != 0
        else:
            out[col] = values[:, j]
    return out
