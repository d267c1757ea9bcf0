"""Builds ``benchmarks/RESULTS.md`` and its plots from the benchmark cell records alone.

Nothing in RESULTS.md is typed by hand: every number comes from the cell records
(``<results>/**/cells/*.json``, written by :func:`torchrl_extoken.recipes.run_cells`;
schema in docs/CONTRACTS.md, "Benchmark cells"). The output is deterministic: the same
records and options give byte-identical Markdown and PNGs (sorted keys, fixed float
formats, no clock reads; the only timestamps are those the records store).

One section per benchmark, each "no results yet" while its records are absent:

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

Usage::

    python benchmarks/make_results.py --results results --out benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torchrl_extoken.analysis import (
    bootstrap_seeds,
    curve_bands,
    interactions_ratio,
    interactions_to_threshold,
    mean_ci,
    paired_bootstrap,
    plot_token_scatter,
)
from torchrl_extoken.recipes.cells import SCALES, load_cells
from torchrl_extoken.utils import atomic_write

#: the sections, in page order: benchmark name -> title
SECTIONS = {
    "rl_climb": "RL that climbs",
    "sample_efficiency": "Sample efficiency",
    "diversity": "Diversity of rollout groups",
    "coverage": "Coverage",
    "k_ablation": "Number of tokens K",
    "selector_learning": "Selector learning (selector_only)",
    "recap": "RECAP against GRPO at equal interactions",
}

NA = "n/a"


# ---------------------------------------------------------------- formatting


def _f(x, digits: int = 3) -> str:
    """A fixed-format number; ``n/a`` for None or NaN."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return NA
    if isinstance(x, float) and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.{digits}f}"


def _ci(values, digits: int = 3, low: float | None = None, high: float | None = None) -> str:
    """``mean [lo, hi] (n=N)`` for a list of per-seed values; the t-interval is clipped to
    the metric's range ``[low, high]`` (a rate lies in [0, 1]: with 2-3 seeds the raw
    interval can leave it)."""
    values = [v for v in values if v is not None]
    if not values:
        return NA
    m = mean_ci(values)
    lo = m.lo if low is None else max(low, m.lo)
    hi = m.hi if high is None else min(high, m.hi)
    return f"{_f(m.mean, digits)} [{_f(lo, digits)}, {_f(hi, digits)}] (n={m.n})"


def _rate(values, digits: int = 3) -> str:
    """:func:`_ci` of a success rate, clipped to [0, 1]."""
    return _ci(values, digits, 0.0, 1.0)


def _order(value):
    # numbers before strings, numbers numerically: budgets 8 < 64 < 512; JSON object
    # keys are strings, so token ids "2" < "10" are read as the integers they are
    if isinstance(value, str) and value.lstrip("-").isdigit():
        value = int(value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (0, value, "")
    return (1, 0, str(value))


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


def _group(cells: list[dict], *axes: str) -> dict[tuple, list[dict]]:
    """Records by their values on ``axes``, keys in display order, records by seed."""
    out = defaultdict(list)
    for c in cells:
        missing = [a for a in axes if a not in c["params"]]
        if missing:
            raise ValueError(f"Cell {c['name']!r} of {c['benchmark']!r} has no axis {missing}.")
        out[tuple(c["params"][a] for a in axes)].append(c)
    return {k: sorted(out[k], key=lambda c: (c["seed"], c["name"]))
            for k in sorted(out, key=lambda k: tuple(_order(v) for v in k))}


def _result(cell: dict, key: str, required: bool = True):
    if key not in cell["result"]:
        if required:
            raise ValueError(f"Cell {cell['name']!r} of {cell['benchmark']!r} has no result "
                             f"{key!r} (docs/CONTRACTS.md, 'Benchmark cells').")
        return None
    return cell["result"][key]


def _save(fig: Figure, path: Path) -> None:
    # no "Software" stamp: PNG bytes then depend on the data and the renderer only
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100,
                                               metadata={"Software": None}))


# ---------------------------------------------------------------- sections


class Context:
    """What every section reads: the options and where plots go."""

    def __init__(self, plots: Path, plots_rel: str, threshold: float, window: int, reference: str,
                 results: Path | None = None):
        self.plots, self.plots_rel = plots, plots_rel
        self.results = results
        self.threshold, self.window, self.reference = threshold, window, reference
        self.written: list[Path] = []
        self.headline: list[str] = []  # the README's results block
        self.blocks: dict[str, list[str]] = {}  # other README blocks, by marker name

    def plot(self, fig: Figure, name: str) -> str:
        path = self.plots / name
        _save(fig, path)
        self.written.append(path)
        return f"![{name}]({self.plots_rel}/{name})"


def _curve(cell: dict, y_key: str) -> tuple[list, list]:
    curve = _result(cell, "curve")
    for k in ("interactions", y_key):
        if k not in curve:
            raise ValueError(f"Cell {cell['name']!r}: result['curve'] has no {k!r}.")
    return curve["interactions"], curve[y_key]


def _band_axes(ax, groups: dict, y_key: str, label_of) -> None:
    for key, cells in groups.items():
        xs, ys = zip(*(_curve(c, y_key) for c in cells))
        band = curve_bands(xs, ys)
        line, = ax.plot(band.x, band.mean, label=label_of(key))
        ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("interactions")
    ax.legend(fontsize="small")


#: the medium grid's verdict, fixed before its cells ran (also in
#: benchmarks/sample_efficiency.py's docstring); rendered whatever the records say
PRE_REGISTERED = [
    "**The verdict's rule, fixed before the medium grid ran.** Primary: final success of "
    "ExToken@256 against GRPO@256 and against GRPO@512, on all 500 eval init states of "
    "spatial (50 per task, the same states for every method), as paired differences over "
    "init states with a bootstrap over seeds (seeds resampled, then init states within "
    "each seed; 95% percentile interval). An interval above 0 is a win, below 0 a loss, "
    "else not resolved. Secondary: interactions to reach GRPO@512's final success (its "
    "seed-mean curve), GRPO@512's over ExToken@256's, as a ratio with a bootstrap interval "
    "over seeds. Seeds 0, 1, 2; seed s is the RL seed and the warm-up seed.",
]
PRIMARY = ("extoken", 256)
REFERENCES = (("grpo", 256), ("grpo", 512))
PRIMARY_SEEDS = 3
#: the design changes #19 asks for when ExToken trails at 256, each fixed before its
#: cells ran (benchmarks/sample_efficiency.py's docstring) and judged by the same rule
#: against the references and against ExToken@256 as it was
DESIGN_CHANGES = {("extoken_per_rollout", 256): (
    "**Design change, fixed before its cells ran**: after seeds 0 and 1 of the primary "
    "cells (ExToken@256 level with GRPO@256 and behind GRPO@512, keeping fewer GRPO groups "
    "than GRPO), `extoken_per_rollout` gives each rollout its own selector token "
    "(`token_assignment=\"per_rollout\"`, every other setting the recipe's). It is judged by "
    "the primary rule: paired final success against GRPO@256, GRPO@512 and ExToken@256, "
    "seeds 0, 1, 2.")}


