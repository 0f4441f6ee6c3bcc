r"""Wave intensity analysis (WIA) at a vessel location (paper eqs. 24–27).

All functions are pure JAX functions of arrays: jittable, vmappable and
differentiable. **Time is axis 0**; any trailing axes (locations, vessels, a batch)
broadcast against the per-vessel parameters `area0` and `ehr`. The samples must
cover exactly one period uniformly (the last period of a periodic steady state),
so the sampling interval is δt = T / n_samples.

Units are cgs: p in dyn/cm², q in cm³/s, A in cm², u = q/A in cm/s, c in cm/s,
Eh/r0 in dyn/cm², ρ in g/cm³. Wave intensities (eq. 26) are in
dyn cm⁻² s⁻¹ · cm s⁻² = g s⁻⁵ (= erg cm⁻² s⁻³; 1 g s⁻⁵ = 10⁻³ W m⁻² s⁻²).

**Differencing.** δx_i = x_{i+1} − x_i over consecutive samples. With
`"periodic"` differencing (the default) the last increment wraps around,
δx_{n−1} = x_0 − x_{n−1}, so that every sample of the period carries one increment
and Σ δx = 0. With `"open"` differencing the last increment is set to zero: the
n − 1 increments of the samples as given (what the authors' WIA script does, with
MATLAB `diff`); arrays keep their length n.

**Two definitions**, selected by
[`Convention.wia_definition`][cte_jax.Convention]:

- `"eq27"` (the [`CONSISTENT`][cte_jax.CONSISTENT] default): the wave speed of the
  vessel's own wall law (eq. 7), $c = \sqrt{\tfrac{2}{3\rho}\tfrac{Eh}{r_0}}\,
  (A/A_0)^{1/4}$ ([`cte_jax.wall.wave_speed`][cte_jax.wall.wave_speed]; the paper's
  eq. 25 drops the 4/3 of eq. 7), evaluated at the interval mid-point
  (c_i + c_{i+1})/2; the split of eq. 24; and eq. 27 read as the text says,
  $\mathcal R = \sum_{\delta p^->0}\delta p^- \big/ \sum_{\delta p^+>0}\delta p^+$
  (sum of backward over sum of forward compression wavefronts).
- `"reference_script"` ([`COLEBANK2021`][cte_jax.COLEBANK2021], DESIGN.md §7): the
  authors' script. p is the printed pressure (with the 2.22605 mmHg offset) in
  dyn/cm², u = q/A, $c = \sqrt{0.5\,f\,\sqrt{A/A_0}}$ with f = Eh/r0 (no 1/ρ, no 4/3:
  dimensionally a pressure, used as a speed), evaluated at the first sample of each
  interval, the split of eq. 24 with ρ = 1.055, cumulative waves
  $P^\pm_i = p_0 + \sum_{k\le i}\delta p^\pm_k$ and
  $\mathcal R = \sum_{i:\,\delta p^+_i>0} P^-_i \big/ \sum_{i:\,\delta p^+_i>0} P^+_i$.
  With open differencing it reproduces 0.466 / 0.758 / 0.696 (MPA / LPA / RPA, at the
  vessel mid-points) on the reference's normotensive waveforms, against Table 4's
  0.47 / 0.76 / 0.89: no definition found reproduces the printed RPA value.

Wave classes (paper, after eq. 25): forward compression (FCW, δp⁺ > 0), forward
expansion (FEW, δp⁺ < 0), backward compression (BCW, δp⁻ > 0), backward expansion
(BEW, δp⁻ < 0). Forward intensities are ≥ 0 and backward ones ≤ 0.
"""

from __future__ import annotations

from typing import Any, Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..conventions import CONSISTENT, Convention, get_convention
from ..units import MMHG, PERIOD, RHO_BLOOD
from ..wall import wave_speed as wall_wave_speed

WIADefinition = Literal["eq27", "reference_script"]
Differencing = Literal["periodic", "open"]

