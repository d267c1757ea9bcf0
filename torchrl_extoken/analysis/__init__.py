"""Analysis: numbers from rollouts and results. Tensors or arrays in, numbers out.

The concepts, one module each:

* :mod:`~torchrl_extoken.analysis.diversity`: within-group (per init state) diversity,
  :func:`mean_pairwise_similarity` of trajectory embeddings and :func:`mode_entropy` of
  executed modes, and the subset rules :func:`farthest_point_subset` / :func:`random_subset`;
* :mod:`~torchrl_extoken.analysis.mode_collapse`: :func:`rollout_diversity`, the two
  measured on a policy's own sampled rollouts, per init state (the mode-collapse claim);
* :mod:`~torchrl_extoken.analysis.coverage`: :func:`convex_hull_volume` of visited
  points and :func:`plot_token_scatter`;
* :mod:`~torchrl_extoken.analysis.stats`: over seeds, :func:`mean_ci`,
  :func:`curve_bands`, :func:`interactions_to_threshold`, :func:`interactions_ratio`,
  paired differences (:func:`paired_bootstrap`) and the seeds a paired comparison needs
  (:func:`seeds_for_power`).

The benchmark cell runner that records these numbers is
:mod:`torchrl_extoken.recipes.cells` (it needs the reporting of ``recipes``).

Example:
    >>> mean_ci([0.5, 0.7]).mean
    0.6
"""

from .coverage import convex_hull_volume, hull_volume_per_group, plot_token_scatter
from .diversity import farthest_point_subset, mean_pairwise_similarity, mode_entropy, random_subset
from .mode_collapse import rollout_diversity
from .stats import (
    CurveBand,
    MeanCI,
    PowerEstimate,
    bootstrap_seeds,
    curve_bands,
    interactions_ratio,
    interactions_to_threshold,
    mean_ci,
    paired_bootstrap,
    seeds_for_power,
    success_ci,
)

__all__ = [
    "mean_pairwise_similarity",
    "mode_entropy",
    "farthest_point_subset",
    "random_subset",
    "rollout_diversity",
    "convex_hull_volume",
    "hull_volume_per_group",
    "plot_token_scatter",
    "mean_ci",
    "success_ci",
    "paired_bootstrap",
    "bootstrap_seeds",
    "MeanCI",
    "curve_bands",
    "CurveBand",
    "interactions_to_threshold",
    "interactions_ratio",
    "seeds_for_power",
    "PowerEstimate",
]