def _final_episodes(cell: dict) -> np.ndarray:
    return np.asarray(cell["result"]["final"]["episodes"]["success"], dtype=float).ravel()


def _paired(groups: dict, a_key, b_key) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-episode final success of two cells per common seed, ``[seeds, states]`` each."""
    def by_seed(key):
        return {c["seed"]: c for c in groups.get(key, []) if "final" in c["result"]}

    a, b = by_seed(a_key), by_seed(b_key)
    common = sorted(set(a) & set(b))
    if not common:
        return None
    return (np.stack([_final_episodes(a[s]) for s in common]),
            np.stack([_final_episodes(b[s]) for s in common]))


def _word(m) -> str:
    return "beats" if m.lo > 0 else "trails" if m.hi < 0 else "is not resolved from"


def _mean_curve(cells: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = zip(*(_curve(c, "success") for c in cells))
    band = curve_bands(xs, ys)
    return band.x, band.mean


def _interactions_ratio_of(ext: list[dict], ref: list[dict], window: int):
    rx, ry = _mean_curve(ref)
    threshold = float(ry[-1])
    ex, ey = _mean_curve(ext)
    return interactions_ratio(interactions_to_threshold(rx, ry, threshold, window=window),
                              interactions_to_threshold(ex, ey, threshold, window=window))


def _label(key) -> str:
    name = {"extoken": "ExToken", "grpo": "GRPO"}.get(key[0], f"`{key[0]}`")
    return f"{name}@{key[1]}"


def _paired_verdict(groups: dict, subject, references, title: str) -> list[str]:
    """The paired-difference table of ``subject`` against each reference, and its verdict
    sentence once every cell has :data:`PRIMARY_SEEDS` seeds (else "pending")."""
    have = {k: sum("final" in c["result"] for c in groups.get(k, []))
            for k in (subject, *references)}
    lines, rows, parts = [], [], []
    for ref in references:
        pair = _paired(groups, subject, ref)
        if pair is None:
            continue
        m = paired_bootstrap(*pair)
        parts.append((ref, m))
        rows.append([f"{subject[0]}@{subject[1]} - {ref[0]}@{ref[1]}",
                     f"{_f(pair[0].mean())} - {_f(pair[1].mean())}",
                     f"{m.mean:+.3f} [{m.lo:+.3f}, {m.hi:+.3f}]", str(m.n), str(pair[0].shape[1])])
    if rows:
        lines += _table(["paired difference", "success", "mean [95% bootstrap]", "seeds",
                         "states per seed"], rows) + [""]
    if all(n >= PRIMARY_SEEDS for n in have.values()) and len(parts) == len(references):
        said = " and ".join(f"{_word(m)} {_label(r)} ({m.mean:+.3f} "
                            f"[{m.lo:+.3f}, {m.hi:+.3f}])" for r, m in parts)
        lines += [f"**{title}: {_label(subject)} {said}** in final success on the 500 paired "
                  f"eval states, {PRIMARY_SEEDS} seeds.", ""]
    else:
        lines += [f"**{title} pending**: cells with a final paired eval so far: "
                  + ", ".join(f"{k[0]}@{k[1]} {n}/{PRIMARY_SEEDS}" for k, n in have.items())
                  + ".", ""]
    return lines


def _secondary(groups: dict, subject, ctx: Context) -> list[str]:
    """Interactions to reach the last reference's final success, its over ``subject``'s."""
    ref_key = REFERENCES[-1]
    sub = [c for c in groups.get(subject, []) if "final" in c["result"]]
    ref = [c for c in groups.get(ref_key, []) if "final" in c["result"]]
    if not (sub and ref):
        return []
    point, lo, hi, ok = bootstrap_seeds(
        lambda e, r: _interactions_ratio_of(e, r, ctx.window), [sub, ref])
    return [f"Secondary: interactions to reach {ref_key[0]}@{ref_key[1]}'s final success (its "
            f"seed-mean curve), its interactions over {subject[0]}@{subject[1]}'s: "
            + (f"{_f(point, 2)}" + (f" [{_f(lo, 2)}, {_f(hi, 2)}]" if lo is not None
                                    else " (interval undefined)")
               if point is not None else
               f"not reached ({_label(subject)}'s seed-mean curve never reaches it)")
            + f"; reached in {ok:.0%} of the bootstrap draws over seeds (> 1: "
            f"{_label(subject)} needs fewer).", ""]


def _verdict(groups: dict, ctx: Context) -> list[str]:
    lines = ["### The verdict", "", *PRE_REGISTERED, ""]
    lines += _paired_verdict(groups, PRIMARY, REFERENCES, "Verdict")
    lines += _secondary(groups, PRIMARY, ctx)
    for key, rule in DESIGN_CHANGES.items():
        if groups.get(key):
            lines += [rule, "", *_paired_verdict(groups, key, (*REFERENCES, PRIMARY),
                                                 "Design change"),
                      *_secondary(groups, key, ctx)]
    lines += _oracle_lines(groups, ctx)
    lines += _diagnostics(groups)
    return lines


def _tail_mean(values, n: int = 10):
    values = [v for v in (values or []) if v is not None]
    return float(np.mean(values[-n:])) if values else None


def _diagnostics(groups: dict) -> list[str]:
    """What the records say about why a method leads or trails: per (method, budget)."""
    rows = []
    for (m, b), group in groups.items():
        res = [c["result"] for c in group]
        entropy = [_tail_mean(r.get("selector_history", {}).get("train/token_entropy"))
                   for r in res]
        rows.append([f"{m}@{b}", str(len(group)),
                     _ci([_tail_mean(r.get("groups_kept")) for r in res], 1),
                     _rate([_tail_mean(r.get("train_success")) for r in res]),
                     _rate([r.get("initial_success") for r in res]),
                     _rate([r["curve"]["success"][-1] for r in res]),
                     _ci(entropy) if any(e is not None for e in entropy) else NA])
    return ["Diagnostics (mean [95% t] over seeds; the last 10 RL steps for groups kept of "
            "B/8, sampled train success and the token draw's entropy in nats; the periodic "
            "eval at the start and the end):", "",
            *_table(["cell", "seeds", "groups kept", "sampled success", "eval start",
                     "eval end", "token entropy"], rows), ""]


def _oracle_lines(groups: dict, ctx: Context) -> list[str]:
    """The selector's eval success against the best-of-K token (greedy) over RL steps."""
    cells = {k: [c for c in v if "oracle_curve" in c["result"]] for k, v in groups.items()}
    cells = {k: v for k, v in cells.items() if v}
    if not cells:
        return []
    lines = ["The selector against the best token per eval state (greedy best-of-K, an upper "
             "bound chosen after the outcome), over RL steps (periodic evals; mean [95% t] over "
             "seeds); the final row is the paired eval on all eval states:", ""]
    fig = Figure(figsize=(5, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    for (m, b), group in cells.items():
        steps = group[0]["result"]["oracle_curve"]["steps"]
        rows = []
        for i, step in enumerate(steps):
            succ = [c["result"]["oracle_curve"]["success"][i] for c in group]
            orac = [c["result"]["oracle_curve"]["oracle"][i] for c in group]
            rows.append([str(step), _rate(succ), _rate(orac), _ci([o - s for o, s in zip(orac, succ)])])
        finals = [c["result"]["final"] for c in group if "oracle" in c["result"].get("final", {})]
        if finals:
            rows.append(["final", _rate([f["success"] for f in finals]), _rate([f["oracle"] for f in finals]),
                         _ci([f["oracle"] - f["success"] for f in finals])])
        lines += [f"`{m}` @ {b}:", ""] + _table(["RL step", "selector", "oracle", "regret"], rows) + [""]
        band = curve_bands([c["result"]["oracle_curve"]["steps"] for c in group],
                           [np.subtract(c["result"]["oracle_curve"]["oracle"],
                                        c["result"]["oracle_curve"]["success"]) for c in group])
        line, = ax.plot(band.x, band.mean, label=f"{m}@{b}")
        ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.2)
    ax.set(xlabel="RL step", ylabel="oracle - selector (eval success)",
           title="selector regret (periodic eval states)")
    ax.legend(fontsize="small")
    fig.tight_layout()
    lines += [ctx.plot(fig, "sample_efficiency_regret.png"), ""]
    return lines


def sample_efficiency(cells: list[dict], ctx: Context) -> list[str]:
    groups = _group(cells, "method", "budget")
    methods = sorted({k[0] for k in groups}, key=_order)
    budgets = sorted({k[1] for k in groups}, key=_order)
    if any("final" in c["result"] for c in cells):
        lines = _verdict(groups, ctx)
    else:
        lines = [*PRE_REGISTERED, "", "(These records have no final paired eval: they predate "
                 "the verdict's grid, which is `--scale medium`.)", ""]
    final_of = ("on all eval states (the final paired eval)"
                if all("final" in c["result"] for c in cells) else "at the last eval")
    lines += [f"Final eval success {final_of} (mean [95% t interval] over seeds):", ""]
    rows = [[str(m)] + [_rate([_result(c, "final_success") for c in groups[(m, b)]])
                        if (m, b) in groups else NA for b in budgets] for m in methods]
    table = _table(["method"] + [f"budget={b}" for b in budgets], rows)
    lines += table
    verdict = [line for line in lines
               if line.startswith(("**Verdict", "Secondary:", "**Design change:"))]
    st = cells[0]["settings"]
    setting = (f"{st.get('suite')}, tasks {st.get('tasks') or 'all'}, K={st.get('K', 'n/a')}, "
               f"{st.get('warmup_steps', 'n/a')} SFT steps, {st.get('steps', 'n/a')} RL steps")
    ctx.headline = [f"`sample_efficiency` at scale `{cells[0]['scale']}` ({setting}; "
                    f"{len(cells)} cells; from [benchmarks/RESULTS.md](benchmarks/RESULTS.md)):",
                    "", *(x for v in verdict for x in (v, "")),
                    f"Final eval success {final_of}, mean [95% t interval] over seeds:", "",
                    *table, "", f"![sample efficiency](benchmarks/{ctx.plots_rel}/sample_efficiency.png)"]
    threshold, what = ctx.threshold, "set by --threshold"
    if threshold is None:
        # the paper's question: how many interactions does each method need to reach the
        # reference's final success at its largest budget
        top = max((b for m, b in groups if m == ctx.reference), key=_order, default=None)
        if top is None:
            threshold, what = 0.5, f"no {ctx.reference} cells: the fallback 0.5"
        else:
            # the end of the reference's seed-mean curve: its seeds' curves end at different
            # interaction counts, and the band (no extrapolation) stops at the earliest end,
            # so the mean of their final values can lie above every point of the band
            xs, ys = zip(*(_curve(c, "success") for c in groups[(ctx.reference, top)]))
            threshold = float(curve_bands(xs, ys).mean[-1])
            what = (f"{ctx.reference}@{top}'s final success on its seed-mean curve, at the "
                    "last interaction count every seed reached")
    lines += ["", f"Interactions to reach success >= {_f(threshold, 3)} ({what}) on the seed-mean "
              f"curve (trailing mean over {ctx.window} evaluation(s)); ratio = reference "
              f"({ctx.reference}) interactions / method interactions at the same budget "
              "(> 1: fewer interactions than the reference):", ""]
    reached = {}
    for key, group in groups.items():
        xs, ys = zip(*(_curve(c, "success") for c in group))
        band = curve_bands(xs, ys)
        reached[key] = interactions_to_threshold(band.x, band.mean, threshold,
                                                 window=ctx.window)
    rows = []
    for (m, b), group in groups.items():
        per_seed = [interactions_to_threshold(*_curve(c, "success"), threshold,
                                              window=ctx.window) for c in group]
        ref = reached.get((ctx.reference, b))
        ratio = interactions_ratio(ref, reached[(m, b)]) if (ctx.reference, b) in groups else None
        rows.append([str(m), str(b), _f(reached[(m, b)], 0) if reached[(m, b)] is not None
                     else "not reached", f"{sum(p is not None for p in per_seed)}/{len(group)}",
                     _f(ratio, 2)])
    lines += _table(["method", "budget", "interactions", "seeds reaching", "ratio"], rows)
    by_steps = all("steps" in c["result"]["curve"] for c in cells)
    rows_ = 2 if by_steps else 1
    fig = Figure(figsize=(5 * len(budgets), 3.6 * rows_))
    for i, b in enumerate(budgets):
        ax = fig.add_subplot(rows_, len(budgets), i + 1)
        _band_axes(ax, {k: v for k, v in groups.items() if k[1] == b}, "success",
                   lambda k: str(k[0]))
        ax.axhline(threshold, color="grey", lw=0.8, ls="--")
        ax.set_title(f"budget={b}")
        ax.set_ylabel("eval success")
        if by_steps:  # the same curves against RL steps
            ax = fig.add_subplot(rows_, len(budgets), len(budgets) + i + 1)
            for key, group in ((k, v) for k, v in groups.items() if k[1] == b):
                band = curve_bands([c["result"]["curve"]["steps"] for c in group],
                                   [c["result"]["curve"]["success"] for c in group])
                line, = ax.plot(band.x, band.mean, label=str(key[0]))
                ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.2)
            ax.set(xlabel="RL step", ylabel="eval success")
            ax.legend(fontsize="small")
    fig.tight_layout()
    lines += ["", ctx.plot(fig, "sample_efficiency.png")]
    return lines