LOCATIONS: dict[str, int] = {"inlet": 0, "mid": 1, "outlet": 2}
"""Index of each recorded location along axis 1 of [time, 3, vessels] waveforms."""


class WaveIntensity(eqx.Module):
    """Result of a wave intensity analysis; every array has time on axis 0.

    Attributes:
        dp_forward: Forward pressure wavefront δp⁺ (dyn/cm²), eq. 24.
        dp_backward: Backward pressure wavefront δp⁻ (dyn/cm²), eq. 24.
        du_forward: Forward velocity wavefront δu⁺ (cm/s), eq. 24.
        du_backward: Backward velocity wavefront δu⁻ (cm/s), eq. 24.
        intensity_forward: Time-normalised forward intensity
            (δp⁺/δt)(δu⁺/δt) (g s⁻⁵), eq. 26.
        intensity_backward: Time-normalised backward intensity
            (δp⁻/δt)(δu⁻/δt) (g s⁻⁵), eq. 26.
        wave_speed: Wave speed used for each increment (cm/s; for the
            `"reference_script"` definition, the script's √(0.5 f √(A/A0))).
        p0: Pressure at the first sample, p(t0) (dyn/cm², including any offset),
            the start of the cumulative waves P±; shape of one time slice.
        dt: Sampling interval δt = T/n (s).
        increment: δp, δu per interval (dyn/cm², cm/s): the two arrays split.
    """

    dp_forward: Float[Array, "T ..."]
    dp_backward: Float[Array, "T ..."]
    du_forward: Float[Array, "T ..."]
    du_backward: Float[Array, "T ..."]
    intensity_forward: Float[Array, "T ..."]
    intensity_backward: Float[Array, "T ..."]
    wave_speed: Float[Array, "T ..."]
    p0: Float[Array, "..."]
    dt: Float[Array, ""]
    increment: tuple[Float[Array, "T ..."], Float[Array, "T ..."]]

    def cumulative_pressure(self) -> tuple[Float[Array, "T ..."], Float[Array, "T ..."]]:
        """Cumulative waves P±_i = p(t0) + Σ_{k≤i} δp±_k (dyn/cm²).

        Returns:
            (P⁺, P⁻), each with the shape of `dp_forward`.
        """
        return (
            self.p0 + jnp.cumsum(self.dp_forward, axis=0),
            self.p0 + jnp.cumsum(self.dp_backward, axis=0),
        )


class WaveClasses(eqx.Module):
    """Wave intensities split by class; each array is zero outside its class.

    Attributes:
        fcw: Forward compression intensity (δp⁺ > 0), g s⁻⁵, ≥ 0.
        few: Forward expansion intensity (δp⁺ < 0), g s⁻⁵, ≥ 0.
        bcw: Backward compression intensity (δp⁻ > 0), g s⁻⁵, ≤ 0.
        bew: Backward expansion intensity (δp⁻ < 0), g s⁻⁵, ≤ 0.
    """

    fcw: Float[Array, "T ..."]
    few: Float[Array, "T ..."]
    bcw: Float[Array, "T ..."]
    bew: Float[Array, "T ..."]

    def peak(self) -> WaveClasses:
        """Signed value of largest magnitude of each class over time (g s⁻⁵)."""

        def pk(x: Array) -> Array:
            i = jnp.argmax(jnp.abs(x), axis=0)
            return jnp.take_along_axis(x, i[None], axis=0)[0]

        return WaveClasses(pk(self.fcw), pk(self.few), pk(self.bcw), pk(self.bew))

    def energy(self, dt: ArrayLike) -> WaveClasses:
        """Time integral Σ WI·δt of each class (g s⁻⁴ = erg cm⁻² s⁻²)."""
        return WaveClasses(
            *(jnp.sum(x, axis=0) * dt for x in (self.fcw, self.few, self.bcw, self.bew))
        )


