r"""Pole–residue (IIR) fits of structured-tree admittances: the fast outlet (DESIGN.md §4).

**What is fitted.** The exact structured-tree outlet is the one-period circular
convolution $q^n = \sum_{m=0}^{K-1} h_m\,p^{n-m}$ with $h_m = \Delta t\,y_m$ and
$y$ the admittance kernel of [`admittance_kernel`][cte_jax.tree.admittance_kernel]
(DESIGN.md §4 item 5), i.e. $h = \mathrm{irfft}(Y)$ with $Y_j = 1/Z_j$ at the
harmonics $j = 0 \ldots K/2$ of the period. In the periodic steady state the outlet
acts on the pressure harmonic $j$ only through its value on the unit circle,
$H(e^{i\theta_j}) = Y_j$ with $\theta_j = 2\pi j/K$. The fast outlet replaces $h$
by a causal, stable discrete filter

$$ H(z) = d + \sum_{i=1}^{P} \tfrac12\Bigl[\frac{c_i}{z - a_i}
   + \frac{\bar c_i}{z - \bar a_i}\Bigr], \qquad |a_i| < 1, $$

whose impulse response is $h_0 = d$, $h_m = \sum_i \Re(c_i a_i^{m-1})$ for $m \ge 1$
(real poles have real $c_i$, a complex pole stands for a conjugate pair; the basis
$1/(z - a)$ keeps fast poles $|a| \ll 1$ well conditioned). Each pole is one complex
state updated exactly per step, $s_i^{n+1} = a_i s_i^n + c_i p^{n+1}$, and
$q^{n+1} = d\,p^{n+1} + \sum_i \Re s_i^{n}$ — O(P) work and memory per outlet
([`TreePoles`][cte_jax.outlets.TreePoles]).
Units: $d$, $c_i$ and $Y_j$ are admittances (cm⁴ s g⁻¹); q in cm³/s for p in
g cm⁻¹ s⁻².

**Pole placement** ([`place_poles`][cte_jax.poles.place_poles], host numpy): relaxed
vector fitting in the z-domain (Gustavsen's relaxed VF with the basis
$1/(z - a_i)$, real state-space form for conjugate pairs, unstable poles reflected to
$1/\bar a$, the real/complex split kept fixed) on the **causal part** of the periodic
kernel, $h_m$ for $m < K/2$. The reference's kernels (COLEBANK2021) also carry a
wrap-around tail just before $m = K$ (about 2 % of the DC admittance, a non-causal
component of its Womersley-approximated tree impedance); a causal, stable, passive
rational function cannot follow it at the low harmonics (measured: fitting the low
band to better than 1 % forces $\Re H < 0$ elsewhere), so it is left to the
harmonic correction below.

**Residues** ([`fit_residues`][cte_jax.poles.fit_residues], pure JAX): with the
poles fixed, weighted linear least squares of $H(e^{i\theta_j}) \approx Y_j$ over
all harmonics, with the DC value imposed exactly, $H(1) = \sum_m h_m = Y_0 = 1/Z_0$
(so mean flows and pressures are not affected by the fit). The weights depend on the
harmonic index only ([`default_weights`][cte_jax.poles.default_weights]: 1 on the
low harmonics that carry the pressure energy, decaying beyond), so the residues are
a *fixed linear map* of $Y$: differentiable in every tree parameter (Z_trm, k^sa,
r_root) with the poles held constant (`jax.lax.stop_gradient`).

**Harmonic correction** (optional, `n_corrected = J`): the steady-state response
at harmonics $1 \ldots J$ is made exact by adding
$\delta q^{n} = 2\Re\sum_{j=1}^{J} \Delta Y_j\,\hat P_j\,e^{i\theta_j n}$,
$\Delta Y_j = Y_j - H(e^{i\theta_j})$, where $\hat P_j$ is the DFT of the outlet
pressure over the last completed period (accumulated recursively, O(J) state). In
the periodic steady state this is exactly the circular convolution at those
harmonics; during the transient it lags by one to two periods (the reference's own
wrap-around tail acts on pressures about one period old). Also linear in $Y$.

**Checks**: [`fit_report`][cte_jax.poles.fit_report] gives the relative errors of
the fit against $Y_j$, the largest $|a_i|$ (stability) and the passivity margin
$\min_\theta \Re H(e^{i\theta})/H(1)$ on a dense grid of the whole circle.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Complex, Float

from ._host import single_threaded_blas

__all__ = [
    "FitReport",
    "PoleFit",
    "causal_part",
    "default_weights",
    "fit_admittance",
    "fit_harmonics",
    "fit_report",
    "fit_residues",
    "frequency_response",
    "harmonic_correction",
    "passivity_margin",
    "place_poles",
]

_REAL_TOL = 1e-13
_RIDGE = 3e-3


class PoleFit(eqx.Module):
    """Pole–residue fit of one or more admittances (a pytree; leading dims = outlets).

    Attributes:
        direct: d (cm⁴ s g⁻¹), shape [...].
        residues: c_i (cm⁴ s g⁻¹), complex, shape [..., P] (real for real poles).
        poles: a_i (|a_i| < 1), complex, shape [..., P]; the first `n_real` are real.
        correction: ΔY_j = Y_j − H(e^{iθ_j}) for j = 1 … J (cm⁴ s g⁻¹), complex,
            shape [..., J] (J = 0: pure IIR).
        n_real: Number of real poles (static).
    """

    direct: Float[Array, "..."]
    residues: Complex[Array, "... P"]
    poles: Complex[Array, "... P"]
    correction: Complex[Array, "... J"]
    n_real: int = eqx.field(static=True, default=0)


def _n_fit(n_steps: int) -> int:
    """Harmonics used in the fit: j = 0 … K/2 − 1 (the Nyquist term is real-only)."""
    return n_steps // 2 if n_steps % 2 == 0 else n_steps // 2 + 1


_SUBSAMPLING = ((512, 1), (2048, 4), (None, 16))
"""Harmonics of the least squares: (end, stride) segments."""


def _fit_harmonics(n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Harmonics entering the least squares and their density weights (host).

    All j < 512, every 4th up to 2048 and every 16th beyond (the admittances are
    smooth there: linear interpolation between the samples is accurate to ~1e-4 of Y_0
    on the reference's trees), with weight √stride so that the subsampled sum
    approximates the sum over all harmonics j < K/2.
    """
    nf = _n_fit(n_steps)
    parts, dens, start = [], [], 0
    for end, stride in _SUBSAMPLING:
        stop = nf if end is None else min(end, nf)
        if stop > start:
            idx = np.arange(start, stop, stride)
            parts.append(idx)
            dens.append(np.full(idx.shape, np.sqrt(stride)))
        start = max(start, stop)
    j = np.concatenate(parts)
    return j, np.concatenate(dens)