def diversity(cells: list[dict], ctx: Context) -> list[str]:
    groups = _group(cells, "method")
    units = sorted({str(c["result"].get("mode_entropy_unit", "nats")) for c in cells})
    lines = ["Within-group diversity of sampled rollouts, at the first and the last measurement "
             "(start -> end of training), mean [95% t interval] over seeds. Similarity: mean "
             "cosine similarity of trajectory embeddings within each group (lower: more "
             f"diverse); mode entropy in {', '.join(units)} per init state (higher: more modes "
             "executed); final success: greedy eval success at the end.", ""]
    rows = []
    for (m,), group in groups.items():
        ends = {key: ([_curve(c, key)[1][0] for c in group], [_curve(c, key)[1][-1] for c in group])
                for key in ("similarity", "mode_entropy")}
        success = [_result(c, "final_success", required=False) for c in group]
        rows.append([str(m), f"{_ci(ends['similarity'][0], 3, -1, 1)} -> {_ci(ends['similarity'][1], 3, -1, 1)}",
                     f"{_ci(ends['mode_entropy'][0], 3, 0)} -> {_ci(ends['mode_entropy'][1], 3, 0)}",
                     _rate(success)])
    lines += _table(["method", "similarity", "mode entropy", "final success"], rows)
    fig = Figure(figsize=(10, 3.6))
    for i, (key, label) in enumerate((("similarity", "pairwise similarity"),
                                      ("mode_entropy", "mode entropy"))):
        ax = fig.add_subplot(1, 2, i + 1)
        _band_axes(ax, groups, key, lambda k: str(k[0]))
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
                     _rate([_result(c, "final_success") for c in group]),
                     _f(float(np.mean([_curve(c, "similarity")[0][-1] for c in group])), 0)])
    lines += _table(["method", "mode", "collected/step", "trained/step", "G", "filter",
                     "final success", "interactions"], rows)
    with_success = {k: g for k, g in arms.items()
                    if all(None not in c["result"]["curve"].get("success", [None]) for c in g)}
    if with_success:
        fig = Figure(figsize=(5.5, 3.6))
        ax = fig.add_subplot()
        _band_axes(ax, with_success, "success", lambda k: str(k[0]))
        ax.set_ylabel("eval success")
        fig.tight_layout()
        lines += ["", ctx.plot(fig, "diversity_success.png")]
    return lines


