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
  pole–residue (IIR) filter with O(P) work and state per step (the fast outlet).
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

    def end_block(self, const: Any, ctx: Any, bstate: Any, sstate: Any) -> tuple[Any, Any]:
        """Fold the block's step state into the block state (default: unchanged)."""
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

    def end_block(self, const, ctx, bstate, sstate):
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
    r"""Structured-tree outlets as a discrete pole–residue (IIR) filter (fast).

    H(z) = d + Σ_i Re[r_i / (1 − z_i z⁻¹)] per outlet: with states
    x_i^{n+1} = z_i x_i^n + r_i p^{n+1},
    q^{n+1} = d p^{n+1} + Σ_i Re x_i^{n+1}. The impulse response
    d δ_m + Σ Re(r_i z_i^m) approximates dt·y_m; its steady state matches the
    exact convolution to the accuracy of the fit at the harmonics carrying the
    pressure energy. O(P) work and carry per outlet and step, so reverse mode is
    cheap.

    Attributes:
        direct: d (cm³ s⁻¹ per dyn cm⁻²), shape [T].
        residues: r_i, complex, shape [T, P].
        poles: z_i (|z_i| < 1), complex, shape [T, P].
        period: Period of the fitted admittance (s), static.
    """

    direct: Float[Array, " T"]
    residues: Array
    poles: Array
    period: float = eqx.field(static=True)

    @property
    def n_outlets(self) -> int:
        return int(jnp.shape(self.direct)[0])

    def init_state(self, p_init, steps_per_period, block):
        return jnp.zeros(()), jnp.zeros(jnp.shape(self.residues), dtype=jnp.complex128)

    def affine(self, const, ctx, sstate, step, dt):
        a = self.direct + jnp.sum(jnp.real(self.residues), axis=1)
        b = jnp.sum(jnp.real(self.poles * sstate), axis=1)
        return a, b

    def update(self, const, ctx, sstate, p_new, q_new, step, dt):
        return self.poles * sstate + self.residues * p_new[:, None]

    def check(self, *, steps_per_period, period, labels):
        if abs(self.period - period) > 1e-9 * period:
            raise ValueError(
                f"the structured-tree period {self.period} s does not match the inflow "
                f"period {period} s"
            )
        if _concrete(self.poles) and np.any(np.abs(np.asarray(self.poles)) >= 1.0):
            raise ValueError("TreePoles has an unstable pole (|z| ≥ 1)")


__all__ = [
    "MMHG",
    "Outlet",
    "Resistance",
    "TreeConvolution",
    "TreePoles",
    "Windkessel",
]
