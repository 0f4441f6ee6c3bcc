r"""The simulation model: network + wall + friction + outlets + inflow (DESIGN.md §1).

A [`Model`][cte_jax.Model] is an `eqx.Module` pytree. Its array leaves (lengths,
radii, per-vessel stiffness Eh/r0, friction coefficients, outlet parameters,
inflow samples, the pressure p0 at A = A0) are differentiable and vmappable; the
topology, grid sizes, density and the convention are static.

Momentum source (friction) per vessel, eq. 6 generalised:

$$ S(q, A) = -\bigl(f_v + f_b\sqrt{A}\bigr)\,\frac{q}{A} $$

- boundary-layer friction of the paper and the reference, −2πνR q/(δA) with
  R = √(A/π), δ = √(νT/2π): f_v = 0, f_b = 2√π ν/δ;
- velocity-profile friction of the Boileau et al. (2015) benchmark,
  −2(γ+2)πν q/A: f_v = 2(γ+2)πν, f_b = 0.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import setup_cache
from ._host import device_array
from .conventions import CONSISTENT, Convention, get_convention
from .inflow import Inflow
from .lesions import RingLesions, WebLesions
from .network import Network
from .outlets import Outlet
from .units import MU_BLOOD, RHO_BLOOD
from .wall import StiffnessLaw


def boundary_layer_friction(
    n_vessels: int, *, mu: float = MU_BLOOD, rho: float = RHO_BLOOD, period: float
) -> tuple[Array, Array]:
    """(f_v, f_b) of the boundary-layer friction −2πνR q/(δA), δ = √(νT/2π) (eq. 6).

    Returns:
        Two [V] arrays: f_v = 0 and f_b = 2√π ν/δ (cm/s^½ … units cm^2/s per cm).
    """
    nu = mu / rho
    delta = np.sqrt(nu * period / (2.0 * np.pi))
    fb = 2.0 * np.sqrt(np.pi) * nu / delta
    return device_array(np.zeros(n_vessels)), device_array(np.full(n_vessels, fb))


def profile_friction(
    gamma: ArrayLike, *, mu: float, rho: float
) -> tuple[Array, Array]:
    """(f_v, f_b) of the velocity-profile friction −2(γ+2)πν q/A (Boileau et al. 2015).

    Arguments:
        gamma: Profile parameter γ per vessel (γ = 2: Poiseuille, 9: blunt).
    """
    g = jnp.asarray(gamma, dtype=float)
    return 2.0 * (g + 2.0) * jnp.pi * (mu / rho), jnp.zeros_like(g)


class Model(eqx.Module):
    """Everything `simulate` needs besides the solver settings.

    Attributes:
        network: The vessel network (topology static, L and r0 leaves).
        ehr: Wall stiffness Eh/r0 per vessel (dyn/cm²), shape [V] (eq. 8, k^la);
            multiply entries to stiffen vessels (lesions ×10 etc.).
        outlet: Outlet boundary condition of all terminal vessels
            (`network.topology.terminals` order).
        inflow: Prescribed flow at the inlet of the root vessel (ml/s).
        friction_viscous: f_v per vessel (cm²/s), see the module docstring.
        friction_boundary: f_b per vessel (cm/s), see the module docstring.
        p0: Pressure at A = A0 (dyn/cm²), scalar; added to the elastic pressure in the
            outlet laws and in reported pressures (0 in the reference).
        rho: Blood density (g/cm³), static.
        convention: Modelling conventions, static.
        mu: Blood viscosity (poise) of the lesion loss terms (eqs. 11–13), static.
        rings: Ring-like lesions ([`RingLesions`][cte_jax.lesions.RingLesions]) or None.
        webs: Web-like lesions ([`WebLesions`][cte_jax.lesions.WebLesions]) or None.
    """

    network: Network
    ehr: Float[Array, " V"]
    outlet: Outlet
    inflow: Inflow
    friction_viscous: Float[Array, " V"]
    friction_boundary: Float[Array, " V"]
    p0: Float[ArrayLike, ""] = 0.0
    rho: float = eqx.field(static=True, default=RHO_BLOOD)
    convention: Convention = eqx.field(static=True, default=CONSISTENT)
    mu: float = eqx.field(static=True, default=MU_BLOOD)
    rings: RingLesions | None = None
    webs: WebLesions | None = None

    @classmethod
    def build(
        cls,
        network: Network,
        *,
        outlet: Outlet,
        inflow: Inflow,
        stiffness: StiffnessLaw | None = None,
        ehr: ArrayLike | None = None,
        stiffness_factor: ArrayLike | None = None,
        rho: float = RHO_BLOOD,
        mu: float = MU_BLOOD,
        gamma_profile: ArrayLike | None = None,
        p0: ArrayLike = 0.0,
        convention: str | Convention = CONSISTENT,
        rings: RingLesions | None = None,
        webs: WebLesions | None = None,
    ) -> Model:
        """Assemble a model (pure jnp: may be called inside `jit`/`grad`).

        Arguments:
            network: The network.
            outlet: Outlet of all terminals.
            inflow: Inlet flow.
            stiffness: Large-artery law k^la (eq. 8); Eh/r0 = k1 e^{k2 r0} + k3.
            ehr: Or Eh/r0 per vessel directly (dyn/cm²).
            stiffness_factor: Optional multiplier of Eh/r0 per vessel (e.g. 10 for a
                lesion vessel).
            rho, mu: Blood density (g/cm³) and viscosity (poise).
            gamma_profile: If given, velocity-profile friction with this γ per vessel
                (Boileau); otherwise the boundary-layer friction of eq. 6 with δ from the
                inflow period.
            p0: Pressure at A = A0 (dyn/cm²).
            convention: Convention (name or object).
            rings, webs: Lesions (DESIGN.md §5); their vessels index `network` (a
                webbed vessel already split in two, see
                [`build_case`][cte_jax.scenarios.build_case]).

        Raises:
            ValueError: if neither or both of `stiffness` and `ehr` are given.
        """
        if (stiffness is None) == (ehr is None):
            raise ValueError("give exactly one of `stiffness` (a StiffnessLaw) or `ehr`")
        if stiffness is not None:
            e = stiffness(network.radius)
        else:
            e = jnp.broadcast_to(jnp.asarray(ehr, dtype=float), (network.n_vessels,))
        if stiffness_factor is not None:
            e = e * jnp.asarray(stiffness_factor)
        if gamma_profile is None:
            fv, fb = boundary_layer_friction(
                network.n_vessels, mu=mu, rho=rho, period=inflow.period
            )
        else:
            g = jnp.broadcast_to(jnp.asarray(gamma_profile, dtype=float), (network.n_vessels,))
            fv, fb = profile_friction(g, mu=mu, rho=rho)
        return cls(
            network=network,
            ehr=e,
            outlet=outlet,
            inflow=inflow,
            friction_viscous=fv,
            friction_boundary=fb,
            p0=jnp.asarray(p0, dtype=float),
            rho=float(rho),
            convention=get_convention(convention),
            mu=float(mu),
            rings=rings,
            webs=webs,
        )

    @property
    def n_vessels(self) -> int:
        """Number of vessels V."""
        return self.network.n_vessels

    def grid_spacing(self) -> Float[Array, " V"]:
        """Grid spacing h per vessel (cm): L/N (`grid_length="exact"`) or 1/points_per_cm."""
        topo = self.network.topology
        n = jnp.asarray(np.asarray(topo.n_intervals, dtype=float))
        if self.convention.grid_length == "exact":
            return self.network.length / n
        return jnp.full(topo.n_vessels, 1.0 / topo.points_per_cm)

    def simulated_length(self) -> Float[Array, " V"]:
        """Length actually simulated, N·h (cm)."""
        n = jnp.asarray(np.asarray(self.network.topology.n_intervals, dtype=float))
        return n * self.grid_spacing()

    def with_stiffness_factor(self, factor: ArrayLike, vessels: Sequence[int] | None = None) -> Model:
        """Return a copy with Eh/r0 multiplied by `factor` (on `vessels`, or all)."""
        f = jnp.asarray(factor, dtype=float)
        if vessels is None:
            e = self.ehr * f
        else:
            e = self.ehr.at[jnp.asarray(list(vessels))].multiply(f)
        return eqx.tree_at(lambda m: m.ehr, self, e)


def _tree_groups(r_host: np.ndarray, params: Sequence[ArrayLike]) -> tuple[np.ndarray, np.ndarray]:
    """Identical trees: (first index of each group, group of each outlet) (host).

    Outlets are grouped by their concrete parameters (root radius and the concrete ones
    of k1, k2, k3, Z_trm); a traced scalar is shared by all outlets and does not split
    groups; a traced per-outlet array disables the grouping.
    """
    n = r_host.shape[0]
    cols = [r_host]
    for x in params:
        if isinstance(x, jax.core.Tracer):
            if jnp.ndim(x) == 0:
                continue
            return np.arange(n), np.arange(n)
        cols.append(np.broadcast_to(np.asarray(x, dtype=float), (n,)))
    _, first, inv = np.unique(np.stack(cols, axis=1), axis=0, return_index=True,
                              return_inverse=True)
    return first, np.asarray(inv).reshape(-1)


_FIT_ENTRY = ("direct", "residues", "poles", "correction", "n_real", "margin")
"""The arrays of a fast tree outlet's cache entry (per distinct tree)."""


