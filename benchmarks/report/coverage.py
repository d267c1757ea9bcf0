"""The ``coverage`` section: convex-hull volumes of the visited end-effector points.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from torchrl_extoken.analysis import plot_token_scatter

from .context import NA, Context, ci, fmt, group_cells, md_table, order_key, result_of


def coverage(cells: list[dict], ctx: Context) -> list[str]:
    """The section's lines: hull volumes per method, and each method's token scatter plot."""
    groups = group_cells(cells, "method")
    lines = ["Convex-hull volume of the visited end-effector points (m^3), mean [95% t "
             "interval] over seeds; per init state: the mean over init states of each one's "
             "own hull (where recorded); per token: the mean over seeds of each token's hull.",
             ""]
    rows = []
    for (m,), group in groups.items():
        per_token = defaultdict(list)
        for c in group:
            for tok, vol in (result_of(c, "hull_volume_per_token", required=False) or {}).items():
                per_token[tok].append(vol)
        tokens = ", ".join(f"{t}: {fmt(float(np.mean(v)), 5)}"
                           for t, v in sorted(per_token.items(), key=lambda kv: order_key(kv[0])))
        per_init = [result_of(c, "mean_hull_volume_per_init_state", required=False) for c in group]
        rows.append([str(m), ci([result_of(c, "hull_volume") for c in group], 5),
                     ci(per_init, 5), tokens or NA])
    lines += md_table(["method", "hull volume", "per init state", "per token"], rows)
    for (m,), group in groups.items():
        points = result_of(group[0], "points_by_token", required=False)
        if points:
            name = f"coverage_{m}.png"
            plot_token_scatter(points, ctx.plots / name,
                               title=f"{m}, seed {group[0]['seed']}")
            ctx.written.append(ctx.plots / name)
            lines += ["", f"![{name}]({ctx.plots_rel}/{name})"]
    return lines