def fit_harmonics(n_steps: int, n_corrected: int = 0) -> np.ndarray:
    """The harmonics j at which [`fit_admittance`][cte_jax.poles.fit_admittance] reads Y
    when the poles are given (host).

    With fixed poles only these entries of the admittance are used (the least-squares
    harmonics, see `fit_residues`, and j = 0 … J of the correction), so a caller that
    differentiates through the tree impedance may evaluate Z at these harmonics only
    (about 1300 of the 8193 at K = 16384) and leave the others zero.

    Arguments:
        n_steps: K, steps per period.
        n_corrected: J.

    Returns:
        Sorted harmonic indices, int.
    """
    j, _ = _fit_harmonics(n_steps)
    return np.union1d(j, np.arange(n_corrected + 1))


def default_weights(
    n_harmonics: int, *, band: int = 16, decay: float = 1.0, floor: float = 1e-2
) -> np.ndarray:
    """Least-squares weights per harmonic j: 1 for j ≤ band, (band/j)^decay + floor beyond.

    The pressure energy of the pulmonary waveforms sits in the first ~12 harmonics
    (the normotensive outlet pressures: harmonic 1 ≈ 6.5 mmHg, 2 ≈ 2.1, 3–7 ≈ 0.3,
    8–12 ≈ 0.03, beyond ≤ 1e-3 mmHg); the floor keeps the high-frequency response
    (instantaneous coupling, passivity) under control.

    Arguments:
        n_harmonics: Number of harmonics j = 0 … n−1.
        band: Last fully weighted harmonic.
        decay: Power of the decay beyond the band.
        floor: Weight added beyond the band.

    Returns:
        Weights, shape [n_harmonics] (host numpy).
    """
    j = np.arange(n_harmonics, dtype=float)
    w = np.where(j <= band, 1.0, (band / np.maximum(j, 1.0)) ** decay + floor)
    return w