def coverage(cells: list[dict], ctx: Context) -> list[str]:
    groups = _group(cells, "method")
    lines = ["Convex-hull volume of the visited end-effector points (m^3), mean [95% t "
             "interval] over seeds; per init state: the mean over init states of each one's "
             "own hull (where recorded); per token: the mean over seeds of each token's hull.",
             ""]
    rows = []
    for (m,), group in groups.items():
        per_token = defaultdict(list)
        for c in group:
            for tok, vol in (_result(c, "hull_volume_per_token", required=False) or {}).items():
                per_token[tok].append(vol)
        tokens = ", ".join(f"{t}: {_f(float(np.mean(v)), 5)}"
                           for t, v in sorted(per_token.items(), key=lambda kv: _order(kv[0])))
        per_init = [_result(c, "mean_hull_volume_per_init_state", required=False) for c in group]
        rows.append([str(m), _ci([_result(c, "hull_volume") for c in group], 5),
                     _ci(per_init, 5), tokens or NA])
    lines += _table(["method", "hull volume", "per init state", "per token"], rows)
    for (m,), group in groups.items():
        points = _result(group[0], "points_by_token", required=False)
        if points:
            name = f"coverage_{m}.png"
            plot_token_scatter(points, ctx.plots / name,
                               title=f"{m}, seed {group[0]['seed']}")
            ctx.written.append(ctx.plots / name)
            lines += ["", f"![{name}]({ctx.plots_rel}/{name})"]
    return lines


def k_ablation(cells: list[dict], ctx: Context) -> list[str]:
    groups = _group(cells, "K")
    lines = ["Final eval success per number of tokens K, mean [95% t interval] over seeds; "
             "oracle: best-of-K per init state (an upper bound, chosen after the outcomes).", ""]
    rows, ks, means, los, his = [], [], [], [], []
    for (k,), group in groups.items():
        success = [_result(c, "final_success") for c in group]
        oracle = [_result(c, "oracle_success", required=False) for c in group]
        rows.append([str(k), _rate(success), _rate(oracle)])
        m = mean_ci(success)
        ks.append(k)
        means.append(m.mean)
        los.append(m.mean - m.lo)
        his.append(m.hi - m.mean)
    lines += _table(["K", "final success", "oracle"], rows)
    fig = Figure(figsize=(4.5, 3.4))
    ax = fig.add_subplot()
    ax.errorbar([str(k) for k in ks], means, yerr=[los, his], fmt="o-", capsize=3)
    ax.set_xlabel("K")
    ax.set_ylabel("final eval success")
    fig.tight_layout()
    lines += ["", ctx.plot(fig, "k_ablation.png")]
    return lines


def _lookup(tokens, table) -> np.ndarray:
    """``table[token(s), s]`` per layout: ``tokens`` ``[T, I]``, ``table`` ``[K, T, I]``."""
    t = np.asarray(tokens, dtype=np.int64)[None]
    return np.take_along_axis(np.asarray(table, dtype=np.float64), t, 0)[0]


