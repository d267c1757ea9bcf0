"""The ``diversity`` section: within-group similarity and mode entropy, and the arms
that collect and keep different numbers of rollouts.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from .context import Context, band_axes, ci, curve_of, fmt, group_cells, md_table, rate, result_of


def diversity(cells: list[dict], ctx: Context) -> list[str]:
    """The section's lines: similarity and mode entropy per method, start -> end, and
    the collection arms."""
    groups = group_cells(cells, "method")
    units = sorted({str(c["result"].get("mode_entropy_unit", "nats")) for c in cells})
    lines = ["Within-group diversity of sampled rollouts, at the first and the last measurement "
             "(start -> end of training), mean [95% t interval] over seeds. Similarity: mean "
             "cosine similarity of trajectory embeddings within each group (lower: more "
             f"diverse); mode entropy in {', '.join(units)} per init state (higher: more modes "
             "executed); final success: greedy eval success at the end.", ""]
    rows = []
    for (m,), group in groups.items():
        ends = {key: ([curve_of(c, key)[1][0] for c in group], [curve_of(c, key)[1][-1] for c in group])
                for key in ("similarity", "mode_entropy")}
        success = [result_of(c, "final_success", required=False) for c in group]
        rows.append([str(m), f"{ci(ends['similarity'][0], 3, -1, 1)} -> {ci(ends['similarity'][1], 3, -1, 1)}",
                     f"{ci(ends['mode_entropy'][0], 3, 0)} -> {ci(ends['mode_entropy'][1], 3, 0)}",
                     rate(success)])
    lines += md_table(["method", "similarity", "mode entropy", "final success"], rows)
    fig = Figure(figsize=(10, 3.6))
    for i, (key, label) in enumerate((("similarity", "pairwise similarity"),
                                      ("mode_entropy", "mode entropy"))):
        ax = fig.add_subplot(1, 2, i + 1)
        band_axes(ax, groups, key, lambda k: str(k[0]))
        ax.set_ylabel(label)
    fig.tight_layout()
    lines += ["", ctx.plot(fig, "diversity.png")]
    lines += _diversity_arms(groups, ctx)
    return lines


def _diversity_arms(groups: dict, ctx: Context) -> list[str]:
    """"Diversity beats quantity": the arms that record how they collect and keep rollouts."""
    arms = {k: g for k, g in groups.items() if all("arm" in c["result"] for c in g)}
    if not arms:
        return []
    lines = ["", "Rollouts collected and kept per step (same init states per step in every "
             "arm; interactions count every collected rollout), greedy final success and the "
             "interactions spent, mean [95% t interval] over seeds:", ""]
    rows = []
    for (m,), group in arms.items():
        arm = group[0]["result"]["arm"]
        kept = arm["rollouts_per_step"]
        rows.append([str(m), str(arm["mode"]), str(arm["collected_per_step"]), str(kept),
                     str(arm["group_size"]), str(arm.get("rollout_filter") or "-"),
                     rate([result_of(c, "final_success") for c in group]),
                     fmt(float(np.mean([curve_of(c, "similarity")[0][-1] for c in group])), 0)])
    lines += md_table(["method", "mode", "collected/step", "trained/step", "G", "filter",
                     "final success", "interactions"], rows)
    with_success = {k: g for k, g in arms.items()
                    if all(None not in c["result"]["curve"].get("success", [None]) for c in g)}
    if with_success:
        fig = Figure(figsize=(5.5, 3.6))
        ax = fig.add_subplot()
        band_axes(ax, with_success, "success", lambda k: str(k[0]))
        ax.set_ylabel("eval success")
        fig.tight_layout()
        lines += ["", ctx.plot(fig, "diversity_success.png")]
    return lines
