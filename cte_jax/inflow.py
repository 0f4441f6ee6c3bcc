"""Inflow waveforms at the network inlet (MPA).

An [`Inflow`][cte_jax.Inflow] is one period of volumetric flow q(t) (ml/s)
sampled uniformly on [0, T): sample k is q(k·T/K). Evaluation is periodic linear
interpolation, pure and jittable; the samples are a differentiable leaf.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


class InflowError(ValueError):
    """An invalid inflow waveform or file."""


class Inflow(eqx.Module):
    """One period of inlet flow, uniformly sampled.

    Attributes:
        samples: q at t_k = k·T/K, k = 0…K−1 (ml/s).
        period: T (s), static.
    """

    samples: Float[Array, " K"]
    period: float = eqx.field(static=True)

    @classmethod
    def from_samples(cls, samples: ArrayLike, period: float) -> Inflow:
        """Build from K samples over [0, T) (the end point T excluded).

        Raises:
            InflowError: for fewer than 4 samples, non-finite values or T ≤ 0.
        """
        q = np.asarray(samples, dtype=np.float64).reshape(-1)
        if q.size < 4:
            raise InflowError(f"an inflow needs at least 4 samples per period, got {q.size}")
        if not np.all(np.isfinite(q)):
            k = int(np.flatnonzero(~np.isfinite(q))[0])
            raise InflowError(f"inflow sample {k} is not finite ({q[k]!r})")
        if not (np.isfinite(period) and period > 0):
            raise InflowError(f"inflow period must be positive, got {period!r} s")
        return cls(samples=jnp.asarray(q), period=float(period))

    @classmethod
    def from_time_series(cls, t: ArrayLike, q: ArrayLike) -> Inflow:
        """Build from (t, q) pairs covering one period, t strictly increasing from 0.

        If the last time equals the period (both ends included, as in the reference
        `QIN.dat`), the end point is dropped; nonuniform times are resampled linearly
        onto the same number of uniform samples.

        Raises:
            InflowError: for unsorted or repeated times, or a series not starting at 0.
        """
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if t.size != q.size:
            raise InflowError(f"{t.size} times for {q.size} flow values")
        if t.size < 5:
            raise InflowError(f"an inflow needs at least 5 (t, q) rows, got {t.size}")
        if not np.all(np.isfinite(t)):
            raise InflowError("inflow times must be finite")
        if np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
            raise InflowError(f"inflow times must increase strictly (row {k}: t = {t[k]!r})")
        if abs(t[0]) > 1e-9 * max(1.0, abs(t[-1])):
            raise InflowError(f"inflow times must start at 0, got t0 = {t[0]!r} s")
        period = float(t[-1] - t[0])
        # Treat the data as [0, T] inclusive: the last row closes the period.
        k = t.size - 1
        grid = np.arange(k) * period / k
        dt = np.diff(t)
        if np.allclose(dt, dt[0], rtol=1e-6, atol=0):
            return cls.from_samples(q[:-1], period)
        return cls.from_samples(np.interp(grid, t, q), period)

    @property
    def n_samples(self) -> int:
        """Number of samples K per period."""
        return int(self.samples.shape[0])

    def __call__(self, t: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """q(t) in ml/s by periodic linear interpolation."""
        k = self.n_samples
        s = (jnp.asarray(t) / self.period) * k
        s = jnp.mod(s, k)
        i0 = jnp.floor(s).astype(jnp.int32)
        w = s - i0
        i1 = jnp.mod(i0 + 1, k)
        i0 = jnp.mod(i0, k)
        return (1.0 - w) * self.samples[i0] + w * self.samples[i1]

    def mean(self) -> Float[Array, ""]:
        """Mean flow over the period, i.e. the cardiac output (ml/s)."""
        return jnp.mean(self.samples)