def _selector_replay(path: Path) -> list[str]:
    """The offline replay's table (``benchmarks/selector_replay.py``), when it has run."""
    import json

    if not path.exists():
        return ["", f"No selector replay yet (`{path.name}`): run "
                "`python benchmarks/selector_replay.py`."]
    rec = json.loads(path.read_text())
    proto = rec["protocol"]
    lines = ["", "### Offline replay of the selector's update", "",
             f"`benchmarks/selector_replay.py`: the library's `SelectorTrainer` learns from "
             f"outcomes drawn from the reference's `p_k(s)` ({proto['outcomes']}), "
             f"{proto['budget']} rollouts x {proto['steps']} steps, G = {proto['group_size']}, "
             f"learning on {proto['learn_score_split']} and scoring `p_sel` on the other half, "
             f"{len(proto['seeds'])} seeds. The full-information fit is the start selector "
             "fitted by cross-entropy to softmax(10 p) over every token of every learning "
             "layout: whether the best token is predictable from s0 at all. Mean over seeds "
             "(standard error):", ""]

    def row(name, m):
        se = "" if m["gap_closed_se"] is None else f" ({_f(m['gap_closed_se'], 2)})"
        return [name, f"{_f(m['gap_closed_mean'], 2)}{se}", _f(m["p_sel_gain_mean"]),
                _f(m["worst_dip"]), f"{m['seeds_below_start']}/{len(m['runs'])}"]

    rows = [row(f"`{name}`", m) for name, m in rec["variants"].items()]
    rows.append(row("full-information fit", rec["full_information_fit"]))
    return lines + _table(["variant", "gap closed", "p_sel gain", "worst dip",
                           "seeds ending below start"], rows)