def increments(x: Float[ArrayLike, "T ..."], *, differencing: Differencing = "periodic") -> Array:
    """Increments δx_i = x_{i+1} − x_i along axis 0.

    Arguments:
        x: Samples over one period, time on axis 0.
        differencing: `"periodic"`: the last increment wraps around to the first
            sample, x_0 − x_{n−1}. `"open"`: the last increment is 0 (only the n − 1
            increments between the given samples).

    Returns:
        δx, same shape as `x`.
    """
    x = jnp.asarray(x)
    d = jnp.roll(x, -1, axis=0) - x
    if differencing == "open":
        d = d.at[-1].set(0.0)
    elif differencing != "periodic":
        raise ValueError(f"differencing must be 'periodic' or 'open', got {differencing!r}")
    return d


def split_waves(
    dp: Float[ArrayLike, "..."],
    du: Float[ArrayLike, "..."],
    c: Float[ArrayLike, "..."],
    rho: float = RHO_BLOOD,
) -> tuple[Array, Array, Array, Array]:
    """Forward/backward wavefronts of eq. 24.

    δp± = (δp ± ρ c δu)/2,  δu± = (δu ± δp/(ρ c))/2.

    Arguments:
        dp: Pressure increments (dyn/cm²).
        du: Velocity increments (cm/s).
        c: Wave speed (cm/s).
        rho: Blood density (g/cm³).

    Returns:
        (δp⁺, δp⁻, δu⁺, δu⁻), broadcast shape of the inputs.
    """
    dp, du, c = jnp.asarray(dp), jnp.asarray(du), jnp.asarray(c)
    z = rho * c
    return (dp + z * du) / 2, (dp - z * du) / 2, (du + dp / z) / 2, (du - dp / z) / 2


