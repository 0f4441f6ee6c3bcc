r"""Mean pressure and flow inside the structured trees along the α and β pathways (Fig. 7).

The small arteries are not simulated in the time domain; their mean (DC) hemodynamics
follow from the tree's Poiseuille impedances (eq. 16) and the mean flow that the 1D
model delivers to the tree's root. With $Z_{a,b}$ the DC input impedance of the
segment at depth (a, b) (Z_trm at the leaves, daughters in parallel), and with the
outflow pressure of the leaves as the zero of pressure (the solver's outlet law
$\bar q = \bar p / Z_{0,0}$ in the periodic steady state):

- the flow entering a daughter is the parent's flow split by the daughters'
  impedances, $\bar q_{a+1,b} = \bar q_{a,b}\, Z_{a,b+1} / (Z_{a+1,b} + Z_{a,b+1})$ and
  $\bar q_{a,b+1} = \bar q_{a,b}\, Z_{a+1,b} / (Z_{a+1,b} + Z_{a,b+1})$;
- the mean pressure at a segment's inlet is $\bar p_{a,b} = \bar q_{a,b} Z_{a,b}$, so
  that the pressure drop along a segment is its Poiseuille resistance times its flow,
  $\bar p_{a,b} - \bar p_{\text{daughters}} = \bar q_{a,b}\, 8\mu^*\ell/(\pi r^4)$.

The **α pathway** takes the larger daughter at every junction (nodes (a, 0), the
longest path to a leaf), the **β pathway** the smaller (nodes (0, b), the shortest),
as in the paper's Fig. 7b. Pressures are relative to the trees' outflow pressure,
which is zero for the solver's tree outlets (their law q = Y p acts on the pressure
itself, p0 included), so they compare directly with the 1D model's pressures.

Units: cgs inside — cm, ml/s, dyn/cm² (g cm⁻¹ s⁻²); convert with
[`cte_jax.units.MMHG`][cte_jax.units.MMHG] at the edges.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ..conventions import CONSISTENT, Convention
from ..tree import StructuredTree, TreeDepth, _resolve_depth, _single_tree_impedance

__all__ = ["TreePathways", "dc_impedance_table", "tree_pathways"]


class TreePathways(eqx.Module):
    """Mean hemodynamics along the α and β pathways of structured trees.

    Every array has the trees' batch shape in front and one entry per depth n along
    the path (node (n, 0) for α, (0, n) for β; n = 0 is the root segment); entries
    beyond the path's leaf are masked by `exists_*` (and hold NaN).

    Attributes:
        radius_alpha: Segment radius (cm), shape [..., G+1].
        pressure_alpha: Mean pressure at the segment inlet (dyn/cm², relative to the
            outflow pressure).
        flow_alpha: Mean flow through the segment (ml/s).
        exists_alpha: The segment exists in the tree (its parent has r > r_min).
        radius_beta, pressure_beta, flow_beta, exists_beta: The same for the β
            pathway, shape [..., B+1].
    """

    radius_alpha: Float[Array, "*trees na"]
    pressure_alpha: Float[Array, "*trees na"]
    flow_alpha: Float[Array, "*trees na"]
    exists_alpha: Bool[Array, "*trees na"]
    radius_beta: Float[Array, "*trees nb"]
    pressure_beta: Float[Array, "*trees nb"]
    flow_beta: Float[Array, "*trees nb"]
    exists_beta: Bool[Array, "*trees nb"]


def _single_dc_table(
    tree: StructuredTree, convention: Convention, depth: TreeDepth
) -> tuple[Array, Array]:
    """DC impedance Z[g, b] of node (g − b, b) and its radius, shape [G+1, B+1]: the
    impedance table of the outlets at ω = 0 (Poiseuille, eq. 16; Z_trm at the leaves)."""
    z, r = _single_tree_impedance(tree, jnp.zeros(1), convention, depth, table=True)
    return jnp.real(z[..., 0]), r


def dc_impedance_table(
    tree: StructuredTree,
    *,
    convention: Convention = CONSISTENT,
    max_depth: TreeDepth | tuple[int, int] | None = None,
) -> tuple[Float[Array, "*trees g b"], Float[Array, "*trees g b"]]:
    """DC (Poiseuille) input impedance and radius of every node of structured trees.

    Arguments:
        tree: The trees (leaves scalar or one per outlet).
        convention: Length and viscosity laws (`segment_length`, `blood_viscosity`).
        max_depth: Static table size; see [`input_impedance`][cte_jax.tree.input_impedance].

    Returns:
        (Z, r), each of shape `tree.batch_shape + [G+1, B+1]`: Z[..., g, b] is the DC
        impedance (g cm⁻⁴ s⁻¹) at the inlet of node (a, b) = (g − b, b), r its radius
        (cm). Entries with b > g, or of nodes absent from a tree, are placeholders.
        Z[..., 0, 0] is the root value, equal to
        [`root_impedance`][cte_jax.tree.root_impedance]'s Z_0.
    """
    depth = _resolve_depth(tree, max_depth)
    batch = tree.batch_shape
    if not batch:
        return _single_dc_table(tree, convention, depth)
    flat = jax.tree_util.tree_map(lambda x: x.reshape(-1), tree.broadcast())
    z, r = jax.vmap(lambda t: _single_dc_table(t, convention, depth))(flat)
    shape = batch + z.shape[1:]
    return z.reshape(shape), r.reshape(shape)


def _single_pathways(tree: StructuredTree, q_root: Array, convention: Convention,
                     depth: TreeDepth) -> TreePathways:
    z, r = _single_dc_table(tree, convention, depth)
    n_g, n_b = z.shape
    # α path: node (n, 0) = row n, column 0; its β sibling (n − 1, 1) = row n, column 1.
    za, ra = z[:, 0], r[:, 0]
    sib_a = z[:, 1] if n_b > 1 else jnp.full((n_g,), jnp.nan)
    # β path: node (0, n) = row n, column n (n ≤ B); its α sibling (1, n − 1) = row n,
    # column n − 1.
    nb = min(n_b, n_g)
    idx = jnp.arange(nb)
    zb, rb = z[idx, idx], r[idx, idx]
    sib_b = z[idx, jnp.maximum(idx - 1, 0)]

    def walk(z_path, z_sib, r_path):
        # Split factor into node n from its parent n − 1 (1 at the root).
        split = jnp.concatenate([jnp.ones(1), z_sib[1:] / (z_path[1:] + z_sib[1:])])
        flow = q_root * jnp.cumprod(split)
        # Radii shrink along a path, so the parent having r > r_min is enough.
        exists = jnp.concatenate([jnp.ones(1, bool), r_path[:-1] > tree.r_min])
        nan = jnp.nan
        return (jnp.where(exists, r_path, nan), jnp.where(exists, flow * z_path, nan),
                jnp.where(exists, flow, nan), exists)  # fmt: skip

    ra_, pa, qa, ea = walk(za, sib_a, ra)
    rb_, pb, qb, eb = walk(zb, sib_b, rb)
    return TreePathways(ra_, pa, qa, ea, rb_, pb, qb, eb)


def tree_pathways(
    tree: StructuredTree,
    q_mean: Float[ArrayLike, "*trees"],
    *,
    convention: Convention = CONSISTENT,
    max_depth: TreeDepth | tuple[int, int] | None = None,
) -> TreePathways:
    r"""Mean pressure and flow along the α and β pathways of structured trees (Fig. 7).

    Arguments:
        tree: The trees (e.g. one per outlet of a case:
            [`TreeParameters.structured_tree`][cte_jax.scenarios.TreeParameters.structured_tree]).
        q_mean: Mean flow into each tree's root (ml/s), the terminal vessel's mean
            outlet flow; broadcast against `tree.batch_shape`.
        convention: Length and viscosity laws of the tree.
        max_depth: Static table size; see [`input_impedance`][cte_jax.tree.input_impedance].

    Returns:
        A [`TreePathways`][cte_jax.analysis.tree_flow.TreePathways]. At the root
        the pressure is q̄·Z_0,0, which in the solver's periodic steady state equals the
        terminal's mean outlet pressure above the outflow pressure. Jittable,
        vmappable and differentiable in the tree's leaves and `q_mean`.
    """
    depth = _resolve_depth(tree, max_depth)
    batch = tree.batch_shape
    q = jnp.broadcast_to(jnp.asarray(q_mean, dtype=float), batch)
    if not batch:
        return _single_pathways(tree, q, convention, depth)
    flat = jax.tree_util.tree_map(lambda x: x.reshape(-1), tree.broadcast())
    out = jax.vmap(lambda t, qq: _single_pathways(t, qq, convention, depth))(
        flat, q.reshape(-1)
    )
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)
