"""Post-processing of simulated waveforms: WIA, wall shear stress, perfusion and KL.

Pure JAX functions of arrays (waveforms [time, 3 (inlet, mid, outlet), vessels],
areas, per-vessel parameters), so they are jittable, vmappable over scenarios and
differentiable; they do not depend on the solver's `Solution` type
([`location_waveforms`][cte_jax.analysis.wia.location_waveforms] is a thin optional
adapter). Host-side geometry (mesh sampling, nearest-terminal assignment) runs once
in numpy/scipy.

- [`cte_jax.analysis.wia`][cte_jax.analysis.wia]: wave intensity analysis and the
  reflection coefficient (eqs. 24–27, Table 4, Fig. 8).
- [`cte_jax.analysis.shear`][cte_jax.analysis.shear]: wall shear stress (eq. 6, Fig. 4).
- [`cte_jax.analysis.perfusion`][cte_jax.analysis.perfusion]: perfusion maps, flow
  PDFs, KL divergence (eq. 28, Figs. 3, 9) and pathway profiles (Fig. 6).
- [`cte_jax.analysis.tree_flow`][cte_jax.analysis.tree_flow]: mean pressure
  and flow along the α and β pathways inside the structured trees (Fig. 7).
- [`cte_jax.analysis.summary`][cte_jax.analysis.summary]: the scalar metrics of one
  run (R, mean WSS, terminal flow fractions, KL against a baseline) that
  `cte-jax simulate` reports.
"""

from . import perfusion, shear, summary, tree_flow, wia
from .perfusion import (
    PathwayProfile,
    TissueAssignment,
    assign_tissue,
    flow_fractions,
    gaussian_kde,
    kl_divergence,
    pathway,
    pathway_profile,
    pdf_grid,
    perfusion_kl,
    perfusion_map,
    perfusion_pdf,
    terminal_end_points,
    tissue_points_from_mesh,
)
from .shear import boundary_layer_thickness, mean_wall_shear_stress, wall_shear_stress
from .summary import Baseline, RunAnalysis, key_vessels, load_baseline, run_analysis, run_metrics
from .tree_flow import TreePathways, dc_impedance_table, tree_pathways
from .wia import (
    LOCATIONS,
    WaveClasses,
    WaveIntensity,
    classify_waves,
    location_waveforms,
    reflection_coefficient,
    reflection_index,
    solution_wia,
    wave_intensity,
    wave_intensity_analysis,
)

__all__ = [
    "LOCATIONS",
    "Baseline",
    "PathwayProfile",
    "RunAnalysis",
    "TissueAssignment",
    "TreePathways",
    "WaveClasses",
    "WaveIntensity",
    "assign_tissue",
    "boundary_layer_thickness",
    "classify_waves",
    "dc_impedance_table",
    "flow_fractions",
    "gaussian_kde",
    "key_vessels",
    "kl_divergence",
    "load_baseline",
    "location_waveforms",
    "mean_wall_shear_stress",
    "pathway",
    "pathway_profile",
    "pdf_grid",
    "perfusion",
    "perfusion_kl",
    "perfusion_map",
    "perfusion_pdf",
    "reflection_coefficient",
    "reflection_index",
    "run_analysis",
    "run_metrics",
    "shear",
    "solution_wia",
    "summary",
    "terminal_end_points",
    "tissue_points_from_mesh",
    "tree_flow",
    "tree_pathways",
    "wall_shear_stress",
    "wave_intensity",
    "wave_intensity_analysis",
    "wia",
]
