"""The ``k_ablation`` section: final success per number of tokens K.
"""

from __future__ import annotations

from matplotlib.figure import Figure

from torchrl_extoken.analysis import mean_ci

from .context import Context, group_cells, md_table, rate, result_of


def k_ablation(cells: list[dict], ctx: Context) -> list[str]:
    """The section's lines: final and oracle success per K, and its plot."""
    groups = group_cells(cells, "K")
    lines = ["Final eval success per number of tokens K, mean [95% t interval] over seeds; "
             "oracle: best-of-K per init state (an upper bound, chosen after the outcomes).", ""]
    rows, ks, means, los, his = [], [], [], [], []
    for (k,), group in groups.items():
        success = [result_of(c, "final_success") for c in group]
        oracle = [result_of(c, "oracle_success", required=False) for c in group]
        rows.append([str(k), rate(success), rate(oracle)])
        m = mean_ci(success)
        ks.append(k)
        means.append(m.mean)
        los.append(m.mean - m.lo)
        his.append(m.hi - m.mean)
    lines += md_table(["K", "final success", "oracle"], rows)
    fig = Figure(figsize=(4.5, 3.4))
    ax = fig.add_subplot()
    ax.errorbar([str(k) for k in ks], means, yerr=[los, his], fmt="o-", capsize=3)
    ax.set_xlabel("K")
    ax.set_ylabel("final eval success")
    fig.tight_layout()
    lines += ["", ctx.plot(fig, "k_ablation.png")]
    return lines
