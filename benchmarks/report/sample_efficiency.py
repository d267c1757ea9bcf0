"""The ``sample_efficiency`` section: the pre-registered verdict, final success per
method and budget, interactions to a success threshold, and the selector's regret.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from torchrl_extoken.analysis import (
    bootstrap_seeds,
    curve_bands,
    interactions_ratio,
    interactions_to_threshold,
    paired_bootstrap,
)

from .context import (
    NA,
    PRIMARY_SEEDS,
    Context,
    band_axes,
    ci,
    curve_of,
    fmt,
    group_cells,
    md_table,
    order_key,
    paired_finals,
    rate,
    result_of,
    verdict_word,
)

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



def _mean_curve(cells: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = zip(*(curve_of(c, "success") for c in cells))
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
        pair = paired_finals(groups, subject, ref)
        if pair is None:
            continue
        m = paired_bootstrap(*pair)
        parts.append((ref, m))
        rows.append([f"{subject[0]}@{subject[1]} - {ref[0]}@{ref[1]}",
                     f"{fmt(pair[0].mean())} - {fmt(pair[1].mean())}",
                     f"{m.mean:+.3f} [{m.lo:+.3f}, {m.hi:+.3f}]", str(m.n), str(pair[0].shape[1])])
    if rows:
        lines += md_table(["paired difference", "success", "mean [95% bootstrap]", "seeds",
                         "states per seed"], rows) + [""]
    if all(n >= PRIMARY_SEEDS for n in have.values()) and len(parts) == len(references):
        said = " and ".join(f"{verdict_word(m)} {_label(r)} ({m.mean:+.3f} "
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
            + (f"{fmt(point, 2)}" + (f" [{fmt(lo, 2)}, {fmt(hi, 2)}]" if lo is not None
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
    lines += oracle_lines(groups, ctx)
    lines += diagnostics_lines(groups)
    return lines


def _tail_mean(values, n: int = 10):
    values = [v for v in (values or []) if v is not None]
    return float(np.mean(values[-n:])) if values else None


def diagnostics_lines(groups: dict) -> list[str]:
    """What the records say about why a method leads or trails: per (method, budget)."""
    rows = []
    for (m, b), group in groups.items():
        res = [c["result"] for c in group]
        entropy = [_tail_mean(r.get("selector_history", {}).get("train/token_entropy"))
                   for r in res]
        rows.append([f"{m}@{b}", str(len(group)),
                     ci([_tail_mean(r.get("groups_kept")) for r in res], 1),
                     rate([_tail_mean(r.get("train_success")) for r in res]),
                     rate([r.get("initial_success") for r in res]),
                     rate([r["curve"]["success"][-1] for r in res]),
                     ci(entropy) if any(e is not None for e in entropy) else NA])
    return ["Diagnostics (mean [95% t] over seeds; the last 10 RL steps for groups kept of "
            "B/8, sampled train success and the token draw's entropy in nats; the periodic "
            "eval at the start and the end):", "",
            *md_table(["cell", "seeds", "groups kept", "sampled success", "eval start",
                     "eval end", "token entropy"], rows), ""]


def oracle_lines(groups: dict, ctx: Context, plot_name: str = "sample_efficiency_regret.png"
                 ) -> list[str]:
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
            rows.append([str(step), rate(succ), rate(orac), ci([o - s for o, s in zip(orac, succ)])])
        finals = [c["result"]["final"] for c in group if "oracle" in c["result"].get("final", {})]
        if finals:
            rows.append(["final", rate([f["success"] for f in finals]), rate([f["oracle"] for f in finals]),
                         ci([f["oracle"] - f["success"] for f in finals])])
        lines += [f"`{m}` @ {b}:", ""] + md_table(["RL step", "selector", "oracle", "regret"], rows) + [""]
        band = curve_bands([c["result"]["oracle_curve"]["steps"] for c in group],
                           [np.subtract(c["result"]["oracle_curve"]["oracle"],
                                        c["result"]["oracle_curve"]["success"]) for c in group])
        line, = ax.plot(band.x, band.mean, label=f"{m}@{b}")
        ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.2)
    ax.set(xlabel="RL step", ylabel="oracle - selector (eval success)",
           title="selector regret (periodic eval states)")
    ax.legend(fontsize="small")
    fig.tight_layout()
    lines += [ctx.plot(fig, plot_name), ""]
    return lines


def sample_efficiency(cells: list[dict], ctx: Context) -> list[str]:
    """The section's lines: the verdict, final success per method and budget,
    interactions to the threshold; fills the README's headline block."""
    groups = group_cells(cells, "method", "budget")
    methods = sorted({k[0] for k in groups}, key=order_key)
    budgets = sorted({k[1] for k in groups}, key=order_key)
    if any("final" in c["result"] for c in cells):
        lines = _verdict(groups, ctx)
    else:
        lines = [*PRE_REGISTERED, "", "(These records have no final paired eval: they predate "
                 "the verdict's grid, which is `--scale medium`.)", ""]
    final_of = ("on all eval states (the final paired eval)"
                if all("final" in c["result"] for c in cells) else "at the last eval")
    lines += [f"Final eval success {final_of} (mean [95% t interval] over seeds):", ""]
    rows = [[str(m)] + [rate([result_of(c, "final_success") for c in groups[(m, b)]])
                        if (m, b) in groups else NA for b in budgets] for m in methods]
    table = md_table(["method"] + [f"budget={b}" for b in budgets], rows)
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
        top = max((b for m, b in groups if m == ctx.reference), key=order_key, default=None)
        if top is None:
            threshold, what = 0.5, f"no {ctx.reference} cells: the fallback 0.5"
        else:
            # the end of the reference's seed-mean curve: its seeds' curves end at different
            # interaction counts, and the band (no extrapolation) stops at the earliest end,
            # so the mean of their final values can lie above every point of the band
            xs, ys = zip(*(curve_of(c, "success") for c in groups[(ctx.reference, top)]))
            threshold = float(curve_bands(xs, ys).mean[-1])
            what = (f"{ctx.reference}@{top}'s final success on its seed-mean curve, at the "
                    "last interaction count every seed reached")
    lines += ["", f"Interactions to reach success >= {fmt(threshold, 3)} ({what}) on the seed-mean "
              f"curve (trailing mean over {ctx.window} evaluation(s)); ratio = reference "
              f"({ctx.reference}) interactions / method interactions at the same budget "
              "(> 1: fewer interactions than the reference):", ""]
    reached = {}
    for key, group in groups.items():
        xs, ys = zip(*(curve_of(c, "success") for c in group))
        band = curve_bands(xs, ys)
        reached[key] = interactions_to_threshold(band.x, band.mean, threshold,
                                                 window=ctx.window)
    rows = []
    for (m, b), group in groups.items():
        per_seed = [interactions_to_threshold(*curve_of(c, "success"), threshold,
                                              window=ctx.window) for c in group]
        ref = reached.get((ctx.reference, b))
        ratio = interactions_ratio(ref, reached[(m, b)]) if (ctx.reference, b) in groups else None
        rows.append([str(m), str(b), fmt(reached[(m, b)], 0) if reached[(m, b)] is not None
                     else "not reached", f"{sum(p is not None for p in per_seed)}/{len(group)}",
                     fmt(ratio, 2)])
    lines += md_table(["method", "budget", "interactions", "seeds reaching", "ratio"], rows)
    by_steps = all("steps" in c["result"]["curve"] for c in cells)
    rows_ = 2 if by_steps else 1
    fig = Figure(figsize=(5 * len(budgets), 3.6 * rows_))
    for i, b in enumerate(budgets):
        ax = fig.add_subplot(rows_, len(budgets), i + 1)
        band_axes(ax, {k: v for k, v in groups.items() if k[1] == b}, "success",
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
