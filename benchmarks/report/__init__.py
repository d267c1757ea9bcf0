"""Builds ``benchmarks/RESULTS.md`` and its plots from the benchmark records alone.

Nothing in RESULTS.md is typed by hand: every number comes from the cell records
(``<results>/**/cells/*.json``, written by :func:`torchrl_extoken.recipes.run_cells`;
schema in docs/CONTRACTS.md, "Benchmark cells"), and the Stacks section's from the result
files of its benchmarks. The output is deterministic: the same
records and options give byte-identical Markdown and PNGs (sorted keys, fixed float
formats, no clock reads; the only timestamps are those the records store).

One section per benchmark, each in its own module here, each "no results yet" while its records are absent:

* ``sample_efficiency`` (method x budget x seed): final success with 95% t intervals over
  seeds, interactions to the success threshold on the seed-mean curve, and the ratio
  against the reference method at the same budget;
* ``diversity`` (method x seed, e.g. ``B``, ``diverse_B``, ``2B``): within-group embedding
  similarity and mode entropy at the end of training, and over training;
* ``diversity`` arms that record ``arm`` (how many rollouts they collect and keep per
  step): final success and interactions of B vs 2B vs diverse-B-of-2B, success curves;
* ``coverage`` (method x seed): convex-hull volumes of the visited end-effector points
  (pooled, and the mean per init state where recorded);
* ``k_ablation`` (K x seed): final success per number of tokens;
* ``selector_learning`` (variant x seed, mode ``selector_only``): the selector's eval
  success and its sampled value against the reachable value of token choice (from the
  benchmark's ``reference.json``), and the fraction of that gap each variant closed.

Where a benchmark has records at several scales, the largest one is reported.

After them, the sections read from the result files of non-cell benchmarks (``FILE_SECTIONS``
in :mod:`.page`, each renderer reading its JSON under the records' folder, each part "Not
measured yet" while its file is absent):

* ``stacks`` ("Stacks"): the device benchmark's step times, demos read back from each
  file format with their tokens' NMI, the HF actor's success before and after RL and its
  step time, and the auto rule's NMI beside K=3 (:mod:`.stacks`).

The modules: :mod:`.context` (what every section shares: options, number formats,
tables, grouping, result files), one module per section, and :mod:`.page` (the page, the README
blocks, the command line). ``benchmarks/make_results.py`` is the command.
"""

from .page import main, render

__all__ = ["main", "render"]
