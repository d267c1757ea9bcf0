"""The ``recap`` section: RECAP against GRPO at equal interactions.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from torchrl_extoken.analysis import paired_bootstrap

from .context import (
    NA,
    PRIMARY_SEEDS,
    Context,
    band_axes,
    fmt,
    group_cells,
    md_table,
    paired_finals,
    rate,
    verdict_word,
)

#: the RECAP comparison, fixed before its cells ran (also in benchmarks/recap.py)
RECAP_RULE = (
    "**The comparison's rule, fixed before the cells ran.** Primary: final success of "
    "`recap_tokens` and of `recap` against `grpo` after the same number of collected "
    "episodes, on all 500 eval init states of spatial (50 per task, the same states for "
    "every method), as paired differences over init states with a bootstrap over seeds "
    "(95% percentile interval). An interval above 0: the RECAP variant is more "
    "sample-efficient here; below 0: less; else not resolved. Secondary: the curves "
    "against interactions with bands over seeds, and `recap_tokens` against `recap` by "
    "the same rule. Seeds 0, 1, 2 (RL and warm-up seed); RECAP's settings are "
    "`RecapConfig`'s defaults, not tuned after the numbers.")
RECAP_PAIRS = (("recap_tokens", "grpo"), ("recap", "grpo"), ("recap_tokens", "recap"))


def recap(cells: list[dict], ctx: Context) -> list[str]:
    """The section's lines: the paired comparison, success per method, RECAP's last
    iteration; fills the README's ``recap`` block."""
    groups = group_cells(cells, "method")
    lines = [RECAP_RULE, ""]
    rows = []
    for a, b in RECAP_PAIRS:
        pair = paired_finals(groups, (a,), (b,))
        if pair is None:
            continue
        m = paired_bootstrap(*pair)
        rows.append([f"`{a}` - `{b}`", f"{fmt(pair[0].mean())} - {fmt(pair[1].mean())}",
                     f"{m.mean:+.3f} [{m.lo:+.3f}, {m.hi:+.3f}]", str(m.n),
                     str(pair[0].shape[1])])
        seeds = {k: sum("final" in c["result"] for c in groups.get((k,), [])) for k in (a, b)}
        if min(seeds.values()) >= PRIMARY_SEEDS:
            rows[-1].append(f"`{a}` {verdict_word(m)} `{b}`")
        else:
            rows[-1].append(f"pending ({', '.join(f'{k} {n}/{PRIMARY_SEEDS}' for k, n in seeds.items())})")
    if rows:
        lines += md_table(["paired difference", "success", "mean [95% bootstrap]", "seeds",
                         "states per seed", "verdict"], rows) + [""]
    lines += ["Success (greedy, `I = 1` for RECAP), mean [95% t interval] over seeds: at the "
              "start and the end on the periodic eval states (the same states), and on all "
              "eval states at the end (the paired final eval):", ""]
    table = []
    for (method,), group in groups.items():
        res = [c["result"] for c in group]
        final = [r["final"]["success"] if "final" in r else None for r in res]
        table.append([f"`{method}`", rate([r["curve"]["success"][0] for r in res]),
                      rate([r["curve"]["success"][-1] for r in res]), rate(final),
                      fmt(float(np.mean([r["curve"]["interactions"][-1] for r in res])), 0),
                      str(res[0].get("episodes", NA)),
                      fmt(float(np.mean([c["wall_time_s"] for c in group])), 0)])
    header = ["method", "start", "end", "final, all states", "env steps (mean)", "episodes",
              "wall s / cell"]
    lines += md_table(header, table)
    diag = []
    for (method,), group in groups.items():
        hist = [c["result"].get("recap_history") for c in group]
        if not all(hist):
            continue
        means = {key: float(np.mean([h[key][-1] for h in hist
                                     if h.get(key) and h[key][-1] is not None] or [np.nan]))
                 for key in ("data/rows", "data/positive", "value/mae", "sft/loss_bc")}
        diag.append([f"`{method}`", fmt(means["data/rows"], 0), fmt(means["data/positive"]),
                     fmt(means["value/mae"]), fmt(means["sft/loss_bc"])])
    if diag:
        lines += ["", "RECAP at its last iteration (seed means): dataset rows, share labelled "
                  "`I = 1`, the value's mean absolute error on the whole dataset, the SFT "
                  "loss:", "", *md_table(["method", "rows", "positive", "value MAE",
                                        "SFT loss"], diag)]
    st = cells[0]["settings"]
    ctx.blocks["recap"] = [
        f"`recap` at scale `{cells[0]['scale']}` ({st.get('suite')}, tasks "
        f"{st.get('tasks') or 'all'}, {st.get('iterations')} iterations x {st.get('budget')} "
        f"episodes; {len(cells)} cells; from [benchmarks/RESULTS.md](benchmarks/RESULTS.md)):",
        "", *(md_table(["paired difference", "success", "mean [95% bootstrap]", "seeds",
                      "states per seed", "verdict"], rows) if rows else []), "",
        "![recap](benchmarks/plots/recap.png)"]
    fig = Figure(figsize=(6, 3.8))
    ax = fig.add_subplot(1, 1, 1)
    band_axes(ax, groups, "success", lambda k: str(k[0]))
    ax.set_ylabel("eval success (periodic evals)")
    fig.tight_layout()
    lines += ["", "Bands: 95% t intervals over seeds.", "", ctx.plot(fig, "recap.png")]
    return lines