def _cache_key(kind, radii, params, first, n_t, *, poles, **static) -> str | None:
    """The setup-cache entry of a tree outlet, or None (cache off, or a traced input)."""
    if setup_cache.tree_cache_dir() is None:
        return None
    leaves = [*params, *([] if poles is None else [poles])]
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return None
    groups = [np.broadcast_to(np.asarray(x, dtype=float), (n_t,))[first] for x in params]
    if poles is not None:
        poles = np.asarray(poles, dtype=complex)
    static = {k: (float(v) if isinstance(v, float) else v) for k, v in static.items()}
    try:
        return setup_cache.cache_key(f"tree-{kind}", radii=np.asarray(radii, dtype=float),
                                     params=groups, poles=poles, **static)
    except setup_cache.Unfingerprintable:
        return None


def _warn_not_passive(margin, first, term, network) -> None:
    margin = np.asarray(margin)
    if np.any(margin < 0):
        i = int(first[int(np.argmin(margin))])
        warnings.warn(
            f"the pole–residue fit of the structured tree at terminal vessel "
            f"{network.topology.labels[int(term[i])]} is not passive (min Re H / H(1) = "
            f"{margin.min():.3f}); increase n_complex or use kind='exact'",
            stacklevel=3,
        )


def tree_outlet(
    network: Network,
    *,
    inflow: Inflow,
    steps_per_period: int,
    k_sa: tuple[ArrayLike, ArrayLike, ArrayLike] = (2.5e7, -15.0, 8.0e5),
    z_trm: ArrayLike = 1.0e5,
    alpha: float = 0.88,
    beta: float = 0.68,
    r_min: float = 0.00075,
    convention: str | Convention = CONSISTENT,
    kind: str = "fast",
    poles: ArrayLike | None = None,
    n_complex: int = 16,
    n_real: int = 2,
    n_corrected: int = 16,
) -> Outlet:
    """Structured-tree outlets for every terminal of `network` (DESIGN.md §4).

    A structured tree is rooted at each terminal's radius (eqs. 1–2, 15–22) with
    small-artery stiffness k^sa and terminal impedance Z_trm. Identical trees (same
    root radius and parameters; the 114 normotensive outlets have 18 distinct radii)
    are computed once. Differentiable in k_sa and z_trm (the tree depth is fixed from
    the concrete radii).

    - `kind="exact"`: the one-period admittance kernel y (sampled at
      dt = T/steps_per_period, [`admittance_kernel`][cte_jax.tree.admittance_kernel])
      in a [`TreeConvolution`][cte_jax.outlets.TreeConvolution] (block-FFT exact
      convolution; the verification path).
    - `kind="fast"` (default): the admittance Y_j = 1/Z_j at the K/2 + 1 harmonics
      ([`root_impedance`][cte_jax.tree.root_impedance]) fitted by a stable pole–residue
      filter ([`fit_admittance`][cte_jax.poles.fit_admittance]: `n_complex` conjugate
      pairs and `n_real` real poles placed by vector fitting, residues by linear least
      squares with the DC admittance exact, `n_corrected` harmonics made exact) in a
      [`TreePoles`][cte_jax.outlets.TreePoles] outlet. With fixed `poles` the fit is
      a linear function of Y and may be traced (jit/grad/vmap over k_sa, z_trm).

    Arguments:
        network: The network (terminal radii must be concrete).
        inflow: The inflow (its period is the trees' period).
        steps_per_period: K, solver steps per period.
        k_sa: Small-artery stiffness (k1, k2, k3) (g cm⁻¹ s⁻², cm⁻¹, g cm⁻¹ s⁻²), each
            a scalar or one value per terminal.
        z_trm: Terminal impedance Z_trm (g cm⁻⁴ s⁻¹), scalar or per terminal.
        alpha, beta, r_min: Tree geometry (r_min in cm).
        convention: Convention (harmonic time scale, leaf rule, length/viscosity laws,
            convolution warm-up).
        kind: `"fast"` or `"exact"`.
        poles: Fast outlet only: fixed poles, [T, P] (e.g. `outlet.poles` of an earlier
            fast outlet) or [P]; default: placed from these trees (concrete values).
        n_complex, n_real: Fast outlet: pole counts of the placement.
        n_corrected: Fast outlet: harmonics 1 … J with exact steady-state response.

    Returns:
        A [`TreePoles`][cte_jax.outlets.TreePoles] (fast) or
        [`TreeConvolution`][cte_jax.outlets.TreeConvolution] (exact) outlet.

    Raises:
        ValueError: for traced terminal radii, an unknown `kind`, or a traced fast fit
            without `poles`.
    """
    from .outlets import TreeConvolution, TreePoles
    from .poles import PoleFit, fit_admittance, fit_harmonics, passivity_margin
    from .tree import (
        StructuredTree,
        admittance_kernel,
        depth_bounds,
        harmonic_frequencies,
        input_impedance,
        root_impedance,
    )

    if kind not in ("fast", "exact"):
        raise ValueError(f"unknown tree outlet kind {kind!r}; choose 'fast' or 'exact'")
    conv = get_convention(convention)
    term = np.asarray(network.terminals, dtype=np.int64)
    if isinstance(network.radius, jax.core.Tracer):
        raise ValueError("tree_outlet needs concrete terminal radii for the tree depth")
    r_host = np.asarray(network.radius, dtype=float)[term]
    depth = depth_bounds(float(np.max(r_host)), alpha, beta, r_min)
    k1, k2, k3 = k_sa
    first, inv = _tree_groups(r_host, (k1, k2, k3, z_trm))
    n_t = r_host.shape[0]

    # Concrete parameters are broadcast and gathered on the host: each eager jnp
    # broadcast or gather compiles (tens of ms each); copies are exact either way.
    def per_group(x):
        if isinstance(x, jax.core.Tracer):
            return jnp.broadcast_to(jnp.asarray(x, dtype=float), (n_t,))[jnp.asarray(first)]
        return device_array(np.broadcast_to(np.asarray(x, dtype=float), (n_t,))[first])

    def per_terminal(x):
        if isinstance(x, jax.core.Tracer):
            return x[jnp.asarray(inv)]
        return device_array(np.asarray(x)[inv])

    tree = StructuredTree(
        device_array(r_host[first]), per_group(k1), per_group(k2), per_group(k3),
        per_group(z_trm), alpha=alpha, beta=beta, r_min=r_min,
    )
    period = inflow.period
    key = _cache_key(kind, r_host[first], (k1, k2, k3, z_trm), first, n_t, alpha=alpha,
                     beta=beta, r_min=r_min, period=period, steps=steps_per_period, conv=conv,
                     depth=depth, poles=poles, n_complex=n_complex, n_real=n_real,
                     n_corrected=n_corrected)  # fmt: skip
    hit = setup_cache.load(key) if key is not None else None
    if kind == "exact":
        if hit is not None and "y" in hit:
            y = hit["y"]
        else:
            y = admittance_kernel(tree, steps_per_period, period, convention=conv, max_depth=depth)
            if key is not None:
                setup_cache.store(key, {"y": np.asarray(y)})
        return TreeConvolution(kernel=per_terminal(y), period=period,
                               warmup=conv.convolution_warmup)
    if hit is not None and set(hit) >= set(_FIT_ENTRY):
        fit = PoleFit(direct=device_array(hit["direct"]), residues=device_array(hit["residues"]),
                      poles=device_array(hit["poles"]),
                      correction=device_array(hit["correction"]), n_real=int(hit["n_real"]))
        _warn_not_passive(hit["margin"], first, term, network)
        fit = jax.tree_util.tree_map(per_terminal, fit)
        return TreePoles.from_fit(fit, period=period, n_steps=steps_per_period,
                                  warmup=conv.convolution_warmup)
    n_harm = steps_per_period // 2 + 1
    if poles is None:
        # The pole placement needs the whole spectrum (the causal part of the kernel).
        y = 1.0 / root_impedance(tree, n_harm, period, convention=conv, max_depth=depth)
    else:
        poles = np.asarray(poles, dtype=complex)
        if poles.ndim == 2:
            if poles.shape[0] != n_t:
                raise ValueError(f"poles have {poles.shape[0]} rows for {n_t} terminals")
            poles = poles[first]
        # With fixed poles only the least-squares and corrected harmonics are read: ~6×
        # less work and reverse-mode memory through the tree impedance.
        js = fit_harmonics(steps_per_period, n_corrected)
        omega = harmonic_frequencies(n_harm, period, conv)[jnp.asarray(js)]
        z_s = input_impedance(tree, omega, convention=conv, max_depth=depth)
        y = jnp.ones((z_s.shape[0], n_harm), dtype=z_s.dtype).at[:, jnp.asarray(js)].set(1.0 / z_s)
    fit = fit_admittance(y, steps_per_period, poles=poles, n_complex=n_complex,
                         n_real=n_real, n_corrected=n_corrected)
    if not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(fit)):
        margin = passivity_margin(fit)
        _warn_not_passive(margin, first, term, network)
        if key is not None:
            setup_cache.store(key, {
                "direct": np.asarray(fit.direct), "residues": np.asarray(fit.residues),
                "poles": np.asarray(fit.poles), "correction": np.asarray(fit.correction),
                "n_real": np.asarray(fit.n_real), "margin": np.asarray(margin),
            })  # fmt: skip
    fit = jax.tree_util.tree_map(per_terminal, fit)
    return TreePoles.from_fit(fit, period=period, n_steps=steps_per_period,
                              warmup=conv.convolution_warmup)


