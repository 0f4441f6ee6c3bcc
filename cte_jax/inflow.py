"""Inflow waveforms at the network inlet (MPA).

An [`Inflow`][cte_jax.Inflow] is one period of volumetric flow q(t) (ml/s)
sampled uniformly on [0, T): sample k is q(k·T/K). Evaluation is periodic linear
interpolation, pure and jittable; the samples are a differentiable leaf.

Two ways to get one without writing samples by hand:
[`parametric_inflow`][cte_jax.inflow.parametric_inflow], a smooth physiological
right-ventricular ejection waveform with a prescribed cardiac output, and
[`read_inflow`][cte_jax.inflow.read_inflow], which reads a one- or two-column text
file such as the reference `QIN.dat`.
"""

from __future__ import annotations

import os
import re

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._host import device_array
from .units import PERIOD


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
        return cls(samples=device_array(q), period=float(period))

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

    def resample(self, n_samples: int) -> Inflow:
        """The same waveform on `n_samples` uniform samples by a periodic cubic spline.

        The solver interpolates the samples linearly between steps; for a coarsely
        sampled smooth waveform (e.g. 100 samples per beat, 11 ms apart) the linear
        interpolant cuts the systolic peak and shifts the upstroke by a fraction of a
        sample. Resampling once with a C² periodic spline through the given samples
        removes that O(Δt_s²) error; the given samples are kept exactly when
        `n_samples` is a multiple of their number. Host-side (not traced).

        Raises:
            InflowError: for `n_samples` < 4.
        """
        from scipy.interpolate import CubicSpline

        n = int(n_samples)
        if n < 4:
            raise InflowError(f"an inflow needs at least 4 samples per period, got {n}")
        q = np.asarray(self.samples, dtype=np.float64)
        k = q.size
        t = np.arange(k + 1) * self.period / k
        spline = CubicSpline(t, np.append(q, q[0]), bc_type="periodic")
        return Inflow.from_samples(spline(np.arange(n) * self.period / n), self.period)


DEFAULT_CARDIAC_OUTPUT: float = 90.0
"""Default mean flow of [`parametric_inflow`][cte_jax.inflow.parametric_inflow]:
90 ml/s = 5.4 l/min, a resting adult cardiac output (stroke volume 76.5 ml at 70.6 beats/min,
T = 0.85 s)."""

NOTCH_FRACTION: float = 0.1
"""Duration of the post-ejection backflow lobe of
[`parametric_inflow`][cte_jax.inflow.parametric_inflow], as a fraction of the period."""

_UPSTROKE_POWER = 1.5  # a in s^a (1 − s)^b
_DECAY_POWER = 2.0  # b


