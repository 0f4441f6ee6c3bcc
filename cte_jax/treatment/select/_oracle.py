"""The counted, cached, jitted objective every selection method calls (module docstring of
[`cte_jax.treatment.select`][cte_jax.treatment.select], "Counting simulations")."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array

from ._common import _BudgetExhausted

_NO_ARGS = object()


@eqx.filter_jit
def _jit_value(objective: Callable, w: Array, args: Any) -> Array:
    return _call(objective, w, args)


@eqx.filter_jit
def _jit_value_and_grad(objective: Callable, w: Array, args: Any) -> tuple[Array, Array]:
    return jax.value_and_grad(lambda v: _call(objective, v, args))(w)


@eqx.filter_jit
def _jit_batch(objective: Callable, W: Array, args: Any) -> Array:
    return jax.vmap(lambda v: _call(objective, v, args))(W)


def _call(objective: Callable, w: Array, args: Any) -> Array:
    return objective(w) if args is _NO_ARGS else objective(w, args)


class _Sharded:
    """The objective (or its value and gradient) over `width` devices at once: one
    member per device (`shard_map`), the case data replicated once. A single
    evaluation is padded with a copy (the other devices' idle time), so every call
    uses one compiled program whatever the number of rows."""

    def __init__(self, objective: Callable, args: Any, devices: Sequence[Any], grad: bool):
        from ..search import _SHARD_MAP_KW, _shard_map

        self.width = len(devices)
        mesh = Mesh(np.array(list(devices)), ("member",))
        self.rows = NamedSharding(mesh, PartitionSpec("member"))
        dyn, static = eqx.partition(args, eqx.is_array)
        self.dyn = jax.device_put(dyn, NamedSharding(mesh, PartitionSpec()))

        def local(w, d):
            a = eqx.combine(d, static)
            f = (lambda v: jax.value_and_grad(lambda u: _call(objective, u, a))(v)) if grad \
                else (lambda v: _call(objective, v, a))
            return jax.vmap(f)(w)

        self.fn = jax.jit(_shard_map(
            local, mesh=mesh, in_specs=(PartitionSpec("member"), PartitionSpec()),
            out_specs=PartitionSpec("member"), **_SHARD_MAP_KW))  # fmt: skip

    def __call__(self, rows: np.ndarray) -> Any:
        """Outputs for 1 … `width` rows (host arrays, the padding dropped)."""
        m = len(rows)
        block = np.concatenate([rows, np.repeat(rows[-1:], self.width - m, axis=0)])
        out = self.fn(jax.device_put(block, self.rows), self.dyn)
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[:m], out)


class _Oracle:
    """Counts and caches every evaluation of the objective.

    With `devices` (more than one), evaluations that are independent of each other
    (a batch of candidate sets, the k value-and-gradients of a swap round) run
    `len(devices)` at a time, one per device (a CPU split into one JAX device per core
    runs one simulation per core; a single simulation uses one).
    """

    def __init__(
        self,
        objective: Callable,
        n: int,
        *,
        args: Any,
        batch: bool,
        max_evaluations: int | None,
        progress: Callable[[int, int, float], None] | None = None,
        devices: Sequence[Any] | None = None,
    ) -> None:
        self.n = n
        self.progress = progress
        self.objective = objective
        self.args = args
        self.batch = batch
        self.max_evaluations = max_evaluations
        self.n_obj = 0
        self.n_grad = 0
        self.truncated = False
        self._values: dict[bytes, float] = {}
        self._grads: dict[bytes, np.ndarray] = {}
        self.devices = list(devices) if devices is not None and len(devices) > 1 else None
        self._programs: dict[bool, _Sharded] = {}

    @property
    def width(self) -> int:
        """Evaluations run at once (the number of devices; 1 without `devices`)."""
        return len(self.devices) if self.devices else 1

    def _sharded(self, grad: bool) -> _Sharded:
        if grad not in self._programs:
            self._programs[grad] = _Sharded(self.objective, self.args, self.devices, grad)
        return self._programs[grad]

    @staticmethod
    def _key(w: np.ndarray) -> bytes:
        return np.round(np.asarray(w, dtype=np.float64), 12).tobytes()

    def remaining(self) -> float:
        if self.max_evaluations is None:
            return math.inf
        return self.max_evaluations - self.n_obj

    def afford(self, m: int) -> bool:
        """Whether m more forward passes fit the budget (marks truncation if not)."""
        if m > self.remaining():
            self.truncated = True
            return False
        return True

    def _charge(self, m: int) -> None:
        if m > self.remaining():
            self.truncated = True
            raise _BudgetExhausted(f"max_evaluations={self.max_evaluations} reached")
        self.n_obj += m

    def evaluated(self) -> list[tuple[np.ndarray, float]]:
        return [(np.frombuffer(key, dtype=np.float64).copy(), v) for key, v in self._values.items()]

    def known(self, w: np.ndarray) -> float | None:
        return self._values.get(self._key(w))

    def value_and_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        key = self._key(w)
        if key in self._grads:
            return self._values[key], self._grads[key]
        if self.devices:
            self.values_and_grads(np.asarray(w, dtype=np.float64)[None])
            return self._values[key], self._grads[key]
        self._charge(1)
        self.n_grad += 1
        f, g = _jit_value_and_grad(self.objective, jnp.asarray(w, dtype=jnp.float64), self.args)
        self._store_grad(key, f, g)
        self._report()
        return self._values[key], self._grads[key]

    def _store_grad(self, key: bytes, f: Any, g: Any) -> None:
        f = float(f)
        g = np.asarray(g, dtype=np.float64)
        f = f if np.isfinite(f) else math.inf
        if not np.all(np.isfinite(g)):
            g = np.where(np.isfinite(g), g, 0.0)
            f = math.inf
        self._values[key] = f
        self._grads[key] = g

    def values_and_grads(self, ws: np.ndarray) -> None:
        """Value and gradient at every row not known yet (cached; read them with
        `value_and_grad`), `width` rows at a time with `devices`, else one by one."""
        ws = np.atleast_2d(np.asarray(ws, dtype=np.float64))
        todo: dict[bytes, np.ndarray] = {}
        for w in ws:
            key = self._key(w)
            if key not in self._grads:
                todo.setdefault(key, w)
        if not todo:
            return
        if not self.devices:
            for w in todo.values():
                self.value_and_grad(w)
            return
        self._charge(len(todo))
        self.n_grad += len(todo)
        keys, rows = list(todo), np.stack(list(todo.values()))
        prog = self._sharded(True)
        for i in range(0, len(rows), prog.width):
            f, g = prog(rows[i : i + prog.width])
            for key, fi, gi in zip(keys[i : i + prog.width], f, g):
                self._store_grad(key, fi, gi)
        self._report()

    def _report(self) -> None:
        """Host-side progress: evaluations so far, of which gradients, best value."""
        if self.progress is not None:
            best = min(self._values.values(), default=math.inf)
            self.progress(self.n_obj, self.n_grad, best)

    def values(self, ws: np.ndarray) -> np.ndarray:
        ws = np.atleast_2d(np.asarray(ws, dtype=np.float64))
        out = np.empty(len(ws))
        todo = []
        for i, w in enumerate(ws):
            v = self.known(w)
            if v is None:
                todo.append(i)
            else:
                out[i] = v
        # Duplicates inside one batch are simulated once.
        unique: dict[bytes, list[int]] = {}
        for i in todo:
            unique.setdefault(self._key(ws[i]), []).append(i)
        if unique:
            first = [idx[0] for idx in unique.values()]
            self._charge(len(first))
            batch = jnp.asarray(ws[first])
            if self.devices:
                prog = self._sharded(False)
                vals = np.concatenate([prog(ws[first[i : i + prog.width]])
                                       for i in range(0, len(first), prog.width)])
            elif self.batch:
                vals = np.asarray(_jit_batch(self.objective, batch, self.args), dtype=np.float64)
            else:
                vals = np.array([float(_jit_value(self.objective, b, self.args)) for b in batch])
            for (key, idx), v in zip(unique.items(), vals):
                v = float(v) if np.isfinite(v) else math.inf
                self._values[key] = v
                out[idx] = v
            self._report()
        return out