def causal_part(admittance: ArrayLike, n_steps: int) -> np.ndarray:
    """Harmonics of the causal half h_m (m < K/2) of the periodic kernel (host numpy).

    Arguments:
        admittance: Y_j = 1/Z_j (cm⁴ s g⁻¹), j = 0 … K/2, shape [..., K/2 + 1].
        n_steps: K, steps per period.

    Returns:
        The harmonics of h·1[m < K/2], same shape.
    """
    y = np.asarray(admittance)
    h = np.fft.irfft(y, n=n_steps, axis=-1)
    h[..., n_steps // 2 :] = 0.0
    return np.fft.rfft(h, axis=-1)


# ----------------------------------------------------------------------------------
# Pole placement: relaxed vector fitting in the z-domain (host)


def _vf_sigma(
    z: np.ndarray, target: np.ndarray, w: np.ndarray, poles: np.ndarray, n_real: int
) -> tuple[np.ndarray, float]:
    """One relaxed-VF least squares: the coefficients (c̃, d̃) of σ(z) = Σ c̃ φ + d̃.

    Solved by the normal equations with an eigenvalue cut-off (singular values below
    1e-12 of the largest dropped) on unit-norm columns: the system is small, the pole
    relocation is iterative, and a QR/SVD of the tall matrix in numpy's threaded
    LAPACK is pathologically slow on an oversubscribed machine.
    """
    nf = z.shape[0]
    b = 1.0 / (z[:, None] - poles[None, :])
    bc = 1.0 / (z[:, None] - np.conj(poles)[None, :])
    phi = np.concatenate(
        [b[:, :n_real], b[:, n_real:] + bc[:, n_real:], 1j * (b[:, n_real:] - bc[:, n_real:])],
        axis=1,
    )
    n = phi.shape[1]
    one = np.ones((nf, 1))
    m = np.concatenate([phi, one, -target[:, None] * phi, -target[:, None] * one], axis=1)
    m = m * w[:, None]
    mr = np.concatenate([m.real, m.imag], axis=0)
    # Relaxation: Re Σ_j w_j σ(z_j) = Σ_j w_j.
    row = np.zeros(2 * n + 2)
    row[n + 1 :] = np.real(np.sum(w[:, None] * np.concatenate([phi, one], axis=1), axis=0))
    scale = np.linalg.norm(w * target) / nf
    mr = np.concatenate([mr, scale * row[None, :]], axis=0)
    rhs = np.zeros(mr.shape[0])
    rhs[-1] = scale * np.sum(w)
    cs = np.linalg.norm(mr, axis=0)
    cs[cs == 0] = 1.0
    a = mr / cs
    g = a.T @ a
    e, v = np.linalg.eigh(g)
    keep = e > e.max() * 1e-24
    x = (v[:, keep] @ ((v[:, keep].T @ (a.T @ rhs)) / e[keep])) / cs
    return x[n + 1 : 2 * n + 1], float(x[2 * n + 1])


def _state_matrix(poles: np.ndarray, n_real: int) -> tuple[np.ndarray, np.ndarray]:
    """Real (A, b) with c(zI − A)⁻¹b = Σ c/(z − a) for the VF basis above."""
    n = n_real + 2 * (len(poles) - n_real)
    a_mat = np.zeros((n, n))
    b = np.zeros(n)
    k = 0
    for a in poles[:n_real]:
        a_mat[k, k] = a.real
        b[k] = 1.0
        k += 1
    for a in poles[n_real:]:
        a_mat[k : k + 2, k : k + 2] = [[a.real, a.imag], [-a.imag, a.real]]
        b[k] = 2.0
        k += 2
    return a_mat, b


def _enforce_split(
    new: np.ndarray, n_real: int, n_complex: int, max_radius: float
) -> np.ndarray:
    """Stable poles with exactly n_real real ones and n_complex upper-half pairs."""
    new = np.where(np.abs(new) > 1.0, 1.0 / np.conj(new), new)
    mag = np.abs(new)
    new = np.where(mag > max_radius, new * (max_radius / np.maximum(mag, 1e-300)), new)
    tol = 1e-10
    reals = sorted(new[np.abs(new.imag) <= tol].real.tolist())
    cplx = [a for a in new if a.imag > tol]
    # Too many real poles: merge the two closest into a pair; too few: split a pair.
    while len(reals) > n_real and len(cplx) < n_complex:
        gaps = np.diff(reals)
        k = int(np.argmin(gaps))
        m, g = 0.5 * (reals[k] + reals[k + 1]), max(0.5 * gaps[k], 1e-6)
        cplx.append(complex(m, g))
        del reals[k : k + 2]
    while len(reals) < n_real and cplx:
        k = int(np.argmin([a.imag for a in cplx]))
        a = cplx.pop(k)
        reals += [a.real - abs(a.imag), min(a.real + abs(a.imag), max_radius)]
    reals = sorted(reals)[-n_real:] if n_real else []
    cplx = sorted(cplx, key=lambda a: np.angle(a))[:n_complex]
    return np.concatenate([np.asarray(reals, dtype=complex), np.asarray(cplx, dtype=complex)])


def _initial_poles(n_steps: int, n_complex: int, n_real: int) -> np.ndarray:
    theta_1 = 2.0 * np.pi / n_steps
    th = np.geomspace(2.0 * theta_1, 0.95 * np.pi, n_complex) if n_complex else np.zeros(0)
    cplx = np.exp((-0.05 + 1j) * th)  # damping ∝ frequency (the usual VF start)
    reals = np.linspace(0.5, 0.99, n_real) if n_real else np.zeros(0)
    return np.concatenate([reals.astype(complex), cplx])


def place_poles(
    admittance: ArrayLike,
    n_steps: int,
    *,
    n_complex: int = 16,
    n_real: int = 2,
    iterations: int = 10,
    band: int = 50,
    max_time_constant: float = 0.25,
) -> np.ndarray:
    """Stable discrete poles for one admittance by relaxed z-domain vector fitting (host).

    Fits the causal part of the periodic kernel ([`causal_part`][cte_jax.poles.causal_part])
    with weights 1/|H_j| for j ≤ band and (band/j)/|H_j| beyond, starting from
    conjugate pairs a = e^{(−0.05 + i)θ} at angles θ log-spaced over (2θ_1, 0.95π)
    (θ_1 = 2π/K) and real poles in [0.5, 0.99]. After each relocation, poles outside the unit circle are
    reflected (a → 1/ā), poles are clipped to |a| ≤ exp(−1/(τ K)) with τ =
    `max_time_constant` (in periods), and the real/complex split is kept.

    Arguments:
        admittance: Y_j = 1/Z_j (cm⁴ s g⁻¹), j = 0 … K/2, shape [K/2 + 1] (concrete).
        n_steps: K, steps per period.
        n_complex: Number of conjugate pole pairs.
        n_real: Number of real poles.
        iterations: Relocation iterations.
        band: Last fully weighted harmonic of the placement.
        max_time_constant: Largest pole time constant, in periods.

    Returns:
        Poles, complex, shape [n_real + n_complex]: the real ones first (ascending),
        then the upper-half-plane members of the pairs (by angle); all |a| < 1.
    """
    y = np.asarray(admittance, dtype=complex)
    if y.ndim != 1 or y.shape[0] != n_steps // 2 + 1:
        raise ValueError(
            f"place_poles needs the K/2 + 1 = {n_steps // 2 + 1} harmonics of one "
            f"admittance, got shape {y.shape}"
        )
    if n_complex < 0 or n_real < 0 or n_complex + n_real == 0:
        raise ValueError("need at least one pole (n_complex, n_real ≥ 0)")
    j, dens = _fit_harmonics(n_steps)
    target = causal_part(y, n_steps)[j]
    z = np.exp(2j * np.pi * j / n_steps)
    w = np.where(j <= band, 1.0, band / np.maximum(j, 1)) * dens
    w = w / np.maximum(np.abs(target), 1e-300)
    max_radius = float(np.exp(-1.0 / (max_time_constant * n_steps)))
    poles = _initial_poles(n_steps, n_complex, n_real)
    for _ in range(iterations):
        ct, dt_ = _vf_sigma(z, target, w, poles, n_real)
        if abs(dt_) < 1e-8:
            dt_ = 1.0
        a_mat, b = _state_matrix(poles, n_real)
        new = np.linalg.eigvals(a_mat - np.outer(b, ct) / dt_)
        poles = _enforce_split(new, n_real, n_complex, max_radius)
    return poles


# ----------------------------------------------------------------------------------
# Residues (pure JAX, linear in the admittance)


def _pole_columns(
    z: Complex[Array, " F"], poles: Complex[Array, " P"], n_real: int
) -> Complex[Array, "F C"]:
    """Columns of H(z) in the real unknowns (r of real poles, then Re r, Im r of pairs)."""
    b = 1.0 / (z[:, None] - poles[None, :])  # 1/(z − a) = z⁻¹/(1 − a z⁻¹), [F, P]
    bc = 1.0 / (z[:, None] - jnp.conj(poles)[None, :])
    real_cols = b[:, :n_real]
    c1 = 0.5 * (b[:, n_real:] + bc[:, n_real:])
    c2 = 0.5j * (b[:, n_real:] - bc[:, n_real:])
    return jnp.concatenate([real_cols, c1, c2], axis=1)


def _unpack(coef: Float[Array, " C"], n_real: int, n_poles: int) -> Complex[Array, " P"]:
    nc = n_poles - n_real
    re = jnp.concatenate([coef[:n_real], coef[n_real : n_real + nc]])
    im = jnp.concatenate([jnp.zeros(n_real), coef[n_real + nc :]])
    return jax.lax.complex(re, im)


def frequency_response(
    direct: Float[ArrayLike, ""],
    residues: Complex[ArrayLike, " P"],
    poles: Complex[ArrayLike, " P"],
    theta: Float[ArrayLike, " F"],
) -> Complex[Array, " F"]:
    """H(e^{iθ}) = d + Σ_i ½[c_i/(e^{iθ} − a_i) + c̄_i/(e^{iθ} − ā_i)] (pure JAX).

    Arguments:
        direct: d (cm⁴ s g⁻¹).
        residues: c_i, complex, [P].
        poles: a_i, complex, [P].
        theta: Angles θ (rad per step), [F]; harmonic j of the period is θ = 2πj/K.

    Returns:
        H on the unit circle (cm⁴ s g⁻¹), complex, [F].
    """
    z = jnp.exp(1j * jnp.asarray(theta, dtype=float))[:, None]
    a = jnp.asarray(poles)[None, :]
    c = jnp.asarray(residues)[None, :]
    terms = 0.5 * (c / (z - a) + jnp.conj(c) / (z - jnp.conj(a)))
    return direct + jnp.sum(terms, axis=1)


@jax.custom_batching.custom_vmap
def _qr(a: Float[Array, "M C"]) -> tuple[Float[Array, "M C"], Float[Array, "C C"]]:
    """`jnp.linalg.qr`, one matrix per LAPACK call also under `vmap`.

    jaxlib 0.10's batched LAPACK kernels (`lapack_dgeqrf_ffi`) fan a batch out over
    XLA's CPU thread pool and block until it is done (`ParallelBatchMap`). Called from
    inside a program that already occupies every pool thread — a search sharded over
    the CPU devices, each refitting its outlet trees (the `z_trm`/`k3` groups of `gsa`,
    `infer`, `bpa --outlet-mode recompute`) — nothing is left to run the fanned-out
    work and the process hangs (reproduced: two CPU devices, batches of 50 QRs of
    4000 × 30 in a loop; gdb shows both pool threads in `BlockingCounter::Wait`). A
    batch of one runs inline, so the batching rule maps the matrices one by one (the
    same LAPACK call per matrix: the same bits as the batched kernel).
    """
    q, r = jnp.linalg.qr(a)
    return q, r


@_qr.def_vmap
def _qr_vmap(axis_size: int, in_batched: list[bool], a: Array):  # noqa: ARG001
    (batched,) = in_batched
    if not batched:
        return _qr(a), (False, False)
    return jax.lax.map(_qr, a), (True, True)


@jax.custom_batching.custom_vmap
def _solve_upper_call(r: Float[Array, "C C"], b: Float[Array, " C"]) -> Float[Array, " C"]:
    """`solve_triangular(r, b, lower=False)`, one LAPACK call per system also under `vmap`.

    The same fan-out deadlock as [`_qr`][cte_jax.poles._qr], in `lapack_dtrsm_ffi`: the
    vmapped gradient of the NUTS potential of two chains over the `z_trm`/`k3` groups
    hung there (gdb, 2026-12-22). Mapped, each system is the call the unbatched program
    makes, so the batched and unbatched results are the same bits.
    """
    return jax.scipy.linalg.solve_triangular(r, b, lower=False)


@_solve_upper_call.def_vmap
def _solve_upper_vmap(axis_size: int, in_batched: list[bool], r: Array, b: Array):
    r_b, b_b = in_batched
    if not (r_b or b_b):
        return _solve_upper_call(r, b), False
    r = r if r_b else jnp.broadcast_to(r, (axis_size, *r.shape))
    b = b if b_b else jnp.broadcast_to(b, (axis_size, *b.shape))
    return jax.lax.map(lambda rb: _solve_upper_call(*rb), (r, b)), True


@jax.custom_jvp
def _solve_upper(r: Float[Array, "C C"], b: Float[Array, " C"]) -> Float[Array, " C"]:
    """x = R⁻¹ b for upper-triangular R, differentiable under `jvp`, `grad` and `vmap`.

    `custom_vmap` has no transpose rule, so the derivative is written out with R⁻¹
    (C × C, from the same mapped solve): ẋ = R⁻¹ (ḃ − Ṙ x) — linear in the tangents,
    hence reverse mode too. The value is the plain solve's, bit for bit.
    """
    return _solve_upper_call(r, b)


@_solve_upper.defjvp
def _solve_upper_jvp(primals, tangents):
    r, b = primals
    r_dot, b_dot = tangents
    x = _solve_upper_call(r, b)
    eye = jnp.eye(r.shape[-1], dtype=r.dtype)
    r_inv = jax.vmap(_solve_upper_call, in_axes=(None, 1), out_axes=1)(r, eye)
    return x, r_inv @ (b_dot - r_dot @ x)


def fit_residues(
    admittance: Complex[ArrayLike, " H"],
    poles: Complex[ArrayLike, " P"],
    n_steps: int,
    *,
    n_real: int,
    weights: Float[ArrayLike, " F"] | None = None,
) -> tuple[Float[Array, ""], Complex[Array, " P"]]:
    """Residues and direct term for fixed poles: weighted LS with H(1) = Y_0 exactly.

    Minimises Σ_j w_j² |H(e^{iθ_j}) − Y_j|² over j = 0 … K/2 − 1 subject to
    H(1) = d + Σ_i Re(c_i/(1 − a_i)) = Y_0 (the DC admittance 1/Z_0), by eliminating d.
    The matrix depends on the poles and weights only (both held constant,
    `stop_gradient`), so the result is linear in `admittance` and differentiable in it.

    Arguments:
        admittance: Y_j = 1/Z_j (cm⁴ s g⁻¹), j = 0 … K/2 (or at least the first
            K/2 entries), complex.
        poles: a_i (|a_i| < 1), complex, [P]; the first `n_real` real.
        n_steps: K, steps per period.
        n_real: Number of real poles (static).
        weights: w_j, [K/2] (default [`default_weights`][cte_jax.poles.default_weights]).

    Returns:
        (d, c): the direct term (real) and the residues (complex, [P]).
    """
    nf = _n_fit(n_steps)
    jh, dens = _fit_harmonics(n_steps)
    y = jnp.asarray(admittance)[jh]
    a = jax.lax.stop_gradient(jnp.asarray(poles, dtype=complex))
    n_poles = a.shape[0]
    w_all = jnp.asarray(default_weights(nf) if weights is None else weights, dtype=float)
    if w_all.shape != (nf,):
        raise ValueError(f"weights must have shape ({nf},), got {w_all.shape}")
    w = jax.lax.stop_gradient(w_all[jh] * dens)
    theta = jnp.asarray(2.0 * np.pi * jh / n_steps)
    z = jnp.exp(1j * theta)
    cols = _pole_columns(z, a, n_real)  # [F, C]
    dc_row = jnp.real(_pole_columns(jnp.ones(1, dtype=complex), a, n_real)[0])  # [C]
    y0 = jnp.real(y[0])
    # H = d + cols·c with d = Y0 − dc_row·c  ⇒  H − Y0 = (cols − dc_row)·c.
    m = (cols - dc_row[None, :]) * w[:, None]
    mr = jnp.concatenate([jnp.real(m), jnp.imag(m)], axis=0)
    mr = jax.lax.stop_gradient(mr)
    scale = jnp.linalg.norm(mr, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    # A ridge (3e-3 on unit-norm columns) keeps nearly dependent basis functions (several
    # fast poles |a| < 0.3 act almost like the same one-step delay) from producing large
    # cancelling residues: Σ|c_i|/(1 − |a_i|) ≤ ~1e3·Y_0 instead of up to 4e7·Y_0 (so
    # round-off in the recursion stays ~1e-13 relative); the fit errors are unchanged at
    # the percent level. The system stays linear in Y.
    n_col = mr.shape[1]
    aug = jnp.concatenate([mr / scale, _RIDGE * jnp.eye(n_col)], axis=0)
    q, r = _qr(jax.lax.stop_gradient(aug))
    q, r = jax.lax.stop_gradient(q[: mr.shape[0]]), jax.lax.stop_gradient(r)
    rhs_c = (y - y0) * w
    rhs = jnp.concatenate([jnp.real(rhs_c), jnp.imag(rhs_c)])
    coef = _solve_upper(r, q.T @ rhs) / scale
    direct = y0 - dc_row @ coef
    return direct, _unpack(coef, n_real, n_poles)


def harmonic_correction(
    admittance: Complex[ArrayLike, " H"],
    direct: Float[ArrayLike, ""],
    residues: Complex[ArrayLike, " P"],
    poles: Complex[ArrayLike, " P"],
    n_steps: int,
    n_corrected: int,
) -> Complex[Array, " J"]:
    """ΔY_j = Y_j − H(e^{iθ_j}) for the harmonics j = 1 … J (pure JAX, linear in Y).

    Arguments:
        admittance: Y_j (cm⁴ s g⁻¹), j = 0 … (at least J).
        direct, residues, poles: The filter.
        n_steps: K, steps per period.
        n_corrected: J (static, ≥ 0).

    Returns:
        ΔY_j, complex, [J].
    """
    if n_corrected <= 0:
        return jnp.zeros((0,), dtype=complex)
    j = jnp.arange(1, n_corrected + 1)
    h = frequency_response(direct, residues, poles, 2.0 * jnp.pi * j / n_steps)
    return jnp.asarray(admittance)[1 : n_corrected + 1] - h


def fit_admittance(
    admittance: Complex[ArrayLike, "N H"],
    n_steps: int,
    *,
    poles: ArrayLike | None = None,
    n_complex: int = 16,
    n_real: int = 2,
    n_corrected: int = 16,
    weights: Float[ArrayLike, " F"] | None = None,
    placement: dict | None = None,
) -> PoleFit:
    """Fit the admittances of N outlets (poles by VF on the host, residues in JAX).

    Arguments:
        admittance: Y_j = 1/Z_j (cm⁴ s g⁻¹), j = 0 … K/2, shape [N, K/2 + 1].
        n_steps: K, steps per period (the filter is discrete at dt = T/K).
        poles: Fixed poles, shape [N, P] or [P] (complex, the real ones first); then
            `admittance` may be traced (inside `jit`/`grad`/`vmap`) and the fit is a
            linear function of it. Default: placed by
            [`place_poles`][cte_jax.poles.place_poles] (needs concrete values).
        n_complex, n_real: Pole counts for the placement (ignored with `poles`).
        n_corrected: J, harmonics made exact by the correction (0: pure IIR).
        weights: Residue weights (default [`default_weights`][cte_jax.poles.default_weights]).
        placement: Extra keyword arguments of `place_poles`.

    Returns:
        A [`PoleFit`][cte_jax.poles.PoleFit] with leading dimension N.

    Raises:
        ValueError: for a wrong shape, or traced admittances without `poles`.
    """
    y = jnp.asarray(admittance)
    if y.ndim != 2 or y.shape[1] != n_steps // 2 + 1:
        raise ValueError(
            f"admittance must have shape [N, K/2 + 1] = [N, {n_steps // 2 + 1}], got {y.shape}"
        )
    n = y.shape[0]
    if n_corrected < 0 or n_corrected >= n_steps // 2:
        raise ValueError(f"n_corrected must be in [0, K/2), got {n_corrected}")
    if poles is None:
        try:
            y_host = np.asarray(y)
        except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
            raise ValueError(
                "fit_admittance: the admittance is traced; pass fixed `poles` (e.g. from a "
                "fit at nominal parameters)"
            ) from None
        kw = dict(placement or {})
        with single_threaded_blas():  # hundreds of small solves: threads only cost
            pl = np.stack(
                [place_poles(y_host[i], n_steps, n_complex=n_complex, n_real=n_real, **kw)
                 for i in range(n)]
            )
    else:
        pl = np.asarray(poles, dtype=complex)
        if pl.ndim == 1:
            pl = np.broadcast_to(pl, (n, pl.shape[0]))
        if pl.shape[0] != n:
            raise ValueError(f"poles have {pl.shape[0]} rows for {n} admittances")
        if np.any(np.abs(pl) >= 1.0):
            raise ValueError("fit_admittance: every pole must satisfy |a| < 1")
        is_real = np.abs(pl.imag) <= _REAL_TOL
        n_real = int(is_real[0].sum())
        if not (np.all(is_real[:, :n_real]) and not np.any(is_real[:, n_real:])):
            raise ValueError("poles must list the same number of real poles first in every row")
    pl_j = jnp.asarray(pl)
    nf = _n_fit(n_steps)
    w = jnp.asarray(default_weights(nf) if weights is None else weights, dtype=float)
    d, r, c = _fit_batch(y, pl_j, w, n_steps, n_real, n_corrected)
    return PoleFit(direct=d, residues=r, poles=pl_j, correction=c, n_real=n_real)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _fit_batch(y, poles, weights, n_steps: int, n_real: int, n_corrected: int):
    """Residues and corrections of N admittances (compiled once per configuration)."""

    def one(yi, ai):
        d, r = fit_residues(yi, ai, n_steps, n_real=n_real, weights=weights)
        c = harmonic_correction(yi, d, r, ai, n_steps, n_corrected)
        return d, r, c

    return jax.vmap(one)(y, poles)


def passivity_margin(fit: PoleFit, *, n_dense: int = 65536) -> np.ndarray:
    """min over θ ∈ [0, π] of Re H(e^{iθ}) / H(1) per outlet (host; passive: ≥ 0).

    Arguments:
        fit: A [`PoleFit`][cte_jax.poles.PoleFit] with leading dimension N.
        n_dense: Grid points on [0, π].

    Returns:
        The margins, shape [N].
    """
    return np.asarray(_passivity(fit.direct, fit.residues, fit.poles, n_dense))


@functools.partial(jax.jit, static_argnums=(3,))
def _passivity(direct, residues, poles, n_dense: int):
    """Compiled core of `passivity_margin`: one outlet at a time (bounded memory)."""
    dense = jnp.linspace(0.0, jnp.pi, n_dense)

    def one(x):
        d, r, a = x
        h = frequency_response(d, r, a, dense)
        return jnp.min(jnp.real(h)) / jnp.real(frequency_response(d, r, a, jnp.zeros(1))[0])

    return jax.lax.map(one, (direct, residues, poles))


class FitReport(NamedTuple):
    """Accuracy, stability and passivity of a [`PoleFit`][cte_jax.poles.PoleFit] (host).

    All errors are relative to the DC admittance Y_0 of each outlet; arrays have one
    entry per outlet.

    Attributes:
        band_error: max_j≤J' |H(e^{iθ_j}) − Y_j|/Y_0 of the pure IIR over the weighted
            band (j ≤ `band`).
        band_error_corrected: The same for the steady-state response with the harmonic
            correction (≈ round-off for j ≤ J).
        max_error: max over all harmonics j < K/2 of the pure IIR.
        dc_error: |H(1) − Y_0|/Y_0.
        max_pole_radius: max_i |a_i| (stability: < 1).
        passivity_margin: min over a dense θ grid of Re H(e^{iθ})/Y_0 (passive: ≥ 0).
    """

    band_error: np.ndarray
    band_error_corrected: np.ndarray
    max_error: np.ndarray
    dc_error: np.ndarray
    max_pole_radius: np.ndarray
    passivity_margin: np.ndarray


def fit_report(
    fit: PoleFit, admittance: ArrayLike, n_steps: int, *, band: int = 16, n_dense: int = 65536
) -> FitReport:
    """Errors of `fit` against the admittances it was fitted to (host numpy).

    Arguments:
        fit: A [`PoleFit`][cte_jax.poles.PoleFit] with leading dimension N.
        admittance: Y_j (cm⁴ s g⁻¹), [N, K/2 + 1].
        n_steps: K.
        band: Last harmonic of the band error.
        n_dense: Grid points on [0, π] for the passivity margin.

    Returns:
        A [`FitReport`][cte_jax.poles.FitReport].
    """
    y = np.asarray(admittance)
    nf = _n_fit(n_steps)
    theta = 2.0 * np.pi * np.arange(nf) / n_steps
    resp = jax.vmap(lambda d, r, a: frequency_response(d, r, a, theta))
    h = np.asarray(resp(fit.direct, fit.residues, fit.poles))
    y0 = np.real(y[:, 0])
    err = np.abs(h - y[:, :nf]) / y0[:, None]
    corr = np.asarray(fit.correction)
    hc = h.copy()
    jn = corr.shape[1]
    hc[:, 1 : jn + 1] += corr
    err_c = np.abs(hc - y[:, :nf]) / y0[:, None]
    return FitReport(
        band_error=err[:, : band + 1].max(axis=1),
        band_error_corrected=err_c[:, : band + 1].max(axis=1),
        max_error=err.max(axis=1),
        dc_error=np.abs(np.real(h[:, 0]) - y0) / y0,
        max_pole_radius=np.abs(np.asarray(fit.poles)).max(axis=1),
        passivity_margin=passivity_margin(fit, n_dense=n_dense) * np.real(h[:, 0]) / y0,
    )