def vessel_wave_speed(
    area: Float[ArrayLike, "..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
    *,
    definition: WIADefinition = "eq27",
    rho: float = RHO_BLOOD,
) -> Array:
    """Wave speed used by the WIA (cm/s).

    Arguments:
        area: Cross-sectional area A (cm²).
        area0: Reference area A0 = π r0² (cm²).
        ehr: Wall stiffness Eh/r0 of the vessel (dyn/cm², eq. 8).
        definition: `"eq27"`: the wall law's c = √((2/3)(Eh/r0)/ρ)(A/A0)^¼ (eq. 7,
            [`cte_jax.wall.wave_speed`][cte_jax.wall.wave_speed]). `"reference_script"`:
            √(0.5 (Eh/r0) √(A/A0)) as in the authors' script (DESIGN.md §7).
        rho: Blood density (g/cm³), used by `"eq27"` only.

    Returns:
        c, broadcast shape of the inputs.
    """
    if definition == "eq27":
        return wall_wave_speed(area, area0, ehr, rho)
    if definition == "reference_script":
        return jnp.sqrt(0.5 * jnp.asarray(ehr) * jnp.sqrt(jnp.asarray(area) / area0))
    raise ValueError(f"unknown WIA definition {definition!r}; use 'eq27' or 'reference_script'")


def wave_intensity(
    p: Float[ArrayLike, "T ..."],
    u: Float[ArrayLike, "T ..."],
    c: Float[ArrayLike, "T ..."],
    *,
    period: float | Float[ArrayLike, ""] = PERIOD,
    rho: float = RHO_BLOOD,
    differencing: Differencing = "periodic",
    speed_sample: Literal["midpoint", "start"] = "midpoint",
) -> WaveIntensity:
    """Wave intensity analysis of given p, u and c samples (eqs. 24, 26).

    Arguments:
        p: Pressure over one period (dyn/cm²), time on axis 0.
        u: Mean velocity q/A (cm/s), same shape.
        c: Wave speed at each sample (cm/s), broadcastable to `p`.
        period: Duration T covered by the samples (s); δt = T / n_samples.
        rho: Blood density (g/cm³).
        differencing: `"periodic"` or `"open"`, see
            [`increments`][cte_jax.analysis.wia.increments].
        speed_sample: Wave speed of an interval: `"midpoint"`, (c_i + c_{i+1})/2;
            `"start"`, c_i.

    Returns:
        A [`WaveIntensity`][cte_jax.analysis.wia.WaveIntensity].
    """
    p = jnp.asarray(p)
    u = jnp.asarray(u)
    c = jnp.broadcast_to(jnp.asarray(c), p.shape)
    n = p.shape[0]
    dt = jnp.asarray(period / n)
    dp = increments(p, differencing=differencing)
    du = increments(u, differencing=differencing)
    if speed_sample == "midpoint":
        cc = 0.5 * (c + jnp.roll(c, -1, axis=0))
    elif speed_sample == "start":
        cc = c
    else:
        raise ValueError(f"speed_sample must be 'midpoint' or 'start', got {speed_sample!r}")
    dpf, dpb, duf, dub = split_waves(dp, du, cc, rho)
    return WaveIntensity(
        dp_forward=dpf,
        dp_backward=dpb,
        du_forward=duf,
        du_backward=dub,
        intensity_forward=dpf * duf / dt**2,
        intensity_backward=dpb * dub / dt**2,
        wave_speed=cc,
        p0=p[0],
        dt=dt,
        increment=(dp, du),
    )


def wave_intensity_analysis(
    p: Float[ArrayLike, "T ..."],
    q: Float[ArrayLike, "T ..."],
    area: Float[ArrayLike, "T ..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
    *,
    convention: str | Convention = CONSISTENT,
    period: float | Float[ArrayLike, ""] = PERIOD,
    rho: float = RHO_BLOOD,
    p_offset: float = 0.0,
) -> WaveIntensity:
    """Wave intensity analysis at a vessel location from p, q, A (eqs. 24–26).

    The definition and the differencing come from `convention`
    (`wia_definition`, `wia_differencing`): the wall-law wave speed at interval
    mid-points for `"eq27"`, the script's speed at interval starts for
    `"reference_script"` (see the module docstring).

    Arguments:
        p: Pressure (dyn/cm²), time on axis 0 ([T], [T, V], [T, 3, V], …).
        q: Flow (cm³/s), same shape.
        area: Cross-sectional area (cm²), same shape.
        area0: Reference area A0 = π r0² (cm²), broadcastable to one time slice.
        ehr: Wall stiffness Eh/r0 (dyn/cm², eq. 8), broadcastable like `area0`.
        convention: A [`Convention`][cte_jax.Convention] or its name.
        period: Duration T of the samples (s).
        rho: Blood density (g/cm³).
        p_offset: Constant added to `p` (dyn/cm²). Only the cumulative waves P± of
            the `"reference_script"` R depend on it: pass
            `convention.pressure_offset_mmhg · MMHG` if `p` excludes the reference's
            print offset (the files in `reference/` include it).

    Returns:
        A [`WaveIntensity`][cte_jax.analysis.wia.WaveIntensity].
    """
    conv = get_convention(convention)
    definition = conv.wia_definition
    c = vessel_wave_speed(area, area0, ehr, definition=definition, rho=rho)
    u = jnp.asarray(q) / jnp.asarray(area)
    return wave_intensity(
        jnp.asarray(p) + p_offset,
        u,
        c,
        period=period,
        rho=rho,
        differencing=conv.wia_differencing,
        speed_sample="midpoint" if definition == "eq27" else "start",
    )


def classify_waves(w: WaveIntensity) -> WaveClasses:
    """Split the intensities into FCW, FEW, BCW and BEW (paper, after eq. 25).

    Arguments:
        w: A [`WaveIntensity`][cte_jax.analysis.wia.WaveIntensity].

    Returns:
        [`WaveClasses`][cte_jax.analysis.wia.WaveClasses]: compression where
        δp± > 0, expansion where δp± < 0.
    """
    f, b = w.intensity_forward, w.intensity_backward
    zero = jnp.zeros_like(f)
    return WaveClasses(
        fcw=jnp.where(w.dp_forward > 0, f, zero),
        few=jnp.where(w.dp_forward < 0, f, zero),
        bcw=jnp.where(w.dp_backward > 0, b, zero),
        bew=jnp.where(w.dp_backward < 0, b, zero),
    )


def reflection_coefficient_eq27(
    dp_forward: Float[ArrayLike, "T ..."], dp_backward: Float[ArrayLike, "T ..."]
) -> Array:
    """R = Σ backward compression / Σ forward compression wavefronts (eq. 27).

    R = Σ_{δp⁻>0} δp⁻ / Σ_{δp⁺>0} δp⁺, sums over time (axis 0).

    Arguments:
        dp_forward: δp⁺ (dyn/cm²).
        dp_backward: δp⁻ (dyn/cm²).

    Returns:
        R (dimensionless), one value per trailing index.
    """
    dpf, dpb = jnp.asarray(dp_forward), jnp.asarray(dp_backward)
    bcw = jnp.sum(jnp.where(dpb > 0, dpb, 0.0), axis=0)
    fcw = jnp.sum(jnp.where(dpf > 0, dpf, 0.0), axis=0)
    return bcw / fcw


def reflection_coefficient_reference(
    dp_forward: Float[ArrayLike, "T ..."],
    dp_backward: Float[ArrayLike, "T ..."],
    p0: Float[ArrayLike, "..."],
) -> Array:
    """The authors' script: R = Σ P⁻ / Σ P⁺ over samples with δp⁺ > 0 (DESIGN.md §7).

    P±_i = p0 + Σ_{k≤i} δp±_k are the cumulative waves.

    Arguments:
        dp_forward: δp⁺ (dyn/cm²).
        dp_backward: δp⁻ (dyn/cm²).
        p0: Pressure at the first sample (dyn/cm², with the print offset).

    Returns:
        R (dimensionless), one value per trailing index.
    """
    dpf, dpb = jnp.asarray(dp_forward), jnp.asarray(dp_backward)
    pf = p0 + jnp.cumsum(dpf, axis=0)
    pb = p0 + jnp.cumsum(dpb, axis=0)
    mask = dpf > 0
    return jnp.sum(jnp.where(mask, pb, 0.0), axis=0) / jnp.sum(jnp.where(mask, pf, 0.0), axis=0)


def reflection_coefficient(w: WaveIntensity, *, convention: str | Convention = CONSISTENT) -> Array:
    """Wave reflection coefficient R of a WIA result (eq. 27, Table 4).

    Arguments:
        w: A [`WaveIntensity`][cte_jax.analysis.wia.WaveIntensity] (from
            [`wave_intensity_analysis`][cte_jax.analysis.wia.wave_intensity_analysis] with the same convention).
        convention: `wia_definition` `"eq27"`:
            [`reflection_coefficient_eq27`][cte_jax.analysis.wia.reflection_coefficient_eq27];
            `"reference_script"`:
            [`reflection_coefficient_reference`][cte_jax.analysis.wia.reflection_coefficient_reference].

    Returns:
        R (dimensionless), one value per trailing index.
    """
    conv = get_convention(convention)
    if conv.wia_definition == "eq27":
        return reflection_coefficient_eq27(w.dp_forward, w.dp_backward)
    if conv.wia_definition == "reference_script":
        return reflection_coefficient_reference(w.dp_forward, w.dp_backward, w.p0)
    raise ValueError(f"unknown WIA definition {conv.wia_definition!r}")


def reflection_index(
    p: Float[ArrayLike, "T ..."],
    q: Float[ArrayLike, "T ..."],
    area: Float[ArrayLike, "T ..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
    *,
    convention: str | Convention = CONSISTENT,
    rho: float = RHO_BLOOD,
    p_offset: float = 0.0,
) -> Array:
    """R from waveforms in one call: [`wave_intensity_analysis`][cte_jax.analysis.wia.wave_intensity_analysis] then
    [`reflection_coefficient`][cte_jax.analysis.wia.reflection_coefficient].

    Arguments:
        p: Pressure (dyn/cm²), time on axis 0.
        q: Flow (cm³/s).
        area: Area (cm²).
        area0: Reference area (cm²).
        ehr: Wall stiffness Eh/r0 (dyn/cm²).
        convention: A [`Convention`][cte_jax.Convention] or its name.
        rho: Blood density (g/cm³).
        p_offset: Constant added to `p` (dyn/cm²), see `wave_intensity_analysis`.

    Returns:
        R (dimensionless), one value per trailing index.
    """
    w = wave_intensity_analysis(
        p, q, area, area0, ehr, convention=convention, rho=rho, p_offset=p_offset
    )
    return reflection_coefficient(w, convention=convention)


def location_waveforms(
    solution: Any, vessel: int | None = None, location: str | int | None = None
) -> tuple[Array, Array, Array]:
    """Thin, optional adapter: (p, q, A) of a solution-like object.

    Reads the attributes `p` (dyn/cm²), `q` (cm³/s) and `area` (or `A`, cm²) of
    `solution`, each [time, 3 (inlet, mid, outlet), vessels] over the last period
    (the layout of `cte_jax.Solution`), and optionally selects
    one vessel and/or one location.

    Arguments:
        solution: Any object with `p`, `q` and `area` or `A` attributes.
        vessel: Vessel index, or None for all.
        location: `"inlet"`, `"mid"`, `"outlet"` or 0/1/2, or None for all.

    Returns:
        (p, q, A) arrays.

    Raises:
        ValueError: for an unknown location name.
    """
    area = getattr(solution, "area", None)
    if area is None:
        area = solution.A
    arrays = [jnp.asarray(solution.p), jnp.asarray(solution.q), jnp.asarray(area)]
    if location is not None:
        if isinstance(location, str):
            if location not in LOCATIONS:
                raise ValueError(f"location must be one of {sorted(LOCATIONS)}, got {location!r}")
            location = LOCATIONS[location]
        arrays = [a[:, location] for a in arrays]
    if vessel is not None:
        arrays = [a[..., vessel] for a in arrays]
    return arrays[0], arrays[1], arrays[2]


def solution_wia(
    solution: Any,
    area0: Float[ArrayLike, " V"],
    ehr: Float[ArrayLike, " V"],
    *,
    vessel: int | None = None,
    location: str | int | None = "mid",
    convention: str | Convention = CONSISTENT,
    rho: float = RHO_BLOOD,
) -> WaveIntensity:
    """Thin, optional adapter: WIA of a solution-like object at a vessel location.

    Uses [`location_waveforms`][cte_jax.analysis.wia.location_waveforms]; the period
    is n·(t₁ − t₀) from `solution.t` when present (else T = 0.85 s), and the
    solution's `pressure_offset_mmhg` (when present) is added to p, so that the
    `"reference_script"` cumulative waves start from the reported pressure.

    Arguments:
        solution: E.g. a `cte_jax.Solution`.
        area0: Reference areas A0 of all vessels (cm²), [V] (e.g. `network.area0`).
        ehr: Wall stiffness Eh/r0 of all vessels (dyn/cm²), [V] (e.g. `model.ehr`).
        vessel: Vessel index, or None for all.
        location: Location (default the mid-point, as in Fig. 8), or None for all.
        convention: A [`Convention`][cte_jax.Convention] or its name.
        rho: Blood density (g/cm³).

    Returns:
        A [`WaveIntensity`][cte_jax.analysis.wia.WaveIntensity].
    """
    p, q, area = location_waveforms(solution, vessel, location)
    a0, e = jnp.asarray(area0), jnp.asarray(ehr)
    if vessel is not None:
        a0, e = a0[vessel], e[vessel]
    period = PERIOD
    t = getattr(solution, "t", None)
    if t is not None and jnp.shape(t)[0] > 1:
        period = (t[1] - t[0]) * jnp.shape(t)[0]
    offset = float(getattr(solution, "pressure_offset_mmhg", 0.0)) * MMHG
    return wave_intensity_analysis(
        p, q, area, a0, e, convention=convention, period=period, rho=rho, p_offset=offset
    )