def selector_learning(cells: list[dict], ctx: Context) -> list[str]:
    import json

    scale = cells[0]["scale"]
    ref_path = None if ctx.results is None else \
        ctx.results / "selector_learning" / scale / "reference.json"
    if ref_path is None or not ref_path.exists():
        return [f"No reference yet (`{ref_path}`): run `python benchmarks/selector_learning.py "
                "--reference`."]
    ref = json.loads(ref_path.read_text())
    greedy = np.asarray(ref["greedy"], dtype=np.float64)           # [K, T, I]
    p = np.asarray(ref["sampled"], dtype=np.float64).mean(0)        # [K, T, I]
    summ = ref["summary"]
    reach = summ["reachable_held_out"]
    lines = [
        f"Mode `selector_only`: the recipe's start (K={ref['K']}, 12,000-step warm-up), the "
        "policy frozen (GRPO's update off; every cell checks the weights stay bit-identical), "
        "REINFORCE on the selector only. Greedy eval on every eval layout (10 tasks x 50), "
        "paired: the same layouts at every step and in every cell. `p` is a token's sampled "
        f"success probability on a layout, from {ref['sampled_rollouts']} rollouts with the RL's "
        "rollout distribution (`reference.json`); the selector's value is `p` of its argmax "
        "token, averaged over layouts.", "",
        "What token choice can give (the frozen policy, all 500 eval layouts):", ""]
    base = float(np.mean(ref["baseline_greedy"]))
    lines += _table(["measure", "value"], [
        ["reachable: E[max_k p_k], naive (biased up)", _f(summ["reachable_naive"])],
        ["reachable: held out (choose on half the rollouts, score on the other)", _f(reach)],
        ["best token per task (one token for all layouts of a task)",
         _f(summ["best_token_per_task"])],
        ["a uniform token", _f(summ["uniform_token"])],
        ["greedy: best token per layout (oracle, counts luck)", _f(summ["greedy_oracle"])],
        ["greedy: a uniform token", _f(summ["greedy_uniform"])],
        ["greedy: the no-token baseline policy", _f(base)]])
    lines += ["", "**Primary metric** (fixed before the run): the fraction of the sampled gap "
              "closed, (p_sel(end) - p_sel(start)) / (reachable held-out - p_sel(start)); "
              "target >= 0.5, with greedy eval success never below its start. Mean [95% t "
              "interval] over seeds; `paired d` is greedy end - start over the 500 layouts, "
              "per seed, then over seeds.", ""]
    rows, curves = [], {}
    for (variant,), group in _group(cells, "variant").items():
        start_g, end_g, start_p, end_p, closed, paired, ent, match, frozen = \
            [], [], [], [], [], [], [], [], []
        below = 0
        for c in group:
            evals = _result(c, "evals")
            first, last = evals[0], evals[-1]
            g0, g1 = _lookup(first["tokens"], greedy), _lookup(last["tokens"], greedy)
            match.append(abs(g1.mean() - last["success"]) < 1e-6
                         and abs(g0.mean() - first["success"]) < 1e-6)
            start_g.append(first["success"])
            end_g.append(last["success"])
            below += last["success"] < first["success"]
            paired.append(float((g1 - g0).mean()))
            p0, p1 = _lookup(first["tokens"], p).mean(), _lookup(last["tokens"], p).mean()
            start_p.append(float(p0))
            end_p.append(float(p1))
            closed.append(float((p1 - p0) / (reach - p0)) if reach > p0 else None)
            hist = _result(c, "history")
            ent.append(hist[-1].get("train/token_entropy"))
            frozen.append(bool(_result(c, "policy_bit_identical")))
            curves.setdefault(variant, []).append(
                ([e["step"] for e in evals], [e["success"] for e in evals],
                 [float(_lookup(e["tokens"], p).mean()) for e in evals]))
        rows.append([variant, _ci(start_g), _ci(end_g), _ci(paired), _ci(start_p), _ci(end_p),
                     _ci(closed), f"{below}/{len(group)}", _ci(ent, 2),
                     f"{sum(match)}/{len(match)}", f"{sum(frozen)}/{len(frozen)}"])
    lines += _table(["variant", "greedy start", "greedy end", "paired d", "p_sel start",
                     "p_sel end", "gap closed", "seeds ending below start",
                     "sampling entropy (end)", "lookup = eval", "policy frozen"], rows)
    lines += _selector_replay(ref_path.parent / "replay.json")
    fig = Figure(figsize=(9, 3.4))
    ax_g, ax_p = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for variant, runs in curves.items():
        steps = runs[0][0]
        for ax, idx in ((ax_g, 1), (ax_p, 2)):
            ys = np.asarray([r[idx] for r in runs])
            line, = ax.plot(steps, ys.mean(0), label=variant)
            ax.fill_between(steps, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
    ax_p.axhline(reach, color="k", ls="--", lw=1, label="reachable (held out)")
    ax_g.set_title("greedy eval success (500 layouts)", fontsize="small")
    ax_p.set_title("selector's sampled value p_sel", fontsize="small")
    for ax in (ax_g, ax_p):
        ax.set_xlabel("RL step")
    ax_p.legend(fontsize="x-small")
    fig.tight_layout()
    lines += ["", "Bands: min to max over seeds.", "", ctx.plot(fig, "selector_learning.png")]
    return lines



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
    groups = _group(cells, "method")
    lines = [RECAP_RULE, ""]
    rows = []
    for a, b in RECAP_PAIRS:
        pair = _paired(groups, (a,), (b,))
        if pair is None:
            continue
        m = paired_bootstrap(*pair)
        rows.append([f"`{a}` - `{b}`", f"{_f(pair[0].mean())} - {_f(pair[1].mean())}",
                     f"{m.mean:+.3f} [{m.lo:+.3f}, {m.hi:+.3f}]", str(m.n),
                     str(pair[0].shape[1])])
        seeds = {k: sum("final" in c["result"] for c in groups.get((k,), [])) for k in (a, b)}
        if min(seeds.values()) >= PRIMARY_SEEDS:
            rows[-1].append(f"`{a}` {_word(m)} `{b}`")
        else:
            rows[-1].append(f"pending ({', '.join(f'{k} {n}/{PRIMARY_SEEDS}' for k, n in seeds.items())})")
    if rows:
        lines += _table(["paired difference", "success", "mean [95% bootstrap]", "seeds",
                         "states per seed", "verdict"], rows) + [""]
    lines += ["Success (greedy, `I = 1` for RECAP), mean [95% t interval] over seeds: at the "
              "start and the end on the periodic eval states (the same states), and on all "
              "eval states at the end (the paired final eval):", ""]
    table = []
    for (method,), group in groups.items():
        res = [c["result"] for c in group]
        final = [r["final"]["success"] if "final" in r else None for r in res]
        table.append([f"`{method}`", _rate([r["curve"]["success"][0] for r in res]),
                      _rate([r["curve"]["success"][-1] for r in res]), _rate(final),
                      _f(float(np.mean([r["curve"]["interactions"][-1] for r in res])), 0),
                      str(res[0].get("episodes", NA)),
                      _f(float(np.mean([c["wall_time_s"] for c in group])), 0)])
    header = ["method", "start", "end", "final, all states", "env steps (mean)", "episodes",
              "wall s / cell"]
    lines += _table(header, table)
    diag = []
    for (method,), group in groups.items():
        hist = [c["result"].get("recap_history") for c in group]
        if not all(hist):
            continue
        means = {key: float(np.mean([h[key][-1] for h in hist
                                     if h.get(key) and h[key][-1] is not None] or [np.nan]))
                 for key in ("data/rows", "data/positive", "value/mae", "sft/loss_bc")}
        diag.append([f"`{method}`", _f(means["data/rows"], 0), _f(means["data/positive"]),
                     _f(means["value/mae"]), _f(means["sft/loss_bc"])])
    if diag:
        lines += ["", "RECAP at its last iteration (seed means): dataset rows, share labelled "
                  "`I = 1`, the value's mean absolute error on the whole dataset, the SFT "
                  "loss:", "", *_table(["method", "rows", "positive", "value MAE",
                                        "SFT loss"], diag)]
    st = cells[0]["settings"]
    ctx.blocks["recap"] = [
        f"`recap` at scale `{cells[0]['scale']}` ({st.get('suite')}, tasks "
        f"{st.get('tasks') or 'all'}, {st.get('iterations')} iterations x {st.get('budget')} "
        f"episodes; {len(cells)} cells; from [benchmarks/RESULTS.md](benchmarks/RESULTS.md)):",
        "", *(_table(["paired difference", "success", "mean [95% bootstrap]", "seeds",
                      "states per seed", "verdict"], rows) if rows else []), "",
        "![recap](benchmarks/plots/recap.png)"]
    fig = Figure(figsize=(6, 3.8))
    ax = fig.add_subplot(1, 1, 1)
    _band_axes(ax, groups, "success", lambda k: str(k[0]))
    ax.set_ylabel("eval success (periodic evals)")
    fig.tight_layout()
    lines += ["", "Bands: 95% t intervals over seeds.", "", ctx.plot(fig, "recap.png")]
    return lines


#: the rule of benchmarks/rl_climb.py, fixed before its confirmation cells ran
CLIMB_RULE = (
    "**The rule, fixed before the confirmation cells ran** (benchmarks/rl_climb.py): the "
    "screen runs each lever for 20 steps x 512 on seed 0 beside `v1` (`RECIPE_GRPO_V1`); "
    "the best two by their step-20 gain, and `v1` as the control, run 60 steps on seeds "
    "0, 1, 2. The lever with the highest seed-mean greedy success at step 60 on the 500 "
    "eval states becomes `RECIPE_GRPO` if it beats `v1`'s seed mean there by at least 3 "
    "points and none of its seeds ends below its own start; otherwise `RECIPE_GRPO` stays "
    "`RECIPE_GRPO_V1`.")
CLIMB_MARGIN = 0.03
#: a cell's T-target: which start and suite it measures
CLIMB_TARGETS = {"T1": ("recipe", "spatial"), "T2": ("fewshot", "spatial"),
                 "T3": ("recipe", "goal")}


def _climb_start(cell: dict) -> str:
    return cell["params"].get("start", "recipe")


def _climb_suite(cell: dict) -> str:
    return cell["params"].get("suite", cell["settings"].get("suite"))


def _steps_to_gain(cell: dict, gain: float = 0.10):
    curve = cell["result"]["curve"]
    start = curve["success"][0]
    for step, value in zip(curve["steps"], curve["success"]):
        if value >= start + gain:
            return step
    return None


def climb_choice(cells: list[dict]) -> tuple[str, dict]:
    """The rule's outcome on the confirmation (medium) cells: ``(lever, reason)``.

    Returns ``("v1", {...})`` until the confirmation is complete, or when no lever passes.
    """
    confirm = [c for c in cells if c["scale"] == "medium" and _climb_start(c) == "recipe"
               and c["params"]["protocol"] == "held_out" and _climb_suite(c) == "spatial"]
    groups = _group(confirm, "lever")
    final = {k[0]: [c["result"]["curve"]["success"][-1] for c in g
                    if c["result"]["curve"]["steps"][-1] == 60 or c["result"].get("stopped_at")]
             for k, g in groups.items()}
    complete = {k: v for k, v in final.items() if len(v) >= PRIMARY_SEEDS}
    if "v1" not in complete or len(complete) < 2:
        return "v1", {"status": "pending", "seeds": {k: len(v) for k, v in final.items()}}
    control = float(np.mean(complete["v1"]))
    best = max((k for k in complete if k != "v1"), key=lambda k: np.mean(complete[k]))
    mean = float(np.mean(complete[best]))
    below = [c["seed"] for c in groups[(best,)]
             if c["result"]["curve"]["success"][-1] < c["result"]["curve"]["success"][0]]
    won = mean >= control + CLIMB_MARGIN and not below
    return (best if won else "v1"), {"status": "decided", "best": best, "best_mean": mean,
                                     "control_mean": control, "seeds_below_start": below}


def rl_climb(cells: list[dict], ctx: Context) -> list[str]:
    import json

    from torchrl_extoken.recipes import RECIPE_GRPO_V1

    summary = []
    for target, (start, suite) in CLIMB_TARGETS.items():
        chosen, _ = climb_choice(cells)
        pool = [c for c in cells if c["scale"] == "medium" and _climb_start(c) == start
                and _climb_suite(c) == suite and c["params"]["lever"] == chosen
                and c["params"]["protocol"] == "held_out"]
        # T3 (another suite) is reported from however many seeds ran, and says so
        needed = 1 if target == "T3" else PRIMARY_SEEDS
        if len(pool) < needed:
            summary.append(f"{target}: not measured yet ({len(pool)} of {needed} seeds)"
                           if target != "T3" else "T3: not measured yet")
            continue
        ends = [c["result"]["curve"]["success"][-1] for c in pool]
        steps = pool[0]["result"]["curve"]["steps"][-1]
        if target == "T1":
            summary.append(f"T1: greedy {_f(float(np.mean(ends)))} (lowest seed "
                           f"{_f(min(ends))}) at step {steps}")
        else:
            gains = [c["result"]["curve"]["success"][-1] - c["result"]["curve"]["success"][0]
                     for c in pool]
            summary.append(f"{target}: {float(np.mean(gains)):+.3f}"
                           + (f" ({suite}, {len(pool)} seed{'s' * (len(pool) > 1)}, "
                              f"{steps} steps)" if target == "T3" else ""))
    lines = ["**" + "; ".join(summary) + "**", ""]
    diag = ctx.results / "rl_climb" / "diagnosis" / "diagnosis.md" if ctx.results else None
    if diag is not None and diag.is_file():
        body = diag.read_text().split("\n")
        body = [ln.replace("## ", "#### ", 1) if ln.startswith("## ") else ln
                for ln in body[1:]]
        lines += ["### The diagnosis", "", *body, ""]
    lines += ["### The levers", "",
              "Greedy success (expected-value decoding) on all 500 spatial eval states, mean "
              "[95% t interval] over seeds; KL, clip fraction and gradient norm (before "
              "clipping) are means over the run's steps; steps to +10 points: the first eval "
              "step at which a cell's greedy success is 10 points above its start (median "
              "over seeds; n/a: not reached). s / step: collection and update per step as "
              "the cell measured it; cells ran beside 1-3 other jobs on 2 cores, so compare "
              "step times with care.", ""]
    rows = []
    for scale in ("small", "medium"):
        part = [c for c in cells if c["scale"] == scale]
        for (protocol, start, lever), group in _group(
                [{**c, "params": {**c["params"], "start": _climb_start(c)}} for c in part],
                "protocol", "start", "lever").items():
            res = [c["result"] for c in group]
            hist = [r["history"] for r in res]

            def mean_of(key):
                vals = [v for h in hist for v in h.get(key, []) if v is not None]
                return float(np.mean(vals)) if vals else None
            reach = [_steps_to_gain(c) for c in group]
            reached = [r for r in reach if r is not None]
            stopped = [r["stopped_at"] for r in res if r.get("stopped_at")]
            rows.append([f"{'screen' if scale == 'small' else 'confirm'}", protocol, start,
                         f"`{lever}`", _rate([r["curve"]["success"][0] for r in res]),
                         _rate([r["curve"]["success"][-1] for r in res]),
                         str(max(r["curve"]["steps"][-1] for r in res)),
                         str(int(np.median(reached))) if len(reached) == len(reach) else
                         (f"{len(reached)}/{len(reach)} seeds" if reached else NA),
                         _f(mean_of("losses/approx_kl"), 4), _f(mean_of("losses/clipfrac")),
                         _f(mean_of("losses/grad_norm"), 2),
                         _f(mean_of("train/groups_kept"), 1),
                         _f(float(np.mean([r["step_seconds"] for r in res])), 1),
                         str(len(res)) + (f" (stopped: {stopped})" if stopped else "")])
    lines += _table(["phase", "protocol", "start", "lever", "start success", "final success",
                     "steps", "steps to +10 pts", "approx KL", "clip frac", "grad norm",
                     "groups kept", "s / step", "seeds"], rows)
    screen = [c for c in cells if c["scale"] == "small"]
    if screen:
        def gains(c):
            r = c["result"]
            a, b = r.get("initial_per_task", {}), r.get("final_per_task", {})
            stack = [t for t in ("red_on_blue", "blue_on_red") if t in a]
            stacking = float(np.mean([b[t] - a[t] for t in stack])) if stack else 0.0
            return r["curve"]["success"][-1] - r["curve"]["success"][0], stacking
        ranked = sorted(screen, key=lambda c: gains(c), reverse=True)
        best = [c["params"]["lever"] for c in ranked if c["params"]["lever"] != "v1"][:2]
        lines += ["", "The screen by its step-20 gain (ties broken by the stacking tasks' gain): "
                  + ", ".join(f"`{c['params']['lever']}` {gains(c)[0]:+.3f} "
                              f"(stacking {gains(c)[1]:+.3f})" for c in ranked)
                  + f". Its best two, for the confirmation: {', '.join(f'`{b}`' for b in best)}."]
    lines += ["", "Levers: " + "; ".join(
        f"`{k}`: {json.dumps(c['result'].get('lever_changes', {}))}"
        for k, c in {c["params"]["lever"]: c for c in cells}.items()), ""]
    fig = Figure(figsize=(9, 3.8))
    panels = sorted({(c["params"]["protocol"], _climb_start(c)) for c in cells})
    for i, (protocol, start) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        for scale, style in (("small", ":"), ("medium", "-")):
            part = [c for c in cells if c["scale"] == scale and c["params"]["protocol"] == protocol
                    and _climb_start(c) == start]
            for (lever,), group in _group(part, "lever").items():
                xs = [c["result"]["curve"]["steps"] for c in group]
                ys = [c["result"]["curve"]["success"] for c in group]
                band = curve_bands(xs, ys)
                line, = ax.plot(band.x, band.mean, style,
                                label=f"{lever} ({'screen' if scale == 'small' else 'confirm'})")
                ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.15)
        ax.set_title(f"{protocol} protocol, {start} start", fontsize="small")
        ax.set_xlabel("RL step (512 rollouts each)")
        ax.set_ylabel("greedy success, 500 eval states")
        ax.legend(fontsize="x-small")
    fig.tight_layout()
    lines += [ctx.plot(fig, "rl_climb.png"), ""]
    chosen, why = climb_choice(cells)
    lines += ["### The rule and the recipe it chose", "", CLIMB_RULE, ""]
    if why["status"] == "pending":
        lines.append(f"Confirmation pending (seeds per lever at step 60: {why['seeds']}): "
                     "`RECIPE_GRPO` stays `RECIPE_GRPO_V1`.")
    else:
        lines.append(f"Best confirmed lever `{why['best']}`: {_f(why['best_mean'])} against "
                     f"`v1`'s {_f(why['control_mean'])} at step 60 (seeds below their start: "
                     f"{why['seeds_below_start'] or 'none'}); the rule chose `{chosen}`.")
    recipe = dict(RECIPE_GRPO_V1) if chosen == "v1" else {
        **RECIPE_GRPO_V1, **next(c["result"]["lever_changes"] for c in cells
                                 if c["params"]["lever"] == chosen)}
    lines += ["", f"RECIPE_GRPO = `{json.dumps(recipe, sort_keys=True)}`", ""]
    return lines


