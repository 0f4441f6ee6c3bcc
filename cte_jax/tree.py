r"""Structured-tree outlet impedance and its time-domain admittance kernel.

Each terminal large artery is closed by a self-similar, asymmetric binary tree of
small arteries and arterioles (Colebank et al. 2021, eqs. 1–2, 15–22 and appendix
eqs. 29A–39A, after Olufsen 1999). A segment at depth (a, b) has radius

$$r_{a,b} = \alpha^a \beta^b\, r_\text{root}, \qquad \alpha = 0.88,\ \beta = 0.68
\quad\text{(eq. 1)}$$

and splits into the daughters (a+1, b) and (a, b+1) unless $r_{a,b} \le r_\text{min}$
(then it is a *leaf*: a segment closed by the terminal impedance). Its input
impedance follows from the linearised, Womersley-friction 1D equations (29A–30A):

- length $\ell(r)$ from the length-to-radius law (eq. 2, see
  [`segment_length`][cte_jax.tree.segment_length]);
- apparent viscosity $\mu^*(r)$ by the Pries law (eqs. 21–22, see
  [`blood_viscosity`][cte_jax.tree.blood_viscosity]), $\nu = \mu^*/\rho$;
- compliance per unit length $C = 3A/(2\,Eh/r)$ (eq. 32A, area compliance) with
  $Eh/r = k_1^{sa} e^{k_2^{sa} r} + k_3^{sa}$ (eq. 8 with the small-artery k^sa);
- Womersley number $w = r\sqrt{\omega/\nu}$ and $\sqrt{1 - F_J}$ (eq. 31A) by its
  low-$w$ expansion for $w < 2$, its boundary-layer expansion for $w > 3$ and a linear
  blend in between ([`womersley_factor`][cte_jax.tree.womersley_factor]);
- $g_\omega = \sqrt{C A (1 - F_J)/\rho}$, $c_\omega = \sqrt{A (1 - F_J)/(\rho C)}$
  (eqs. 33A, 35A) and the transmission formula (eqs. 15 / 39A)

$$Z(0,\omega) = \frac{i g_\omega^{-1}\sin(\omega\ell/c_\omega) + Z_L\cos(\omega\ell/c_\omega)}
                    {\cos(\omega\ell/c_\omega) + i g_\omega Z_L \sin(\omega\ell/c_\omega)},$$

  or Poiseuille at $\omega = 0$: $Z(0, 0) = 8\mu^*\ell/(\pi r^4) + Z_L$ (eq. 16);
- at a junction the daughters combine in parallel, $Z_L^{-1} = Z_{d_1}^{-1} + Z_{d_2}^{-1}$.

**Sign convention.** Every impedance here is the ratio of complex amplitudes for
the time dependence $e^{+i\omega t}$ (the sign in eq. 29A): $p(t) = \Re(P e^{i\omega t})$.
An inductive load has $\Im Z > 0$, a capacitive one $\Im Z < 0$. This is the convention
of the reference (whose trees are inductive at low harmonics, $\Im Z > 0$, because of
its near-zero leaf impedance) and it is the one that
[`admittance_kernel`][cte_jax.tree.admittance_kernel] inverts.

**Self-similar table.** Z at node (a, b) depends only on (a, b), not on the path to
it, so the whole tree costs one evaluation per distinct (a, b). The table is filled
from the deepest generation $g = a + b$ up to the root with one `lax.scan` step per
generation; a generation holds the nodes $(g - b, b)$, $b = 0 \ldots B$. The depths
$G$ (deepest generation) and $B$ (deepest b) are static
([`depth_bounds`][cte_jax.tree.depth_bounds]); which nodes are leaves is decided from
the (possibly traced) $r_\text{root}$ by masks, so the tree's size may change under
`vmap` or `grad` without retracing. Nodes that do not exist in a given tree are
computed too (with their radius clamped to a harmless value) but never reach the
root.

**Conventions** ([`Convention`][cte_jax.Convention]): `harmonic_time_scale` (the
reference evaluates harmonic j at $2\pi j/(10\,T)$), `leaf_impedance` /
`leaf_impedance_ac` (the reference closes its leaves with 0.01 at every ω ≠ 0),
`length_law` and `viscosity_law`.

Units: cgs throughout — radii and lengths in cm, ω in rad/s, impedance in
g cm⁻⁴ s⁻¹ (dyn s cm⁻⁵), admittance in cm⁴ s g⁻¹, stiffness in g cm⁻¹ s⁻².
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Complex, Float

from ._host import device_array
from .conventions import CONSISTENT, Convention
from .units import MU_BLOOD, PERIOD, RHO_BLOOD
from .wall import stiffness

__all__ = [
    "ALPHA",
    "BETA",
    "HEMATOCRIT",
    "NORMOTENSIVE_KSA",
    "NORMOTENSIVE_ZTRM",
    "R_MIN",
    "StructuredTree",
    "TreeDepth",
    "admittance_kernel",
    "blood_viscosity",
    "depth_bounds",
    "harmonic_frequencies",
    "input_impedance",
    "root_impedance",
    "segment_impedance",
    "segment_length",
    "tree_table_stats",
    "womersley_factor",
]

ALPHA: float = 0.88
"""Radius scaling of the larger daughter, α (paper, below eq. 2)."""

BETA: float = 0.68
"""Radius scaling of the smaller daughter, β (paper, below eq. 2)."""

R_MIN: float = 0.00075
"""Minimal radius r_min (cm) that ends a structured tree (7.5 µm; paper, below eq. 2)."""

HEMATOCRIT: float = 0.45
"""Hematocrit of the Pries viscosity law (paper, below eq. 22)."""

NORMOTENSIVE_KSA: tuple[float, float, float] = (2.5e7, -15.0, 8.0e5)
"""Small-artery stiffness (k1, k2, k3) of the normotensive case (Table 2): g cm⁻¹ s⁻², cm⁻¹,
g cm⁻¹ s⁻²."""

NORMOTENSIVE_ZTRM: float = 1.0e5
"""Terminal impedance Z_trm of the normotensive case (Table 2), g cm⁻⁴ s⁻¹."""

_LENGTH_LAW_SWITCH: float = 0.005
"""Radius (cm) at which the length-to-radius law changes branch (eq. 2)."""

_PRIES_HCT_REF: float = 0.45
"""Hematocrit at which the Pries relative viscosity η₀.₄₅ is tabulated."""


# --------------------------------------------------------------------------------------
# Per-segment physics
# --------------------------------------------------------------------------------------


def segment_length(
    r: Float[ArrayLike, "..."], convention: Convention = CONSISTENT
) -> Float[Array, "..."]:
    """Length (cm) of a structured-tree segment of radius `r` (cm), eqs. 1–2.

    `convention.length_law`:

    - `"qureshi2014"` (both provided conventions; the reference solver): ℓ = 1.79 r^0.47
      for r ≥ 0.005 cm and ℓ = 15.75 r^1.10 for r < 0.005 cm, used directly as the
      length in cm (DESIGN.md §4 item 1).
    - `"paper_eq2"`: eq. 2 as printed, ℓ_rr = 15.75 r^1.10 for r ≥ 0.005 cm and
      1.79 r^0.47 otherwise, with L = ℓ_rr·r (eq. 1).

    Arguments:
        r: Segment radius (cm), > 0.
        convention: Selects the law.

    Returns:
        The segment length (cm), same shape as `r`.
    """
    r = jnp.asarray(r)
    large = 1.79 * r**0.47
    small = 15.75 * r**1.10
    if convention.length_law == "qureshi2014":
        return jnp.where(r < _LENGTH_LAW_SWITCH, small, large)
    if convention.length_law == "paper_eq2":
        return jnp.where(r >= _LENGTH_LAW_SWITCH, small, large) * r
    raise ValueError(f"unknown length law {convention.length_law!r}")


def blood_viscosity(
    r: Float[ArrayLike, "..."],
    mu: float = MU_BLOOD,
    hematocrit: float = HEMATOCRIT,
    convention: Convention = CONSISTENT,
) -> Float[Array, "..."]:
    """Apparent blood viscosity μ*(r) (g cm⁻¹ s⁻¹) in a segment of radius `r`, eqs. 21–22.

    `convention.viscosity_law`:

    - `"pries1992"` (both provided conventions; the reference): with the diameter
      D = 2r in µm, η₀.₄₅ = 3.2 + 6 e^{−0.085 D} − 2.44 e^{−0.06 D^0.645},
      C = (0.8 + e^{−0.075 D})(−1 + 1/(1 + 10⁻¹¹D¹²)) + 1/(1 + 10⁻¹¹D¹²),
      μ_rel = [1 + (η₀.₄₅ − 1)·((1 − H)^C − 1)/((1 − 0.45)^C − 1)·(D/(D − 1.1))²]
      ·(D/(D − 1.1))² and μ* = μ·μ_rel/3.2 (so μ* → μ for large D).
    - `"paper_eq21"`: eqs. 21–22 as printed, with r in µm:
      μ₀.₄₅ = 6e^{−0.17 r} + 3.2 − 2.44e^{−0.12 r^0.645}, 𝒟 = [2r/(2r − 1.1)]²,
      μ* = μ[1 + (μ₀.₄₅ − 1)𝒟]𝒟 (hematocrit 0.45 only).

    Arguments:
        r: Segment radius (cm); the laws need D = 2r > 1.1 µm.
        mu: Large-artery viscosity μ_la (g cm⁻¹ s⁻¹).
        hematocrit: Discharge hematocrit H (static float).
        convention: Selects the law.

    Returns:
        μ* (g cm⁻¹ s⁻¹), same shape as `r`.
    """
    r = jnp.asarray(r)
    if convention.viscosity_law == "pries1992":
        d = 2.0e4 * r  # diameter in µm
        eta45 = 3.2 + 6.0 * jnp.exp(-0.085 * d) - 2.44 * jnp.exp(-0.06 * d**0.645)
        if hematocrit == _PRIES_HCT_REF:
            hct_term = 1.0
        else:
            sigmoid = 1.0 / (1.0 + 1.0e-11 * d**12)
            c_exp = (0.8 + jnp.exp(-0.075 * d)) * (sigmoid - 1.0) + sigmoid
            small = jnp.abs(c_exp) < 1e-12
            c_safe = jnp.where(small, 1.0, c_exp)
            ratio = ((1.0 - hematocrit) ** c_safe - 1.0) / ((1.0 - _PRIES_HCT_REF) ** c_safe - 1.0)
            limit = math.log(1.0 - hematocrit) / math.log(1.0 - _PRIES_HCT_REF)
            hct_term = jnp.where(small, limit, ratio)
        shape = (d / (d - 1.1)) ** 2
        mu_rel = (1.0 + (eta45 - 1.0) * hct_term * shape) * shape
        return mu * mu_rel / 3.2
    if convention.viscosity_law == "paper_eq21":
        r_um = 1.0e4 * r
        mu45 = 6.0 * jnp.exp(-0.17 * r_um) + 3.2 - 2.44 * jnp.exp(-0.12 * r_um**0.645)
        shape = (2.0 * r_um / (2.0 * r_um - 1.1)) ** 2
        return mu * (1.0 + (mu45 - 1.0) * shape) * shape
    raise ValueError(f"unknown viscosity law {convention.viscosity_law!r}")


def womersley_factor(w: Float[ArrayLike, "..."]) -> Complex[Array, "..."]:
    r"""Approximation of $\sqrt{1 - F_J}$ (eq. 31A) as a function of the Womersley number.

    - $w < 2$: $\sqrt{i w^2/8 + w^4/48}$ (the two leading terms of $1 - F_J$ for small w);
    - $w > 3$: $\sqrt{1 - \tfrac{2}{\sqrt{i}\,w}\left(1 + \tfrac{1}{2w}\right)}$
      (boundary-layer expansion);
    - $2 \le w \le 3$: $(3 - w)\cdot$low $+ (w - 2)\cdot$boundary-layer.

    $g_\omega = \sqrt{CA/\rho}\cdot$factor and $c_\omega = \sqrt{A/(\rho C)}\cdot$factor.
    Both branches are evaluated on clamped arguments, so values and gradients are finite
    for every w > 0.

    Arguments:
        w: Womersley number $r\sqrt{\omega/\nu}$ (dimensionless), > 0.

    Returns:
        The complex factor, same shape as `w`.
    """
    w = jnp.asarray(w)
    w_lo = jnp.minimum(w, 3.0)
    w_hi = jnp.maximum(w, 2.0)
    # low: i w²/8 + w⁴/48;  boundary layer: 1 − (2/(√i w))(1 + 1/(2w)) = 1 − a/√2 + i a/√2
    f_lo = _sqrt_upper_right(w_lo**4 / 48.0, w_lo**2 / 8.0)
    a = (2.0 / w_hi) * (1.0 + 0.5 / w_hi) * math.sqrt(0.5)
    f_hi = _sqrt_upper_right(1.0 - a, a)
    blend = (3.0 - w) * f_lo + (w - 2.0) * f_hi
    return jnp.where(w > 3.0, f_hi, jnp.where(w > 2.0, blend, f_lo))


def _sqrt_upper_right(x: Array, y: Array) -> Array:
    """Principal √(x + iy) for x ≥ 0, y > 0 (cheaper than the general complex sqrt)."""
    re = jnp.sqrt(0.5 * (jnp.hypot(x, y) + x))
    return jax.lax.complex(re, 0.5 * y / re)


def segment_impedance(
    omega: Float[ArrayLike, "..."],
    r: Float[ArrayLike, "..."],
    length: Float[ArrayLike, "..."],
    mu: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
    z_load: Complex[ArrayLike, "..."],
    rho: float = RHO_BLOOD,
) -> Complex[Array, "..."]:
    """Input impedance of one uniform, compliant segment closed by `z_load` (eqs. 15–16).

    For ω > 0 the transmission formula (eq. 15 / 39A) with g_ω, c_ω from
    [`womersley_factor`][cte_jax.tree.womersley_factor] and C = 3A/(2·Eh/r) (eq. 32A);
    for ω = 0 Poiseuille, 8μℓ/(πr⁴) + Z_L (eq. 16). Time dependence e^{+iωt}. All
    arguments broadcast against each other.

    Arguments:
        omega: Angular frequency ω (rad/s), ≥ 0.
        r: Segment radius (cm).
        length: Segment length ℓ (cm).
        mu: Viscosity μ* in the segment (g cm⁻¹ s⁻¹).
        ehr: Wall stiffness Eh/r (g cm⁻¹ s⁻²).
        z_load: Impedance at the segment's distal end (g cm⁻⁴ s⁻¹).
        rho: Blood density (g cm⁻³).

    Returns:
        Z(0, ω) at the segment's inlet (g cm⁻⁴ s⁻¹), complex, broadcast shape.
    """
    omega = jnp.asarray(omega, dtype=float)
    r = jnp.asarray(r)
    area = jnp.pi * r**2
    compliance = 1.5 * area / ehr
    dc = omega <= 0.0
    omega_ac = jnp.where(dc, 1.0, omega)  # double-where: keep the AC branch finite at DC
    w = jnp.sqrt(omega_ac) * (r * jnp.sqrt(rho / mu))
    factor = womersley_factor(w)
    inv_factor = 1.0 / factor
    g0 = jnp.sqrt(compliance * area / rho)  # g_ω = g0·factor
    c0 = jnp.sqrt(area / (compliance * rho))  # c_ω = c0·factor
    kappa = (omega_ac * length / c0) * inv_factor  # ωℓ/c_ω, Im κ ≤ 0
    # tan κ from u = e^{−2iκ} (|u| ≤ 1 for Im κ ≤ 0: no overflow for long, lossy tubes);
    # eq. 15 divided through by cos κ.
    u = jnp.exp(-2j * kappa)
    tan_k = -1j * (1.0 - u) / (1.0 + u)
    i_tan = 1j * tan_k
    z_ac = (i_tan * inv_factor / g0 + z_load) / (1.0 + i_tan * (g0 * factor) * z_load)
    z_dc = 8.0 * mu * length / (jnp.pi * r**4) + z_load
    return jnp.where(dc, z_dc, z_ac)


# --------------------------------------------------------------------------------------
# The tree
# --------------------------------------------------------------------------------------


def _as_float(x: ArrayLike) -> Array:
    """Converter of the tree's dynamic leaves: a floating-point array."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(float)