def reference_model(
    inputs,
    inflow: Inflow,
    *,
    steps_per_period: int = 16384,
    convention: str | Convention = "colebank2021",
    outlet: Outlet | None = None,
    outlet_kind: str = "fast",
) -> Model:
    """The reference solver's model from its input files (Colebank et al. 2021).

    Arguments:
        inputs: A [`ReferenceInputs`][cte_jax.io.ReferenceInputs] (from
            `read_reference_inputs`) or its directory.
        inflow: Inlet flow (e.g. `QIN.dat`).
        steps_per_period: Solver steps per period (the tree kernel is sampled at it).
        convention: Convention (default COLEBANK2021, reproducing `../shared/reference`).
        outlet: Override the structured-tree outlet (e.g. a precomputed one).
        outlet_kind: `"fast"` (pole–residue, default) or `"exact"` (block-FFT
            convolution) structured-tree outlets; see
            [`tree_outlet`][cte_jax.tree_outlet].

    Returns:
        The [`Model`][cte_jax.Model]: k^la, k^sa, α, β, r_min and Z_trm from the
        parameter file; boundary-layer friction; p0 = 0.
    """
    from .io.reference_text import read_reference_inputs

    if not hasattr(inputs, "network"):
        inputs = read_reference_inputs(inputs)
    par = inputs.parameters
    net = inputs.network
    if outlet is None:
        outlet = tree_outlet(
            net, inflow=inflow, steps_per_period=steps_per_period,
            k_sa=(par["fs1"], par["fs2"], par["fs3"]), z_trm=par["Z0"],
            alpha=par["alpha"], beta=par["beta"], r_min=par["rm"], convention=convention,
            kind=outlet_kind,
        )
    return Model.build(
        net, outlet=outlet, inflow=inflow,
        stiffness=StiffnessLaw(par["f1"], par["f2"], par["f3"]), convention=convention,
    )
