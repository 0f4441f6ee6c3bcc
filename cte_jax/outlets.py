r"""Outlet boundary conditions of the terminal vessels (DESIGN.md §4).

Every outlet is an [`Outlet`][cte_jax.outlets.Outlet] strategy covering *all*
terminal vessels of a network at once (arrays of length T = number of terminals,
in `network.topology.terminals` order). Each outlet reduces, for one time step
n → n+1, to an affine relation between the outlet flow and the outlet pressure

$$ q^{n+1} = a\,p^{n+1} + b, $$

with `a` (cm³ s⁻¹ per dyn cm⁻²) depending on parameters only and `b` on the
outlet's own state (history). The solver couples it to the outgoing
characteristic and solves for the outlet area by a fixed number of Newton
iterations; afterwards [`Outlet.update`][cte_jax.outlets.Outlet.update] advances
the outlet's state with the new (p, q). Pressures here are the total pressure
p0 + p_elastic in dyn/cm² (the model's `p0`, zero in the reference).

Provided outlets:

- [`Resistance`][cte_jax.outlets.Resistance]: q = (p − p_out)/R.
- [`Windkessel`][cte_jax.outlets.Windkessel]: three-element RCR, trapezoidal rule
  (second order).
- [`TreeConvolution`][cte_jax.outlets.TreeConvolution]: the structured-tree
  admittance as the exact one-period convolution
  q^{n+1} = dt·Σ_{m=0}^{K−1} y_m p^{n+1−m} (the reference, DESIGN.md §4 item 5).
- [`TreePoles`][cte_jax.outlets.TreePoles]: the same admittance as a discrete
  pole–residue (IIR) filter with O(P) work and state per step (the fast outlet,
  fitted by [`cte_jax.poles`][cte_jax.poles]).
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .units import MMHG


class Outlet(eqx.Module):
    """Abstract outlet: q^{n+1} = a p^{n+1} + b for all terminals at once."""

    @property
    @abc.abstractmethod
    def n_outlets(self) -> int:
        """Number of terminals T this outlet covers."""

    def prepare(self, steps_per_period: int, block: int, dt: float) -> Any:
        """Constants computed once per run (closed over by the time loop)."""
        return None

    @abc.abstractmethod
    def init_state(self, p_init: Float[ArrayLike, ""], steps_per_period: int, block: int) -> Any:
        """Initial (block state, step state) for an initial pressure `p_init` (dyn/cm²).

        The block state changes only between blocks of `block` steps (e.g. a long
        history buffer); the step state is advanced every step.
        """

    def begin_block(self, const: Any, bstate: Any, n0: Array, dt: float) -> Any:
        """Context for the block of steps n0 → n0 + block (default: none)."""
        return n0

    def accumulator(self) -> Any:
        """Zero of the per-step sum that [`accumulate`][cte_jax.outlets.Outlet.accumulate]
        feeds to `end_block` (default: none)."""
        return ()

    def accumulate(self, const: Any, p_new: Float[Array, " T"], step: Array) -> Any:
        """Term of the step n → n+1 (new pressure p_new) summed over the block for
        `end_block` (default: none).

        A quantity that is only ever added to during a block and read at its end (a
        running DFT) belongs here rather than in the step state: the solver sums it
        outside the checkpointed sample loop, so reverse mode does not store it at
        every sample boundary.
        """
        return ()

    def end_block(
        self, const: Any, ctx: Any, bstate: Any, sstate: Any, acc: Any
    ) -> tuple[Any, Any]:
        """Fold the block's step state and accumulated sum `acc` into the block state
        (default: unchanged)."""
        return bstate, sstate

    @abc.abstractmethod
    def affine(
        self, const: Any, ctx: Any, sstate: Any, step: Array, dt: float
    ) -> tuple[Float[Array, " T"], Float[Array, " T"]]:
        """Coefficients (a, b) of q^{n+1} = a p^{n+1} + b for the step n → n+1.

        Arguments:
            const: From `prepare`. ctx: from `begin_block`.
            sstate: The step state after step n.
            step: The integer time level n (old level).
            dt: Time step (s).
        """

    @abc.abstractmethod
    def update(
        self,
        const: Any,
        ctx: Any,
        sstate: Any,
        p_new: Float[Array, " T"],
        q_new: Float[Array, " T"],
        step: Array,
        dt: float,
    ) -> Any:
        """Advance the step state with the new outlet pressure (dyn/cm²) and flow (ml/s)."""

    def check(self, *, steps_per_period: int, period: float, labels: tuple[str, ...]) -> None:
        """Pre-trace validity checks; raise ValueError naming the outlet (vessel label)."""


def _positive(x: ArrayLike, what: str, labels: tuple[str, ...] | None = None) -> None:
    arr = np.asarray(x, dtype=float)
    bad = np.flatnonzero(~np.isfinite(arr) | (arr <= 0)) if arr.ndim else (
        [] if np.isfinite(arr) and arr > 0 else [0]
    )
    if len(bad):
        i = int(bad[0])
        who = f" of terminal vessel {labels[i]}" if labels is not None and arr.ndim else ""
        raise ValueError(f"outlet {what}{who} must be positive and finite, got {arr.reshape(-1)[i]!r}")


def _concrete(x: Any) -> bool:
    try:
        np.asarray(x)
        return True
    except Exception:  # a tracer
        return False


class Resistance(Outlet):
    """Pure resistance outlets q = (p − p_out)/R.

    Attributes:
        resistance: R per terminal (dyn s cm⁻⁵ = g cm⁻⁴ s⁻¹), shape [T].
        p_out: Downstream pressure (dyn/cm²), scalar.
    """

    resistance: Float[Array, " T"]
    p_out: Float[ArrayLike, ""] = 0.0

    @property
    def n_outlets(self) -> int:
        return int(jnp.shape(self.resistance)[0])

    def init_state(self, p_init, steps_per_period, block):
        return jnp.zeros(()), jnp.zeros(())

    def affine(self, const, ctx, sstate, step, dt):
        a = 1.0 / self.resistance
        return a, -a * self.p_out

    def update(self, const, ctx, sstate, p_new, q_new, step, dt):
        return sstate

    def check(self, *, steps_per_period, period, labels):
        if _concrete(self.resistance):
            _positive(self.resistance, "resistance", labels)


class Windkessel(Outlet):
    r"""Three-element Windkessel (RCR) outlets.

    q = (p − p_c)/R1 and C dp_c/dt = q − (p_c − p_out)/R2, integrated with the
    trapezoidal rule (second order, A-stable).

    Attributes:
        r1: Characteristic (proximal) resistance R1 (g cm⁻⁴ s⁻¹), shape [T].
        r2: Peripheral resistance R2 (g cm⁻⁴ s⁻¹), shape [T].
        compliance: C (cm⁴ s² g⁻¹ = cm⁵/dyn), shape [T].
        p_out: Venous / outflow pressure (dyn/cm²), scalar.
    """

    r1: Float[Array, " T"]
    r2: Float[Array, " T"]
    compliance: Float[Array, " T"]
    p_out: Float[ArrayLike, ""] = 0.0

    @property
    def n_outlets(self) -> int:
        return int(jnp.shape(self.r2)[0])

    def init_state(self, p_init, steps_per_period, block):
        pc = jnp.broadcast_to(jnp.asarray(p_init, dtype=float), jnp.shape(self.r2))
        return jnp.zeros(()), (pc, jnp.zeros_like(pc))

    def _coeffs(self, state, dt):
        pc, q_old = state
        beta = dt / (self.compliance * self.r2)
        g = 1.0 / (1.0 + 0.5 * beta)
        e = g * (pc * (1.0 - 0.5 * beta) + 0.5 * dt / self.compliance * q_old + beta * self.p_out)
        f = g * 0.5 * dt / self.compliance
        return e, f

    def affine(self, const, ctx, sstate, step, dt):
        e, f = self._coeffs(sstate, dt)
        a = 1.0 / (self.r1 + f)
        return a, -a * e

    def update(self, const, ctx, sstate, p_new, q_new, step, dt):
        e, f = self._coeffs(sstate, dt)
        return (e + f * q_new, q_new)

    def check(self, *, steps_per_period, period, labels):
        if _concrete(self.r2):
            _positive(self.r2, "R2", labels)
            _positive(self.compliance, "compliance", labels)
            r1 = np.asarray(self.r1, dtype=float)
            if np.any(~np.isfinite(r1) | (r1 < 0)):
                raise ValueError("outlet R1 must be non-negative and finite")


class TreeConvolution(Outlet):
    r"""Structured-tree outlets as the exact one-period convolution (reference).

    q^{n+1} = dt·[y_0 p^{n+1} + Σ_{m=1}^{K−1} y_m p^{n+1−m}] (DESIGN.md §4 item 5),
    K = steps per period. With `warmup` (the reference, `Convention.convolution_warmup`)
    the history sum is switched on only once the old time exceeds one period.

    Evaluated exactly but partitioned in blocks of M steps (the solver's checkpoint
    block): at the start of a block the part of the sum over levels before the block
    is computed for all M steps of the block by one FFT correlation of the stored
    history with the kernel (O(K log K) per block); within the block only the last
    < M levels are summed directly (O(M) per step). The long history is constant
    within a block, so reverse mode stores it at block boundaries only.

    Attributes:
        kernel: y_m (cm⁴ g⁻¹), shape [T, K]; K must equal the solver's steps per period.
        period: Period of the kernel (s), static.
        warmup: History switched on after the first period, static.
    """

    kernel: Float[Array, "T K"]
    period: float = eqx.field(static=True)
    warmup: bool = eqx.field(static=True, default=False)

    @property
    def n_outlets(self) -> int:
        return int(jnp.shape(self.kernel)[0])

    @property
    def n_kernel(self) -> int:
        """Kernel length K."""
        return int(jnp.shape(self.kernel)[1])

    def prepare(self, steps_per_period, block, dt):
        k = self.n_kernel
        size = 1 << int(np.ceil(np.log2(k + block)))
        yf = jnp.fft.rfft(self.kernel, n=size, axis=1)
        # g = [y_M, …, y_1, 0 × M]: the in-block weights are slices of it.
        g = jnp.concatenate(
            [self.kernel[:, block:0:-1], jnp.zeros((self.n_outlets, block))], axis=1
        )
        return (yf, g, size, block)

    def init_state(self, p_init, steps_per_period, block):
        t, k = jnp.shape(self.kernel)
        # Level l (≥ 1) of the pressure history sits at (l−1) mod K and (l−1) mod K + K.
        return jnp.zeros((t, 2 * k)), jnp.zeros((t, block))

    def begin_block(self, const, bstate, n0, dt):
        yf, g, size, block = const
        k = self.n_kernel
        i0 = jnp.mod(n0, k)
        # h[i] = p^{n0−i}, i = 0 … K−2 (positions i0+K−1 down to i0+1).
        h = jax.lax.dynamic_slice_in_dim(bstate, i0 + 1, k - 1, axis=1)[:, ::-1]
        hf = jnp.fft.rfft(h, n=size, axis=1)
        corr = jnp.fft.irfft(yf * jnp.conj(hf), n=size, axis=1)
        hold = corr[:, 1 : block + 1]  # Σ_{m ≥ j} y_m p^{n0+j−m}, j = 1 … M
        return (hold, n0)

    def affine(self, const, ctx, sstate, step, dt):
        _, g, _, block = const
        hold, n0 = ctx
        j = step + 1 - n0  # 1 … M
        w = jax.lax.dynamic_slice_in_dim(g, block - j + 1, block, axis=1)
        hist = dt * (jax.lax.dynamic_index_in_dim(hold, j - 1, axis=1, keepdims=False)
                     + jnp.sum(w * sstate, axis=1))
        if self.warmup:
            hist = jnp.where(step * dt > self.period * (1.0 + 1e-12), hist, 0.0)
        return dt * self.kernel[:, 0], hist

    def update(self, const, ctx, sstate, p_new, q_new, step, dt):
        _, n0 = ctx
        j = step + 1 - n0
        return jax.lax.dynamic_update_slice_in_dim(sstate, p_new[:, None], j - 1, axis=1)

    def end_block(self, const, ctx, bstate, sstate, acc):
        _, n0 = ctx
        k = self.n_kernel
        i0 = jnp.mod(n0, k)
        bstate = jax.lax.dynamic_update_slice_in_dim(bstate, sstate, i0, axis=1)
        bstate = jax.lax.dynamic_update_slice_in_dim(bstate, sstate, i0 + k, axis=1)
        return bstate, jnp.zeros_like(sstate)

    def check(self, *, steps_per_period, period, labels):
        if self.n_kernel != steps_per_period:
            raise ValueError(
                f"the tree admittance kernel has {self.n_kernel} samples per period but the "
                f"solver takes {steps_per_period} steps per period; rebuild the outlet with "
                "n_steps equal to the solver's steps_per_period"
            )
        if abs(self.period - period) > 1e-9 * period:
            raise ValueError(
                f"the structured-tree period {self.period} s does not match the inflow "
                f"period {period} s"
            )


class TreePoles(Outlet):
    r"""Structured-tree outlets as a discrete pole–residue (IIR) filter: the fast outlet.

    The admittance of each outlet is the causal, stable filter
    (see [`cte_jax.poles`][cte_jax.poles])

    $$ H(z) = d + \sum_{i=1}^{P} \tfrac12\Bigl[\frac{c_i}{z - a_i}
       + \frac{\bar c_i}{z - \bar a_i}\Bigr], \qquad |a_i| < 1, $$

    i.e. q^{n+1} = d p^{n+1} + Σ_{m≥1} Re(c_i a_i^{m−1}) p^{n+1−m}, evaluated with one
    complex state per pole, s_i^{n} = Σ_{m≥0} c_i a_i^m p^{n−m}, updated exactly,
    s_i^{n+1} = a_i s_i^n + c_i p^{n+1}, so that q^{n+1} = d p^{n+1} + Σ_i Re s_i^n
    (O(P) work and carry per outlet and step; reverse mode stays cheap).

    Optional harmonic correction (`correction` ΔY_j, j = 1 … J): with the DFT
    P̂_j = (1/K) Σ p^n e^{−iθ_j n} of the outlet pressure over the last completed
    period (accumulated recursively, θ_j = 2πj/K),
    q^{n+1} += 2 Re Σ_j ΔY_j P̂_j e^{iθ_j (n+1)}; in the periodic steady state the
    response at those harmonics is then exactly Y_j (the exact convolution's). The DFT
    and W_j = 2 ΔY_j P̂_j live in the block state: the per-step terms p^n e^{−iθ_j n}
    are summed by [`accumulate`][cte_jax.outlets.Outlet.accumulate] and folded in at
    the end of each block, W_j being renewed when a block ends a period (periods are
    whole numbers of blocks), so the step state is only the 2P pole carries.

    With `warmup` (the reference, `Convention.convolution_warmup`) the history part
    (Σ Re s and the correction) is switched on only once the old time exceeds one
    period, the outlet being purely resistive (q = d p) before — as
    [`TreeConvolution`][cte_jax.outlets.TreeConvolution]; the states are advanced
    from t = 0 in both cases.

    Attributes:
        direct: d (cm⁴ s g⁻¹), shape [T].
        residues: c_i (cm⁴ s g⁻¹), complex, shape [T, P] (real for real poles).
        poles: a_i (|a_i| < 1), complex, shape [T, P].
        correction: ΔY_j (cm⁴ s g⁻¹), complex, shape [T, J] (J = 0: pure IIR).
        period: Period of the fitted admittance (s), static.
        n_steps: Steps per period K the filter was fitted for (dt = T/K), static.
        warmup: History switched on after the first period, static.
    """

    direct: Float[Array, " T"]
    residues: Array
    poles: Array
    correction: Array
    period: float = eqx.field(static=True)
    n_steps: int = eqx.field(static=True)
    warmup: bool = eqx.field(static=True, default=False)

    @classmethod
    def from_fit(cls, fit: Any, *, period: float, n_steps: int, warmup: bool = False) -> TreePoles:
        """Build from a [`PoleFit`][cte_jax.poles.PoleFit] with one row per terminal."""
        return cls(
            direct=fit.direct, residues=fit.residues, poles=fit.poles,
            correction=fit.correction, period=float(period), n_steps=int(n_steps),
            warmup=bool(warmup),
        )

    @property
    def n_outlets(self) -> int:
        return int(jnp.shape(self.direct)[0])

    @property
    def n_corrected(self) -> int:
        """Number J of corrected harmonics."""
        return int(jnp.shape(self.correction)[1])

    def prepare(self, steps_per_period, block, dt):
        # Real and imaginary parts once per run: the step works in real arithmetic
        # (complex arithmetic in XLA's CPU loops is several times slower).
        a, c, g = self.poles, self.residues, 2.0 * self.correction
        parts = tuple(f(x) for x in (a, c, g) for f in (jnp.real, jnp.imag))
        # (cos, sin) of θ_j·m for every phase m = level mod K, m = 0 … K−1: a table
        # lookup per step instead of integer phase arithmetic and 2J transcendentals.
        return parts + self._phase_table() + (int(block),)

    def _phase_table(self) -> tuple[Array, Array]:
        """(cos, sin) of θ_j·m, shape [K, J], by exact integer arithmetic on j·m mod K."""
        k = self.n_steps
        j = np.arange(1, self.n_corrected + 1, dtype=np.int64)
        m = np.arange(k, dtype=np.int64)
        idx = jnp.asarray(np.mod(m[:, None] * j[None, :], k).astype(float))
        ang = (2.0 * jnp.pi / k) * idx
        return jnp.cos(ang), jnp.sin(ang)

    def init_state(self, p_init, steps_per_period, block):
        t, j = self.n_outlets, self.n_corrected
        s = jnp.zeros(jnp.shape(self.residues), dtype=float)
        acc = jnp.zeros((t, j), dtype=float)
        # Block state (Re acc, Im acc, Re W, Im W), W_j = 2 ΔY_j P̂_j of the last
        # period; step state (Re s, Im s).
        return (acc, acc, acc, acc), (s, s)

    def _phase(self, const: Any, level: Array) -> tuple[Array, Array]:
        """(cos, sin) of θ_j·level, j = 1 … J (rows of the table of `prepare`)."""
        cos_t, sin_t = const[6], const[7]
        m = jnp.mod(level, self.n_steps)
        return (jax.lax.dynamic_index_in_dim(cos_t, m, keepdims=False),
                jax.lax.dynamic_index_in_dim(sin_t, m, keepdims=False))  # fmt: skip

    def begin_block(self, const, bstate, n0, dt):
        return bstate[2], bstate[3], n0

    def affine(self, const, ctx, sstate, step, dt):
        hist = jnp.sum(sstate[0], axis=1)
        if self.n_corrected:
            wr, wi, _ = ctx
            cos, sin = self._phase(const, step + 1)
            hist = hist + jnp.sum(wr * cos[None, :] - wi * sin[None, :], axis=1)
        if self.warmup:
            hist = jnp.where(step * dt > self.period * (1.0 + 1e-12), hist, 0.0)
        return self.direct, hist

    def update(self, const, ctx, sstate, p_new, q_new, step, dt):
        ar, ai, cr, ci = const[:4]
        sr, si = sstate
        p = p_new[:, None]
        return ar * sr - ai * si + cr * p, ar * si + ai * sr + ci * p

    def accumulator(self):
        z = jnp.zeros((self.n_outlets, self.n_corrected))
        return (z, z)

    def accumulate(self, const, p_new, step):
        if not self.n_corrected:
            return self.accumulator()
        cos, sin = self._phase(const, step + 1)
        p = p_new[:, None]
        return p * cos[None, :], -p * sin[None, :]

    def end_block(self, const, ctx, bstate, sstate, acc):
        if not self.n_corrected:
            return bstate, sstate
        gr, gi, block = const[4], const[5], const[8]
        accr, acci, wr, wi = bstate
        accr, acci = accr + acc[0], acci + acc[1]
        done = jnp.mod(ctx[2] + block, self.n_steps) == 0
        inv_k = 1.0 / self.n_steps
        wr = jnp.where(done, (gr * accr - gi * acci) * inv_k, wr)
        wi = jnp.where(done, (gr * acci + gi * accr) * inv_k, wi)
        accr = jnp.where(done, 0.0, accr)
        acci = jnp.where(done, 0.0, acci)
        return (accr, acci, wr, wi), sstate

    def check(self, *, steps_per_period, period, labels):
        if abs(self.period - period) > 1e-9 * period:
            raise ValueError(
                f"the structured-tree period {self.period} s does not match the inflow "
                f"period {period} s"
            )
        if self.n_steps != steps_per_period:
            raise ValueError(
                f"the pole–residue outlet was fitted for {self.n_steps} steps per period but "
                f"the solver takes {steps_per_period}; refit it (tree_outlet with "
                "steps_per_period equal to the solver's)"
            )
        if _concrete(self.poles):
            mag = np.abs(np.asarray(self.poles))
            bad = np.flatnonzero(np.any(mag >= 1.0, axis=1)) if mag.ndim == 2 else []
            if len(bad):
                i = int(bad[0])
                raise ValueError(
                    f"TreePoles of terminal vessel {labels[i]} has an unstable pole "
                    f"(|a| = {mag[i].max():.6f} ≥ 1)"
                )


__all__ = [
    "MMHG",
    "Outlet",
    "Resistance",
    "TreeConvolution",
    "TreePoles",
    "Windkessel",
]