class StructuredTree(eqx.Module):
    """Parameters of one structured-tree outlet (a pytree: vmap over outlets, differentiate).

    Attributes:
        r_root: Radius of the tree's root segment (cm): the radius of the terminal large
            artery it closes.
        k1: Small-artery stiffness k1^sa (g cm⁻¹ s⁻²), Eh/r = k1 e^{k2 r} + k3 (eq. 8).
        k2: k2^sa (cm⁻¹).
        k3: k3^sa (g cm⁻¹ s⁻²).
        z_trm: Terminal impedance Z_trm closing every leaf (g cm⁻⁴ s⁻¹).
        alpha: Radius scale of the larger daughter (static).
        beta: Radius scale of the smaller daughter (static).
        r_min: Minimal radius (cm); a segment with r ≤ r_min is a leaf (static).
        rho: Blood density (g cm⁻³, static).
        mu: Large-artery viscosity μ_la (g cm⁻¹ s⁻¹, static), scaled by the Pries law.
        hematocrit: Hematocrit of the viscosity law (static).

    The five dynamic leaves may be scalars or arrays of a common (broadcast) shape, one
    value per outlet; the functions of this module map over that shape.
    """

    r_root: Float[Array, "*outlets"] = eqx.field(converter=_as_float)
    k1: Float[Array, "*outlets"] = eqx.field(converter=_as_float)
    k2: Float[Array, "*outlets"] = eqx.field(converter=_as_float)
    k3: Float[Array, "*outlets"] = eqx.field(converter=_as_float)
    z_trm: Float[Array, "*outlets"] = eqx.field(converter=_as_float)
    alpha: float = eqx.field(static=True, default=ALPHA)
    beta: float = eqx.field(static=True, default=BETA)
    r_min: float = eqx.field(static=True, default=R_MIN)
    rho: float = eqx.field(static=True, default=RHO_BLOOD)
    mu: float = eqx.field(static=True, default=MU_BLOOD)
    hematocrit: float = eqx.field(static=True, default=HEMATOCRIT)

    def __check_init__(self):
        if not (0.0 < self.beta <= self.alpha < 1.0):
            raise ValueError(
                f"need 0 < beta <= alpha < 1 for a terminating tree, got alpha={self.alpha!r},"
                f" beta={self.beta!r}"
            )
        if not self.r_min > 0.0:
            raise ValueError(f"r_min must be positive, got {self.r_min!r} cm")

    @classmethod
    def normotensive(cls, r_root: ArrayLike, **static: float) -> StructuredTree:
        """The normotensive tree of Colebank et al. 2021 (Table 2): k^sa = (2.5e7, −15,
        8e5), Z_trm = 1e5, α = 0.88, β = 0.68, r_min = 0.00075 cm.

        Arguments:
            r_root: Root radius (cm), scalar or one per outlet.
            **static: Overrides of the static fields (alpha, beta, r_min, rho, mu,
                hematocrit).

        Returns:
            A `StructuredTree` whose leaves broadcast to the shape of `r_root`.
        """
        r_root = jnp.asarray(r_root, dtype=float)
        k1, k2, k3 = NORMOTENSIVE_KSA

        def full(v):
            return jnp.full(r_root.shape, v, dtype=float)

        return cls(r_root, full(k1), full(k2), full(k3), full(NORMOTENSIVE_ZTRM), **static)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Common broadcast shape of the dynamic leaves (() for a single tree)."""
        return jnp.broadcast_shapes(
            *(jnp.shape(x) for x in (self.r_root, self.k1, self.k2, self.k3, self.z_trm))
        )

    def broadcast(self) -> StructuredTree:
        """The same trees with every dynamic leaf broadcast to `batch_shape` (for `vmap`)."""
        shape = self.batch_shape
        return eqx.tree_at(
            lambda t: (t.r_root, t.k1, t.k2, t.k3, t.z_trm),
            self,
            [
                jnp.broadcast_to(x, shape)
                for x in (self.r_root, self.k1, self.k2, self.k3, self.z_trm)
            ],
        )


class TreeDepth(NamedTuple):
    """Static size of the self-similar table.

    Attributes:
        generations: Deepest generation G = a + b held by the table (≥ 0).
        beta: Deepest b held by the table, B (≥ 0).
    """

    generations: int
    beta: int


def _depth_to_leaf(r_root: float, scale: float, r_min: float) -> int:
    """Smallest n with scale**n · r_root ≤ r_min (host)."""
    n = 0
    while scale**n * r_root > r_min:
        n += 1
    return n


def depth_bounds(
    r_root_max: float, alpha: float = ALPHA, beta: float = BETA, r_min: float = R_MIN
) -> TreeDepth:
    """Static table depths that hold every tree with root radius up to `r_root_max` (host).

    Every existing node (a, b) of such a tree has a + b ≤ a* and b ≤ b*, where a* and b*
    are the smallest integers with α^{a*} r_root ≤ r_min and β^{b*} r_root ≤ r_min
    (a node exists only if a parent has r > r_min, and β ≤ α). One level of margin is
    added to each against rounding between host and device.

    Arguments:
        r_root_max: Upper bound of the root radius (cm).
        alpha: Radius scale of the larger daughter (0 < β ≤ α < 1).
        beta: Radius scale of the smaller daughter.
        r_min: Minimal radius (cm).

    Returns:
        A [`TreeDepth`][cte_jax.tree.TreeDepth].

    Raises:
        ValueError: for a non-finite or non-positive bound.
    """
    r_root_max = float(r_root_max)
    if not (math.isfinite(r_root_max) and r_root_max > 0.0):
        raise ValueError(f"r_root upper bound must be positive and finite, got {r_root_max!r}")
    g = _depth_to_leaf(r_root_max, alpha, r_min)
    b = _depth_to_leaf(r_root_max, beta, r_min)
    return TreeDepth(generations=g + 1, beta=min(b + 1, g + 1))


def tree_table_stats(
    r_root: float, alpha: float = ALPHA, beta: float = BETA, r_min: float = R_MIN
) -> tuple[int, int, int]:
    """Size of one tree's self-similar table, counted on the host.

    A node (a, b) exists if it is the root or one of its parents (a − 1, b), (a, b − 1)
    exists and is not a leaf (r > r_min); radii are α^a·β^b·r_root, evaluated in that
    order as in the table.

    Arguments:
        r_root: Root radius (cm), a Python float.
        alpha: Radius scale of the larger daughter.
        beta: Radius scale of the smaller daughter.
        r_min: Minimal radius (cm).

    Returns:
        `(n_segments, alpha_max, beta_max)`: the number of distinct (a, b) segments,
        leaves included (what the reference reports as its tree's vessel count), and the
        deepest a and b reached.
    """
    r_root = float(r_root)
    depth = depth_bounds(r_root, alpha, beta, r_min)

    def radius(a: int, b: int) -> float:
        return (alpha**a * beta**b) * r_root

    exists: set[tuple[int, int]] = {(0, 0)}
    for g in range(1, depth.generations + 1):
        for b in range(0, g + 1):
            a = g - b
            from_a = a > 0 and (a - 1, b) in exists and radius(a - 1, b) > r_min
            from_b = b > 0 and (a, b - 1) in exists and radius(a, b - 1) > r_min
            if from_a or from_b:
                exists.add((a, b))
    return len(exists), max(a for a, _ in exists), max(b for _, b in exists)


def harmonic_frequencies(
    n_harmonics: int, period: float = PERIOD, convention: Convention = CONSISTENT
) -> Float[Array, " n_harmonics"]:
    """Angular frequencies (rad/s) at which harmonics j = 0 … n−1 of `period` are evaluated.

    ω_j = 2πj / (s·T) with s = `convention.harmonic_time_scale` (1 physically; 10 in the
    reference, DESIGN.md §4 item 4).

    Arguments:
        n_harmonics: Number of harmonics n (static).
        period: Period T (s).
        convention: Supplies the time scale s.

    Returns:
        ω_j, shape [n].
    """
    scale = convention.harmonic_time_scale * period
    if isinstance(scale, jax.core.Tracer):
        return 2.0 * jnp.pi * jnp.arange(n_harmonics, dtype=float) / scale
    # On the host (no compilation), as XLA evaluates the expression above for a
    # concrete scale: a product with the reciprocal 1/scale; the same bits.
    return device_array(2.0 * np.pi * np.arange(n_harmonics, dtype=float) * (1.0 / scale))


def _scale_table(depth: TreeDepth, alpha: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Host table of α^a β^b at (g, b) = (a + b, b) and the mask of valid nodes (a ≥ 0)."""
    n_g, n_b = depth.generations + 1, depth.beta + 1
    scale = np.ones((n_g, n_b))
    valid = np.zeros((n_g, n_b), dtype=bool)
    for g in range(n_g):
        for b in range(n_b):
            a = g - b
            if a >= 0:
                scale[g, b] = alpha**a * beta**b
                valid[g, b] = True
            else:
                scale[g, b] = beta**b  # placeholder radius for a node that cannot exist
    return scale, valid


def _single_tree_impedance(
    tree: StructuredTree,
    omega: Float[Array, " F"],
    convention: Convention,
    depth: TreeDepth,
    table: bool = False,
) -> Complex[Array, " F"] | tuple[Complex[Array, "G B F"], Float[Array, "G B"]]:
    """Root impedance of one tree (scalar leaves) at the frequencies `omega`; with
    `table` the impedance of every node, [G+1, B+1, F] (row g, column b: node
    (g − b, b)), and the nodes' radii instead (keep F small: the table is not reduced)."""
    scale_np, valid_np = _scale_table(depth, tree.alpha, tree.beta)
    scale = jnp.asarray(scale_np)
    omega = jnp.asarray(omega, dtype=float)

    z_trm = jnp.asarray(tree.z_trm, dtype=float)
    if convention.leaf_impedance == "zterm":
        z_leaf_ac = z_trm
    elif convention.leaf_impedance == "zterm_dc_only":
        z_leaf_ac = jnp.asarray(convention.leaf_impedance_ac, dtype=float)
    else:
        raise ValueError(f"unknown leaf impedance rule {convention.leaf_impedance!r}")
    z_leaf = jnp.where(omega <= 0.0, z_trm, z_leaf_ac).astype(complex)  # [F]

    # No node that exists has r ≤ β·r_min (its parent has r > r_min): clamping the radius
    # there changes nothing real and keeps absent nodes finite (and their gradients zero).
    r_floor = tree.beta * tree.r_min

    def generation(z_next, scale_g):
        # z_next[b]: impedance of node (g + 1 − b, b); row B + 1 is padding.
        r = scale_g * tree.r_root  # [B+1]
        leaf = r <= tree.r_min
        r_seg = jnp.maximum(r, r_floor)
        length = segment_length(r_seg, convention)
        mu = blood_viscosity(r_seg, tree.mu, tree.hematocrit, convention)
        ehr = stiffness(r_seg, tree.k1, tree.k2, tree.k3)
        z_a, z_b = z_next[:-1], z_next[1:]  # daughters (a + 1, b) and (a, b + 1)
        z_parallel = z_a * z_b / (z_a + z_b)
        z_load = jnp.where(leaf[:, None], z_leaf[None, :], z_parallel)
        z = segment_impedance(
            omega[None, :],
            r_seg[:, None],
            length[:, None],
            mu[:, None],
            ehr[:, None],
            z_load,
            tree.rho,
        )
        return jnp.concatenate([z, z_leaf[None, :]], axis=0), (z if table else None)

    z_init = jnp.broadcast_to(z_leaf, (depth.beta + 2, omega.shape[0]))
    z_top, z_rows = jax.lax.scan(jax.checkpoint(generation), z_init, scale[::-1])
    z_root = z_top[0]

    # A node on the table's outer boundary (deepest generation, or b = B) that is not a
    # leaf means the static depth was too small for this r_root: poison the result.
    boundary = np.zeros_like(valid_np)
    boundary[-1, :] = True
    boundary[:, -1] = True
    boundary &= valid_np
    truncated = jnp.any(jnp.asarray(boundary) & (scale * tree.r_root > tree.r_min))
    if table:
        return jnp.where(truncated, jnp.nan, z_rows[::-1]), scale * tree.r_root
    return jnp.where(truncated, jnp.nan, z_root)


def _resolve_depth(tree: StructuredTree, max_depth: TreeDepth | tuple[int, int] | None):
    if max_depth is not None:
        g, b = (int(x) for x in max_depth)
        if g < 0 or b < 0:
            raise ValueError(f"max_depth must be non-negative, got {max_depth!r}")
        return TreeDepth(g, min(b, g))
    try:
        r_max = float(np.max(np.asarray(tree.r_root)))
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        raise ValueError(
            "r_root is traced (inside jit/vmap/grad): pass a static max_depth, e.g. "
            "max_depth=depth_bounds(r_root_upper_bound, alpha, beta, r_min)"
        ) from None
    return depth_bounds(r_max, tree.alpha, tree.beta, tree.r_min)


def input_impedance(
    tree: StructuredTree,
    omega: Float[ArrayLike, " F"],
    *,
    convention: Convention = CONSISTENT,
    max_depth: TreeDepth | tuple[int, int] | None = None,
) -> Complex[Array, "*outlets F"]:
    """Input impedance Z(ω) at the root of a structured tree, at arbitrary frequencies.

    Fills the self-similar table (eqs. 15–16 per segment, parallel daughters) with one
    `lax.scan` step per generation, all frequencies at once. Jittable, vmappable and
    differentiable in the tree's leaves (r_root, k1, k2, k3, z_trm).

    Arguments:
        tree: The tree; if its leaves are arrays, one tree per element (mapped).
        omega: Angular frequencies ω ≥ 0 (rad/s), shape [F]. ω = 0 gives the
            Poiseuille (DC) value with Z_trm at the leaves; every ω > 0 uses the
            convention's leaf rule.
        convention: Leaf rule, length law and viscosity law (the harmonic time scale is
            not used here: `omega` is taken as given).
        max_depth: Static table size (G, B) (a [`TreeDepth`][cte_jax.tree.TreeDepth]).
            Default: [`depth_bounds`][cte_jax.tree.depth_bounds] of the largest
            `r_root`, which must then be concrete (not traced). Too small a depth for a
            given r_root gives NaN for that tree.

    Returns:
        Z(ω) (g cm⁻⁴ s⁻¹), complex, shape `tree.batch_shape + [F]`; time dependence
        e^{+iωt}.

    Raises:
        ValueError: when `max_depth` is needed but `r_root` is traced, or is negative.
    """
    depth = _resolve_depth(tree, max_depth)
    omega = jnp.atleast_1d(jnp.asarray(omega, dtype=float))
    return _impedance(tree, omega, convention, depth)


@eqx.filter_jit
def _impedance(
    tree: StructuredTree, omega: Float[Array, " F"], convention: Convention, depth: TreeDepth
) -> Complex[Array, "*outlets F"]:
    """Compiled core of `input_impedance` (cached per static configuration and shapes)."""
    batch = tree.batch_shape
    if not batch:
        return _single_tree_impedance(tree, omega, convention, depth)
    flat = jax.tree_util.tree_map(lambda x: x.reshape(-1), tree.broadcast())
    z = jax.vmap(lambda t: _single_tree_impedance(t, omega, convention, depth))(flat)
    return z.reshape(*batch, omega.shape[0])


def root_impedance(
    tree: StructuredTree,
    n_harmonics: int,
    period: float = PERIOD,
    *,
    convention: Convention = CONSISTENT,
    max_depth: TreeDepth | tuple[int, int] | None = None,
) -> Complex[Array, "*outlets n_harmonics"]:
    """Root impedance Z_j for the harmonics j = 0 … n−1 of the period `period`.

    Harmonic j is evaluated at ω_j = 2πj / (s·T), s = `convention.harmonic_time_scale`
    (see [`harmonic_frequencies`][cte_jax.tree.harmonic_frequencies]); with
    `COLEBANK2021` this reproduces the reference's Z(ω_j) (its quirk ω_j = 2πj/8.5 for
    T = 0.85 s), with `CONSISTENT` it is the impedance at the physical harmonics.
    Z_0 is the DC (Poiseuille) resistance of the tree with Z_trm at its leaves (eq. 16).

    Arguments:
        tree: The tree (or a batch of trees, see
            [`input_impedance`][cte_jax.tree.input_impedance]).
        n_harmonics: Number of harmonics n (static).
        period: Period T (s).
        convention: Convention set (harmonic time scale, leaf rule, length and viscosity
            laws).
        max_depth: Static table size; see `input_impedance`.

    Returns:
        Z_j (g cm⁻⁴ s⁻¹), complex, shape `tree.batch_shape + [n]`, time dependence
        e^{+iω t} (Im Z > 0 inductive). Negative harmonics are the complex conjugates.
    """
    omega = harmonic_frequencies(n_harmonics, period, convention)
    return input_impedance(tree, omega, convention=convention, max_depth=max_depth)


def admittance_kernel(
    tree: StructuredTree,
    n_steps: int,
    period: float = PERIOD,
    *,
    convention: Convention = CONSISTENT,
    max_depth: TreeDepth | tuple[int, int] | None = None,
) -> Float[Array, "*outlets n_steps"]:
    r"""Time-domain admittance kernel y_m, m = 0 … K−1, of one period sampled at dt = T/K.

    **Normalisation** (DESIGN.md §4 item 5): with p^n the outlet pressure at t = n·dt
    (periodic in n with period K), the outlet flow is the circular convolution

    $$q^n = dt \sum_{m=0}^{K-1} y_m\, p^{n-m} \qquad (dt = T/K),$$

    i.e. $y_m = \frac{1}{T}\sum_{j=-K/2}^{K/2} Y_j e^{+2\pi i j m/K}$ with
    $Y_j = 1/Z_j$, $Y_{-j} = \overline{Y_j}$ (real part only at the Nyquist harmonic),
    so `y = irfft(1/Z)/dt` (numpy's `irfft`, which carries the 1/K). Consequences:
    $dt\sum_m y_m = 1/Z_0$ (DC admittance), and a pressure harmonic
    $p^n = \Re(P e^{i\omega_j n\,dt})$, ω_j = 2πj/T, gives exactly
    $q^n = \Re(Y_j P e^{i\omega_j n\,dt})$. y has units of admittance per time,
    cm⁴ g⁻¹ (= cm⁴ s g⁻¹ / s); q in cm³/s for p in g cm⁻¹ s⁻².

    The reference's kernel (Olufsen's `impedance` routine) is the same formula in its
    scaled units; with `COLEBANK2021` the harmonic Z_j is evaluated at 2πj/(10 T)
    (DESIGN.md §4 item 4) but still used as harmonic j of T.

    Arguments:
        tree: The tree (or a batch of trees, see
            [`input_impedance`][cte_jax.tree.input_impedance]).
        n_steps: K, samples per period (static); harmonics 0 … K//2 are computed.
        period: Period T (s).
        convention: Convention set.
        max_depth: Static table size; see `input_impedance`.

    Returns:
        y (cm⁴ g⁻¹), real, shape `tree.batch_shape + [K]`.
    """
    n_steps = int(n_steps)
    if n_steps < 2:
        raise ValueError(f"need at least 2 samples per period, got {n_steps}")
    z = root_impedance(tree, n_steps // 2 + 1, period, convention=convention, max_depth=max_depth)
    dt = period / n_steps
    return jnp.fft.irfft(1.0 / z, n=n_steps, axis=-1) / dt