def _number(name: str, value: object) -> float:
    """`value` as a float, or ValueError naming `name` if it is not a real number."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    return float(value)


def parametric_inflow(
    *,
    period: float = PERIOD,
    cardiac_output: float = DEFAULT_CARDIAC_OUTPUT,
    ejection_fraction: float = 0.35,
    n_samples: int = 16384,
    backflow: float = 0.05,
) -> Inflow:
    r"""A smooth, physiological right-ventricular ejection waveform at the MPA inlet.

    With the ejection time $T_e$ = `ejection_fraction`·T, the backflow time
    $T_b$ = [`NOTCH_FRACTION`][cte_jax.inflow.NOTCH_FRACTION]·T,
    $s = t/T_e$ and $u = (t - T_e)/T_b$:

    $$ q(t) = A \begin{cases}
        s^{3/2} (1 - s)^2 / f_{max} & 0 \le t < T_e \quad\text{(ejection)} \\
        -b \sin^2(\pi u) & T_e \le t < T_e + T_b \quad\text{(backflow, dicrotic notch)} \\
        0 & \text{otherwise (diastole)}
    \end{cases} $$

    $f_{max}$ is the maximum of $s^{3/2}(1-s)^2$ (at $s = 3/7$), so the forward peak,
    at 3/7 of ejection (a fast upstroke, a rounded peak), is $A$; the backflow
    minimum, $T_b/2$ after the end of ejection, is $-bA$. Value and slope are
    continuous everywhere, across the period too (q is C¹; q = q' = 0 at t = 0, T_e
    and T_e + T_b). The amplitude $A$ makes the mean of the samples — exactly the
    mean of the periodic linear interpolant that [`Inflow`][cte_jax.Inflow]
    evaluates — equal to `cardiac_output`. With the defaults: stroke volume
    76.5 ml, peak ≈ 470 ml/s at t ≈ 0.13 s, minimum ≈ −23 ml/s at t ≈ 0.34 s.

    Arguments:
        period: Cardiac period T (s).
        cardiac_output: Mean flow over the period (ml/s); default 90 ml/s = 5.4 l/min.
        ejection_fraction: Fraction of the period spent ejecting, T_e/T
            (dimensionless, in [0.05, 1 − NOTCH_FRACTION]). This is the systolic
            ejection *time* fraction, not the ventricular ejection fraction SV/EDV.
        n_samples: Samples per period K (≥ 16, with at least 8 in ejection).
        backflow: Peak backflow as a fraction of the peak forward flow
            (dimensionless, in [0, 0.5)); 0 gives no backflow.

    Returns:
        An [`Inflow`][cte_jax.Inflow] of `n_samples` samples on [0, T) (ml/s).

    Raises:
        ValueError: naming the argument, for a non-numeric value, a non-positive or
            non-finite period or cardiac output, an ejection fraction outside
            [0.05, 0.9], a backflow outside [0, 0.5), or too few samples.
    """
    t_period = _number("period", period)
    if not (np.isfinite(t_period) and t_period > 0.0):
        raise ValueError(f"period must be positive and finite, got {period!r} s")
    q_mean = _number("cardiac_output", cardiac_output)
    if not (np.isfinite(q_mean) and q_mean > 0.0):
        raise ValueError(f"cardiac_output must be positive and finite, got {cardiac_output!r} ml/s")
    ef = _number("ejection_fraction", ejection_fraction)
    if not (0.05 <= ef <= 1.0 - NOTCH_FRACTION):
        raise ValueError(
            f"ejection_fraction must lie in [0.05, {1.0 - NOTCH_FRACTION:g}] (a fraction of "
            f"the period), got {ejection_fraction!r}"
        )
    b = _number("backflow", backflow)
    if not (0.0 <= b < 0.5):
        raise ValueError(
            f"backflow must lie in [0, 0.5) (peak backflow / peak forward flow), got {backflow!r}"
        )
    if isinstance(n_samples, bool) or not isinstance(n_samples, int | np.integer):
        raise ValueError(f"n_samples must be an integer, got {n_samples!r}")
    k = int(n_samples)
    if k < 16 or ef * k < 8:
        raise ValueError(
            "n_samples must be ≥ 16 with at least 8 samples in ejection "
            f"(ejection_fraction·n_samples ≥ 8), got n_samples={n_samples!r}"
        )
    x = np.arange(k) / k  # t / T
    a_pow, b_pow = _UPSTROKE_POWER, _DECAY_POWER
    s_peak = a_pow / (a_pow + b_pow)
    f_max = s_peak**a_pow * (1.0 - s_peak) ** b_pow
    s = np.clip(x / ef, 0.0, 1.0)
    forward = s**a_pow * (1.0 - s) ** b_pow / f_max
    u = (x - ef) / NOTCH_FRACTION
    notch = np.where((u > 0.0) & (u < 1.0), np.sin(np.pi * np.clip(u, 0.0, 1.0)) ** 2, 0.0)
    shape = forward - b * notch
    q = shape * (q_mean / np.mean(shape))
    return Inflow.from_samples(q, t_period)


_DELIMITED = re.compile(r"[,;]")
_SPLIT = re.compile(r"\s*[,;]\s*")


def read_inflow(
    path: str | os.PathLike, period: float | None = None, *, endpoint: bool = True
) -> Inflow:
    """Read one period of inflow from a text file.

    Format: one data row per line; values separated by whitespace, or by commas or
    semicolons (then an empty field is an error); `#` starts a comment; blank lines
    are skipped.

    - **Two columns** `t q` (t in s, q in ml/s; t strictly increasing from 0). If
      `period` is None the last row closes the period (T = last t, both ends
      included, the last row dropped). If `period` is given and the last t equals
      it, the same; if the last t is smaller the file is taken to exclude the end
      point and the period closes on the first row. Nonuniform times are resampled
      linearly ([`Inflow.from_time_series`][cte_jax.inflow.Inflow.from_time_series]).
    - **One column** `q` (ml/s) sampled uniformly over one period. The file carries
      no time, so `period` is required. With `endpoint=True` (the default, as in the
      reference `QIN.dat`: 16385 values on [0, 0.85] s) the values span [0, T] with
      both ends included and the last one is dropped; with `endpoint=False` they are
      K samples on [0, T).

    Arguments:
        path: The text file.
        period: Period T (s); required for a one-column file.
        endpoint: One-column files only: whether the last value is at t = T.

    Returns:
        An [`Inflow`][cte_jax.Inflow] (ml/s).

    Raises:
        InflowError: naming the file (and line where there is one), for a missing or
            unreadable file, no data rows, a non-numeric or non-finite value, rows of
            different lengths, more than two columns, times not starting at 0 or not
            strictly increasing, a last time beyond `period`, a one-column file without
            `period`, or too few samples.
    """
    name = os.fspath(path)
    if period is not None:
        if isinstance(period, bool) or not isinstance(
            period, int | float | np.integer | np.floating
        ):
            raise InflowError(f"{name}: period must be a number of seconds, got {period!r}")
        if not (np.isfinite(period) and period > 0):
            raise InflowError(f"{name}: period must be positive and finite, got {period!r} s")
    try:
        with open(name, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise InflowError(f"{name}: inflow file not found") from None
    except OSError as err:
        raise InflowError(f"{name}: cannot read inflow file ({err.strerror or err})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InflowError(f"{name}: not a text file (not valid UTF-8)") from None
    rows: list[list[float]] = []
    lines: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = _SPLIT.split(line) if _DELIMITED.search(line) else line.split()
        values = []
        for tok in tokens:
            if not tok:
                raise InflowError(f"{name}:{lineno}: empty field")
            try:
                val = float(tok)
            except ValueError:
                raise InflowError(f"{name}:{lineno}: non-numeric value {tok!r}") from None
            if not np.isfinite(val):
                raise InflowError(f"{name}:{lineno}: non-finite value {tok!r}")
            values.append(val)
        if len(values) > 2:
            raise InflowError(
                f"{name}:{lineno}: {len(values)} columns; an inflow file has one (q) or two (t q)"
            )
        if rows and len(values) != len(rows[0]):
            raise InflowError(
                f"{name}:{lineno}: {len(values)} column(s) where line {lines[0]} has {len(rows[0])}"
            )
        rows.append(values)
        lines.append(lineno)
    if not rows:
        raise InflowError(f"{name}: no data rows")
    data = np.asarray(rows, dtype=np.float64)
    try:
        if data.shape[1] == 1:
            q = data[:, 0]
            if period is None:
                raise InflowError(
                    "a one-column inflow file carries no times: pass period= (s), e.g. "
                    "period=0.85 for the reference QIN.dat"
                )
            return Inflow.from_samples(q[:-1] if endpoint else q, float(period))
        t, q = data[:, 0], data[:, 1]
        if abs(t[0]) > 1e-9 * max(1.0, abs(t[-1])):
            raise InflowError(f"line {lines[0]}: times must start at 0, got t = {float(t[0])!r} s")
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            k = int(bad[0]) + 1
            raise InflowError(
                f"line {lines[k]}: times must increase strictly (t = {float(t[k])!r} s after "
                f"{float(t[k - 1])!r} s)"
            )
        if period is not None:
            tol = 1e-9 * float(period)
            if t[-1] > period + tol:
                raise InflowError(
                    f"line {lines[-1]}: t = {float(t[-1])!r} s is beyond the period {period!r} s"
                )
            if t[-1] < period - tol:
                t = np.append(t, float(period))
                q = np.append(q, q[0])
        return Inflow.from_time_series(t, q)
    except InflowError as err:
        raise InflowError(f"{name}: {err}") from None