RENDERERS = {"rl_climb": rl_climb, "sample_efficiency": sample_efficiency, "diversity": diversity,
             "coverage": coverage, "k_ablation": k_ablation,
             "selector_learning": selector_learning, "recap": recap}


# ---------------------------------------------------------------- page


def _largest_scale(cells: list[dict]) -> tuple[str, list[str]]:
    present = sorted({c["scale"] for c in cells}, key=lambda s: SCALES.index(s)
                     if s in SCALES else len(SCALES))
    return present[-1], present


def _provenance(cells: list[dict]) -> list[str]:
    def distinct(get):
        return ", ".join(sorted({str(get(c)) for c in cells}))

    return [
        f"- code: `torchrl_extoken` source {distinct(lambda c: c['provenance']['source_fingerprint'])}; "
        f"torch {distinct(lambda c: c['provenance']['versions'].get('torch'))}, "
        f"torchrl {distinct(lambda c: c['provenance']['versions'].get('torchrl'))}",
        f"- machines: {distinct(lambda c: c['provenance']['machine'].get('gpu') or 'CPU')}; "
        f"cell wall time {_f(sum(c['wall_time_s'] for c in cells), 1)} s in all",
        f"- finished: {min(c['provenance']['finished_at'] for c in cells)} to "
        f"{max(c['provenance']['finished_at'] for c in cells)}",
        f"- commands: {distinct(lambda c: '`' + c['provenance']['command'] + '`')}",
    ]


