"""The counted, cached, jitted objective every selection method calls (module docstring of
[`cte_jax.treatment.select`][cte_jax.treatment.select], "Counting simulations")."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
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


class _Oracle:
    """Counts and caches every evaluation of the objective."""

    def __init__(
        self,
        objective: Callable,
        n: int,
        *,
        args: Any,
        batch: bool,
        max_evaluations: int | None,
        progress: Callable[[int, int, float], None] | None = None,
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
        self._charge(1)
        self.n_grad += 1
        f, g = _jit_value_and_grad(self.objective, jnp.asarray(w, dtype=jnp.float64), self.args)
        f = float(f)
        g = np.asarray(g, dtype=np.float64)
        f = f if np.isfinite(f) else math.inf
        if not np.all(np.isfinite(g)):
            g = np.where(np.isfinite(g), g, 0.0)
            f = math.inf
        self._values[key] = f
        self._grads[key] = g
        self._report()
        return f, g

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
            if self.batch:
                vals = np.asarray(_jit_batch(self.objective, batch, self.args), dtype=np.float64)
            else:
                vals = np.array([float(_jit_value(self.objective, b, self.args)) for b in batch])
            for (key, idx), v in zip(unique.items(), vals):
                v = float(v) if np.isfinite(v) else math.inf
                self._values[key] = v
                out[idx] = v
            self._report()
        return out
