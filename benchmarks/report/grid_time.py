"""Where a grid's time went: each arm's collection and update seconds per RL step, its
evaluation seconds per cell, and the cells whose phase ran far slower than their arm's.

#33 asks why #19's medium grid took ~13.5 h, and that the time be cut before the few-shot
grid ran; this reads both grids' records (``result["wall_time"]``: the phase totals of
``train_grpo``; ``wall_time_s``: the cell's wall time over every segment), so the answer
is regenerated from the cells rather than typed.
"""

from __future__ import annotations

import numpy as np

from .context import fmt, md_table

#: a cell's phase counts as an outlier above this many times its arm's median
OUTLIER_FACTOR = 5.0
PHASES = ("collect", "update", "eval")


def phase_rows(cells: list[dict]) -> dict[tuple, list[dict]]:
    """Per (method, budget): each cell's seconds per RL step of collection and update, its
    evaluation seconds and its wall seconds (cells without phase totals are left out)."""
    out: dict[tuple, list[dict]] = {}
    for c in cells:
        wall, steps = c["result"].get("wall_time"), c["settings"].get("steps")
        if not isinstance(wall, dict) or not steps:
            continue
        out.setdefault((c["params"]["method"], c["params"]["budget"]), []).append({
            "name": c["name"], "collect": wall["collect"] / steps, "update": wall["update"] / steps,
            "eval": wall["eval"], "wall": c["wall_time_s"]})
    return dict(sorted(out.items(), key=lambda kv: (kv[0][1], kv[0][0])))


def _spread(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{fmt(float(np.median(v)), 1)} [{fmt(float(v.min()), 1)}, {fmt(float(v.max()), 1)}]"


def outliers(rows: dict[tuple, list[dict]], factor: float = OUTLIER_FACTOR) -> list[str]:
    """``"<cell>: <phase> <value> s against its arm's median <median> s"`` for every cell
    whose phase exceeds ``factor`` times its arm's median."""
    found = []
    for group in rows.values():
        for phase in PHASES:
            median = float(np.median([r[phase] for r in group]))
            for r in group:
                if median > 0 and r[phase] > factor * median:
                    unit = "s per step" if phase != "eval" else "s"
                    found.append(f"`{r['name']}`: {phase} {fmt(r[phase], 1)} {unit} against its "
                                 f"arm's median {fmt(median, 1)}")
    return found


def time_lines(cells: list[dict], label: str) -> list[str]:
    """A table of where ``cells``' time went, then their outliers; ``label`` names the grid.

    Example:
        >>> cell = {"name": "c", "params": {"method": "grpo", "budget": 256},
        ...         "settings": {"steps": 10}, "wall_time_s": 300.0,
        ...         "result": {"wall_time": {"collect": 100.0, "update": 50.0, "eval": 20.0}}}
        >>> time_lines([cell], "a grid")[2]
        '| arm | cells | collect s/step | update s/step | eval s per cell | cell hours |'
    """
    rows = phase_rows(cells)
    if not rows:
        return []
    table = [[f"{m}@{b}", str(len(g)), _spread([r["collect"] for r in g]),
              _spread([r["update"] for r in g]), _spread([r["eval"] for r in g]),
              fmt(sum(r["wall"] for r in g) / 3600, 2)] for (m, b), g in rows.items()]
    found = outliers(rows)
    return [f"Where {label}'s time went (median [min, max] over an arm's cells; cell hours: "
            "the cells' wall time, every segment):", "",
            *md_table(["arm", "cells", "collect s/step", "update s/step", "eval s per cell",
                       "cell hours"], table), "",
            (f"Cells whose phase ran more than {OUTLIER_FACTOR:.0f}x their arm's median: "
             + "; ".join(found) + "." if found else
             f"No cell's phase ran more than {OUTLIER_FACTOR:.0f}x its arm's median."), ""]
