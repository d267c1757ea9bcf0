"""The ``selector_learning`` section: the selector's value against what token choice
can reach, and the offline replay of its update.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .context import Context, ci, fmt, group_cells, md_table, result_of


def _lookup(tokens, table) -> np.ndarray:
    """``table[token(s), s]`` per layout: ``tokens`` ``[T, I]``, ``table`` ``[K, T, I]``."""
    t = np.asarray(tokens, dtype=np.int64)[None]
    return np.take_along_axis(np.asarray(table, dtype=np.float64), t, 0)[0]


def _selector_replay(path: Path) -> list[str]:
    """The offline replay's table (``benchmarks/selector_replay.py``), when it has run."""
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
        se = "" if m["gap_closed_se"] is None else f" ({fmt(m['gap_closed_se'], 2)})"
        return [name, f"{fmt(m['gap_closed_mean'], 2)}{se}", fmt(m["p_sel_gain_mean"]),
                fmt(m["worst_dip"]), f"{m['seeds_below_start']}/{len(m['runs'])}"]

    rows = [row(f"`{name}`", m) for name, m in rec["variants"].items()]
    rows.append(row("full-information fit", rec["full_information_fit"]))
    return lines + md_table(["variant", "gap closed", "p_sel gain", "worst dip",
                           "seeds ending below start"], rows)


def selector_learning(cells: list[dict], ctx: Context) -> list[str]:
    """The section's lines: what token choice can reach, each variant against it, and
    the offline replay."""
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
    lines += md_table(["measure", "value"], [
        ["reachable: E[max_k p_k], naive (biased up)", fmt(summ["reachable_naive"])],
        ["reachable: held out (choose on half the rollouts, score on the other)", fmt(reach)],
        ["best token per task (one token for all layouts of a task)",
         fmt(summ["best_token_per_task"])],
        ["a uniform token", fmt(summ["uniform_token"])],
        ["greedy: best token per layout (oracle, counts luck)", fmt(summ["greedy_oracle"])],
        ["greedy: a uniform token", fmt(summ["greedy_uniform"])],
        ["greedy: the no-token baseline policy", fmt(base)]])
    lines += ["", "**Primary metric** (fixed before the run): the fraction of the sampled gap "
              "closed, (p_sel(end) - p_sel(start)) / (reachable held-out - p_sel(start)); "
              "target >= 0.5, with greedy eval success never below its start. Mean [95% t "
              "interval] over seeds; `paired d` is greedy end - start over the 500 layouts, "
              "per seed, then over seeds.", ""]
    rows, curves = [], {}
    for (variant,), group in group_cells(cells, "variant").items():
        start_g, end_g, start_p, end_p, closed, paired, ent, match, frozen = \
            [], [], [], [], [], [], [], [], []
        below = 0
        for c in group:
            evals = result_of(c, "evals")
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
            hist = result_of(c, "history")
            ent.append(hist[-1].get("train/token_entropy"))
            frozen.append(bool(result_of(c, "policy_bit_identical")))
            curves.setdefault(variant, []).append(
                ([e["step"] for e in evals], [e["success"] for e in evals],
                 [float(_lookup(e["tokens"], p).mean()) for e in evals]))
        rows.append([variant, ci(start_g), ci(end_g), ci(paired), ci(start_p), ci(end_p),
                     ci(closed), f"{below}/{len(group)}", ci(ent, 2),
                     f"{sum(match)}/{len(match)}", f"{sum(frozen)}/{len(frozen)}"])
    lines += md_table(["variant", "greedy start", "greedy end", "paired d", "p_sel start",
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