def render(records: list[dict], ctx: Context, results_label: str) -> str:
    """The Markdown page for ``records``; writes the plots through ``ctx``."""
    by_benchmark = defaultdict(list)
    for r in records:
        by_benchmark[r["benchmark"]].append(r)
    lines = ["# Benchmark results", "",
             f"Generated by `python benchmarks/make_results.py` from the cell records under "
             f"`{results_label}` (`**/cells/*.json`); do not edit by hand. Intervals are "
             "two-sided 95% Student-t intervals over seeds (a single seed gives a degenerate "
             "one).", ""]
    for bench, title in SECTIONS.items():
        lines += [f"## {title} (`{bench}`)", ""]
        cells = by_benchmark.get(bench)
        if not cells:
            lines += [f"No results yet: no `{bench}` cell records.", ""]
            continue
        scale, present = _largest_scale(cells)
        if bench not in ALL_SCALES:
            cells = sorted((c for c in cells if c["scale"] == scale), key=lambda c: c["name"])
        others = [s for s in present if s != scale and bench not in ALL_SCALES]
        scale_line = [f"Scale `{scale}`: {len(cells)} cells, seeds "
                      f"{sorted({c['seed'] for c in cells})}"
                      + (f" (also recorded at: {', '.join(others)}; not shown)" if others
                         else "") + ".", ""]
        body = RENDERERS[bench](cells, ctx)
        # a section over every scale opens with its own summary line; its table says the scale
        lines += body if bench in ALL_SCALES else scale_line + body
        lines += ["", *_provenance(cells), ""]
    unknown = sorted(set(by_benchmark) - set(SECTIONS))
    if unknown:
        lines += ["## Other records", "",
                  *(f"- `{b}`: {len(by_benchmark[b])} cells (no section renders it)"
                    for b in unknown), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


DEFAULT_OUT = Path(__file__).parent / "RESULTS.md"
#: sections that render every scale (the screen and the confirmation)
ALL_SCALES = {"rl_climb"}


def write_headline(readme: Path, lines: list[str], name: str = "headline",
                   empty: str = "No sample-efficiency records yet.") -> None:
    """Replaces the README's block between the ``<!-- name:start -->`` and
    ``<!-- name:end -->`` markers (atomic; no markers: no-op)."""
    if not readme.is_file():
        return
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    text = readme.read_text()
    if start not in text or end not in text:
        return
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    body = lines or [empty]
    new = head + start + "\n" + "\n".join(body) + "\n" + end + tail
    if new != text:
        atomic_write(readme, lambda tmp: Path(tmp).write_text(new))


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default="results", help="folder searched for cells/*.json")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--threshold", type=float, default=None,
                        help="success level for interactions-to-threshold (default: the "
                             "reference method's final success at its largest budget)")
    parser.add_argument("--window", type=int, default=1,
                        help="trailing mean over this many evaluations before the threshold test")
    parser.add_argument("--readme", default=None,
                        help="README whose headline block (between the headline:start and "
                             "headline:end comments) gets the sample-efficiency verdict and "
                             "table (default: the repository's README when --out is the "
                             "default RESULTS.md, else none)")
    parser.add_argument("--reference", default="grpo",
                        help="the sample-efficiency method the ratios compare against")
    args = parser.parse_args(argv)
    out = Path(args.out)
    ctx = Context(out.parent / "plots", "plots", args.threshold, args.window, args.reference,
                  results=Path(args.results))
    records = load_cells(args.results)
    page = render(records, ctx, Path(args.results).as_posix())
    # a section that lost its records must not keep showing an old figure
    if ctx.plots.is_dir():
        for png in ctx.plots.glob("*.png"):
            if png not in ctx.written and png.name.startswith(tuple(SECTIONS)):
                png.unlink()
    atomic_write(out, lambda tmp: Path(tmp).write_text(page))
    readme = args.readme
    if readme is None and out.resolve() == DEFAULT_OUT.resolve():
        readme = DEFAULT_OUT.parents[1] / "README.md"
    if readme:
        write_headline(Path(readme), ctx.headline)
        write_headline(Path(readme), ctx.blocks.get("recap", []), "recap",
                       "No RECAP records yet.")
    print(f"wrote {out} ({len(records)} cell records, {len(ctx.written)} plots)", file=sys.stderr)
    return out


if __name__ == "__main__":
    main()
