"""The few-shot verdict (#33): ExToken against GRPO from the few-shot start, where RL climbs.

The rule below was written, with ``benchmarks/sample_efficiency.py``'s docstring, before the
grid's first cell; the section renders it whatever the records say, then the pilot's power
estimate, the verdict (or what it still waits for), the curves, and the records' "why".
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
    seeds_for_power,
)

from .context import NA, Context, ci, curve_of, fmt, group_cells, md_table, paired_finals, rate
from .grid_time import phase_rows, time_lines
from .sample_efficiency import diagnostics_lines, oracle_lines

#: the arms, as (method, budget)
ARM, ARM_512 = ("extoken_recipe", 256), ("extoken_recipe", 512)
GRPO_256, GRPO_512, UNIFORM = ("grpo", 256), ("grpo", 512), ("uniform", 256)
PRIMARY, SECONDARY = (GRPO_256, GRPO_512, ARM), (ARM_512, UNIFORM)
#: the peer protocol's arms (trained on the eval states they report on), and the held-out
#: arm each sits beside
PEER = {("grpo_peer", 512): GRPO_512, ("extoken_recipe_peer", 512): ARM_512}
#: the pilot the power estimate reads, and the difference it must detect
PILOT_ARMS, PILOT_SEEDS, DELTA = (GRPO_256, ARM), (0, 1), 0.03
MIN_SEEDS, SECONDARY_SEEDS = 5, 3
#: shards the grid runs on at once (one per core): machine hours = cell hours / SHARDS
SHARDS = 2
#: the cost target: machine hours on a machine whose B=512 step takes REFERENCE_STEP_S
TARGET_HOURS, REFERENCE_STEP_S = 6.0, 12.0

RULE = [
    "**The rule, fixed before the grid's first cell** (also in "
    "`benchmarks/sample_efficiency.py`). From the paper's few-shot start (K=3, the SFT on 2 "
    "demos per cluster, 2,000 steps; warm-up seed = RL seed), spatial, all 10 tasks, "
    "`RECIPE_GRPO` as #31 left it. Arms: GRPO@256, GRPO@512 and the ExToken arm@256 "
    "(`extoken_recipe`: mode `extoken` with `RECIPE_SELECTOR`, one selector token per "
    "rollout); secondary, 3 seeds: the ExToken arm@512 and `uniform`@256. The selector's "
    "cross-entropy warm-up reads the cluster labels of all 50 demos per task (it sees only "
    "the initial observation; the policy's SFT saw 6 demos per task). 100 RL steps, by the "
    "rule on #31's T2 cells (GRPO@512's seed mean rose more than 2 points from step 40 to "
    "60). Seeds: a pilot "
    "(seeds 0 and 1 of GRPO@256 and the ExToken arm@256) gives the seeds for 80% power "
    "against a 3-point paired difference at 256 (two-sided paired t-test at 5% over seeds, "
    "the seed spread floored by the eval noise: `analysis.seeds_for_power`); the primary "
    "arms run at least that many and no fewer than 5, the pilot cells counting. "
    "**Primary (a)**: GRPO@512's interactions to reach its own final success over the "
    "ExToken arm@256's interactions to reach it, on the seed-mean curves of the periodic "
    "evals (> 1: ExToken needs fewer), with a bootstrap interval over seeds in which a draw "
    "that never reaches it counts as 0; a win if the interval lies above 1, a loss below 1. "
    "**Primary (b)**: final success of the ExToken arm@256 against GRPO@256, paired over the "
    "500 eval states, bootstrap over seeds then states; a win if the interval lies above 0, "
    "a loss below 0, else not resolved. **Secondary**: the ExToken arm@512 against GRPO@512, "
    "final, paired; curve areas (the mean periodic eval success over the RL steps). "
    "**The peer protocol, once** (added with the grid's first run, before any cell "
    "finished): GRPO@512 and the ExToken arm@512, seed 0, trained on the eval states they "
    "report on; shown apart, labelled, never in the verdict.",
]


def pilot_estimate(groups: dict):
    """The power estimate from the pilot's paired finals (None until the pilot is in)."""
    def pilot(key):
        return {c["seed"]: c for c in groups.get(key, [])
                if c["seed"] in PILOT_SEEDS and "final" in c["result"]}

    if not all(len(pilot(k)) == len(PILOT_SEEDS) for k in PILOT_ARMS):
        return None
    pilot_groups = {k: list(pilot(k).values()) for k in PILOT_ARMS}
    arm, grpo = paired_finals(pilot_groups, ARM, GRPO_256)
    return seeds_for_power(arm, grpo, delta=DELTA)


def planned_seeds(estimate) -> int:
    """The primary arms' seeds: the estimate's, at least :data:`MIN_SEEDS`."""
    if estimate is None:
        return MIN_SEEDS
    return MIN_SEEDS if estimate.seeds is None else max(MIN_SEEDS, estimate.seeds)


def _mean_curve(cells: list[dict]):
    band = curve_bands(*zip(*(curve_of(c, "success") for c in cells)))
    return band.x, band.mean


def interactions_ratio_zero(arm_cells: list[dict], ref_cells: list[dict]) -> float:
    """(a): the reference's interactions to its own final success over the arm's; 0 where
    the arm's seed-mean curve never reaches it (so a bootstrap interval stays finite)."""
    rx, ry = _mean_curve(ref_cells)
    # the reference reaches its own last value by definition: the tolerance only absorbs
    # the rounding between the band's mean and the trailing-mean test
    threshold = float(ry[-1]) - 1e-9
    reference = interactions_to_threshold(rx, ry, threshold)
    arm = interactions_to_threshold(*_mean_curve(arm_cells), threshold)
    return 0.0 if arm is None else interactions_ratio(reference, arm)


def curve_area(cell: dict) -> float:
    """The mean periodic eval success over the RL steps (trapezoids, normalised by the steps)."""
    steps, success = cell["result"]["curve"]["steps"], cell["result"]["curve"]["success"]
    if len(steps) < 2:
        return float(success[0])
    return float(np.trapezoid(success, steps) / (steps[-1] - steps[0]))


def machine_hours(cells: list[dict]) -> float:
    """The grid's machine hours: its cells' wall time (all segments) over the shards."""
    return sum(c["wall_time_s"] for c in cells) / 3600 / SHARDS


def _with_final(groups: dict, key, n: int) -> int:
    return sum("final" in c["result"] for c in groups.get(key, []) if c["seed"] < n)


def _ratio_text(point, lo, hi) -> str:
    if point is None:
        return NA
    return f"{fmt(point, 2)} [{fmt(lo, 2)}, {fmt(hi, 2)}]" if lo is not None else \
        f"{fmt(point, 2)} (interval undefined)"


def _a_word(lo, hi) -> str:
    if lo is not None and lo > 1:
        return "reaches GRPO@512's final success with fewer interactions than GRPO@512"
    if hi is not None and hi < 1:
        return "needs more interactions than GRPO@512 to reach GRPO@512's final success"
    return "is not resolved from GRPO@512 in interactions to GRPO@512's final success"


def _b_word(m) -> str:
    return ("beats" if m.lo > 0 else "trails" if m.hi < 0 else "is not resolved from")


def verdict_lines(groups: dict, cells: list[dict], n_seeds: int) -> list[str]:
    """The verdict sentence and its summary line, or the pending line with provisional numbers."""
    have = {k: _with_final(groups, k, n_seeds) for k in PRIMARY}
    complete = all(v >= n_seeds for v in have.values())
    arm = [c for c in groups.get(ARM, []) if "final" in c["result"] and c["seed"] < n_seeds]
    ref = [c for c in groups.get(GRPO_512, []) if "final" in c["result"] and c["seed"] < n_seeds]
    lines = []
    a = bootstrap_seeds(interactions_ratio_zero, [arm, ref]) if arm and ref else None
    pair = paired_finals({k: [c for c in groups.get(k, []) if c["seed"] < n_seeds]
                          for k in (ARM, GRPO_256)}, ARM, GRPO_256)
    b = paired_bootstrap(*pair) if pair is not None else None
    hours = machine_hours(cells)
    if complete and a is not None and b is not None:
        point, lo, hi, _ = a
        lines += [f"**The ExToken arm@256 {_a_word(lo, hi)} (ratio {_ratio_text(point, lo, hi)}), "
                  f"and {_b_word(b)} GRPO@256 in final success ({b.mean:+.3f} "
                  f"[{b.lo:+.3f}, {b.hi:+.3f}] on the 500 paired eval states), over "
                  f"{n_seeds} seeds from the few-shot start.**", "",
                  f"Few-shot verdict: (a) {_ratio_text(point, lo, hi)}; (b) {b.mean:+.3f} "
                  f"[{b.lo:+.3f}, {b.hi:+.3f}]; seeds {n_seeds}; grid {hours:.1f} machine hours",
                  ""]
        return lines
    lines += ["**Few-shot verdict pending**: primary cells with a final paired eval so far: "
              + ", ".join(f"{m}@{bud} {have[(m, bud)]}/{n_seeds}" for m, bud in PRIMARY)
              + f"; {hours:.1f} machine hours so far.", ""]
    provisional = []
    if a is not None:
        provisional.append(f"(a) {_ratio_text(*a[:3])} on {len(arm)} and {len(ref)} seeds")
    if b is not None:
        provisional.append(f"(b) {b.mean:+.3f} [{b.lo:+.3f}, {b.hi:+.3f}] on {b.n} paired seeds")
    if provisional:
        lines += ["Provisional, not the verdict (fewer seeds than the rule asks): "
                  + "; ".join(provisional) + ".", ""]
    return lines


def _secondary(groups: dict) -> list[str]:
    lines = []
    pair = paired_finals(groups, ARM_512, GRPO_512)
    if pair is not None:
        m = paired_bootstrap(*pair)
        lines += [f"Secondary: the ExToken arm@512 against GRPO@512, final success paired over "
                  f"the 500 eval states: {m.mean:+.3f} [{m.lo:+.3f}, {m.hi:+.3f}], {m.n} seeds "
                  f"({_b_word(m)}).", ""]
    rows = [[f"{k[0]}@{k[1]}", str(len(v)), rate([curve_area(c) for c in v]),
             rate([c["result"]["initial_success"] for c in v]),
             rate([c["result"]["final_success"] for c in v])]
            for k, v in groups.items()]
    if rows:
        lines += ["Curve areas (mean periodic eval success over the RL steps, 20 eval states "
                  "per task) and success at the start and at the end (the final paired eval "
                  "on all 500 states), mean [95% t] over seeds:", "",
                  *md_table(["arm", "seeds", "curve area", "start", "final"], rows), ""]
    return lines


def _power_lines(estimate, n_seeds: int) -> list[str]:
    if estimate is None:
        return [f"Power estimate: pending (the pilot, seeds {list(PILOT_SEEDS)} of "
                "GRPO@256 and the ExToken arm@256, is not in yet); the primary arms plan "
                f"{n_seeds} seeds until then.", ""]
    needed = "more than 100" if estimate.seeds is None else str(estimate.seeds)
    return [f"Power estimate from the pilot (ExToken arm@256 - GRPO@256, seeds "
            f"{list(PILOT_SEEDS)}): difference {estimate.pilot_difference:+.3f}; sd of one "
            f"seed's paired difference {estimate.sd_seed_difference:.4f} (seed spread "
            f"{estimate.between:.4f}, eval noise alone {estimate.within:.4f}); seeds for 80% "
            f"power against {DELTA:.2f}: {needed}; seeds used: {n_seeds}.", ""]


def grid_step_seconds(groups: dict) -> float | None:
    """This machine's B=512 step timed in the grid itself: the mean collect + update time
    per RL step of its GRPO@512 cells (held-out; evals left out), None before the first."""
    rows = phase_rows(groups.get(GRPO_512, [])).get(GRPO_512, [])
    return float(np.mean([r["collect"] + r["update"] for r in rows])) if rows else None


def planned_cells(n_seeds: int) -> dict[tuple, int]:
    """The grid's cells per arm: the primary arms on ``n_seeds``, the secondary on
    :data:`SECONDARY_SEEDS`, the peer protocol's on 1."""
    return {**{k: n_seeds for k in PRIMARY}, **{k: SECONDARY_SEEDS for k in SECONDARY},
            **{k: 1 for k in PEER}}


def projected_hours(groups: dict, n_seeds: int) -> tuple[int, int, float | None]:
    """(finished cells, planned cells, the grid's projected machine hours): each missing
    cell at its arm's median cell hours, or, for an arm with none yet, at the median of the
    finished cells' hours scaled to its budget (rollouts per step); None before any cell."""
    plan = planned_cells(n_seeds)
    done = {k: [c for c in groups.get(k, []) if c["seed"] < n] for k, n in plan.items()}
    finished = [c for group in done.values() for c in group]
    if not finished:
        return 0, sum(plan.values()), None
    per_rollout = float(np.median([c["wall_time_s"] / c["params"]["budget"] for c in finished]))
    missing = 0.0
    for (method, budget), n in plan.items():
        own = [c["wall_time_s"] for c in done[(method, budget)]]
        each = float(np.median(own)) if own else per_rollout * budget
        missing += max(0, n - len(own)) * each
    total = (sum(c["wall_time_s"] for c in finished) + missing) / 3600 / SHARDS
    return len(finished), sum(plan.values()), total


def _cost_lines(cells: list[dict], step_s: float | None, grid_step_s: float | None = None,
                projection: tuple | None = None) -> list[str]:
    hours = machine_hours(cells)
    ahead = []
    if projection is not None and projection[2] is not None:
        ahead = [f"Cells finished: {projection[0]} of {projection[1]}; at the finished cells' "
                 f"pace the whole grid comes to ~{projection[2]:.1f} machine hours (a "
                 "projection, not a measurement).", ""]
    source = "the fastest of #31's T2 cells"
    if grid_step_s is not None:  # timed in the same run as the grid, as #33 asks
        step_s, source = grid_step_s, "the mean of this grid's GRPO@512 cells, evals left out"
    if step_s is None:
        return [f"Cost: {hours:.1f} machine hours so far (cells' wall time over {SHARDS} "
                "shards); this machine's B=512 step is not recorded here.", "", *ahead]
    target = TARGET_HOURS * (step_s / SHARDS) / REFERENCE_STEP_S
    return [f"Cost: {hours:.1f} machine hours so far (cells' wall time, every segment, over "
            f"{SHARDS} shards on {SHARDS} cores), against the target of {TARGET_HOURS:.0f} h on a "
            f"machine whose B=512 step takes {REFERENCE_STEP_S:.0f} s, scaled by this machine's: "
            f"{step_s:.1f} s per B=512 step ({source}) with {SHARDS} cells "
            f"side by side ({step_s / SHARDS:.1f} "
            f"s of the machine's time), so a target of {target:.1f} h here.", "", *ahead]


def _why_lines(groups: dict) -> list[str]:
    rows = []
    for (m, b), group in groups.items():
        whys = [c["result"]["why"] for c in group if "why" in c["result"]]
        if not whys:
            continue

        def of(when, *path, whys=whys):
            out = []
            for w in whys:
                v = w[when]
                for p in path:
                    v = None if v is None else v.get(p)
                out.append(v)
            return out

        rows.append([f"{m}@{b}", str(len(whys)),
                     f"{ci(of('start', 'diversity', 'similarity'))} -> "
                     f"{ci(of('end', 'diversity', 'similarity'))}",
                     f"{ci(of('start', 'diversity', 'mode_entropy'))} -> "
                     f"{ci(of('end', 'diversity', 'mode_entropy'))}",
                     f"{ci(of('start', 'diversity', 'successful', 'mode_entropy'))} -> "
                     f"{ci(of('end', 'diversity', 'successful', 'mode_entropy'))}",
                     f"{rate(of('start', 'following', 'following'))} -> "
                     f"{rate(of('end', 'following', 'following'))}"
                     if whys[0]["start"].get("following") else NA])
    if not rows:
        return []
    modes = {}
    for (m, b), group in groups.items():
        for c in group:
            for name, e in c["result"].get("why", {}).get("end", {}).get(
                    "diversity", {}).get("success_per_mode", {}).items():
                modes.setdefault((f"{m}@{b}", name), []).append(e["success"])
    lines = ["Why, from the records (start -> end of RL, mean [95% t] over seeds): the "
             "diversity of the policy's *sampled* rollouts per train state (4 states per task, "
             "4 rollouts each, its RL distribution: similarity of the trajectory embeddings, "
             "lower is more diverse; entropy of the executed modes in nats, over all rollouts "
             "and over the successful ones of states with two or more), and token following "
             "(greedy, every token on 10 eval states per task, feasible tokens):", "",
             *md_table(["arm", "seeds", "similarity", "mode entropy", "mode entropy (successful)",
                        "token following"], rows), ""]
    if modes:
        names = sorted({n for _, n in modes})
        arms = sorted({a for a, _ in modes})
        lines += ["Sampled success per executed mode at the end of RL (mean over seeds):", "",
                  *md_table(["arm", *names], [[a, *(fmt(float(np.mean(modes[(a, n)])))
                                                    if (a, n) in modes else NA for n in names)]
                                             for a in arms]), ""]
    return lines


def peer_lines(peer: dict, held_out: dict) -> list[str]:
    """The peer protocol's cells beside the held-out arm of the same seed (labelled apart:
    never part of the verdict)."""
    rows = []
    for key, group in peer.items():
        twin = {c["seed"]: c for c in held_out.get(PEER[key], [])}
        for c in group:
            rows.append(_peer_row(f"{key[0]}@{key[1]}", "peer", c))
            if c["seed"] in twin:
                rows.append(_peer_row(f"{twin[c['seed']]['params']['method']}@{key[1]}",
                                      "held-out", twin[c["seed"]]))
    if not rows:
        return []
    return ["The peer protocol, once (seed 0; RL trains on the 50 eval init states per task "
            "that it is evaluated on, as SimpleVLA-RL and RIPT-VLA report), beside the "
            "held-out arm of the same seed: greedy success on the periodic evals (the first 20 "
            "eval states per task; the peer arms trained on them) at the start and the last "
            "step, and the final eval on all 50 per task:", "",
            *md_table(["arm", "protocol", "seed", "start", "last periodic", "gain", "final (500)"],
                      rows), ""]


def _peer_row(label: str, protocol: str, cell: dict) -> list[str]:
    success = cell["result"]["curve"]["success"]
    return [label, protocol, str(cell["seed"]), fmt(success[0]), fmt(success[-1]),
            f"{success[-1] - success[0]:+.3f}", fmt(cell["result"]["final_success"])]


def _curves(groups: dict, ctx: Context) -> str:
    budgets = sorted({b for _, b in groups})
    fig = Figure(figsize=(5 * len(budgets), 7.2))
    for i, b in enumerate(budgets):
        for row, x_key in enumerate(("interactions", "steps")):
            ax = fig.add_subplot(2, len(budgets), row * len(budgets) + i + 1)
            for key, group in ((k, v) for k, v in groups.items() if k[1] == b):
                band = curve_bands([c["result"]["curve"][x_key] for c in group],
                                   [c["result"]["curve"]["success"] for c in group])
                line, = ax.plot(band.x, band.mean, label=f"{key[0]} (n={band.n})")
                ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.2)
            ax.set(xlabel="interactions" if x_key == "interactions" else "RL step",
                   ylabel="eval success (20 states per task)", title=f"budget={b}, held-out")
            ax.legend(fontsize="small")
    fig.tight_layout()
    return ctx.plot(fig, "sample_efficiency_fewshot.png")


#: why #19's medium grid took so long, and what was cut before this one (the figures
#: themselves are the tables' numbers, read from the cells)
TIME_CUTS = (
    "#19's medium grid ran two shards, each with its own `MultiSyncCollector` (two worker "
    "processes beside the main one): six busy processes on two cores, so a cell's collection "
    "time depended on what else ran beside it (the spread of its 512 column above). Its "
    "outliers are single cells, one phase each, while the other cells of the same arm ran "
    "at the median: that points at load beside the grid in those hours, not at the grid's "
    "settings (the records do not say what ran). Cut before this grid: one cell per core, "
    "each in one process (`collector=\"single\"`, one torch thread), oracle sweeps for the "
    "ExToken arm only and only every 20 steps, periodic evals on 20 states per task.")


def fewshot(cells: list[dict], ctx: Context, step_s: float | None = None,
            before: list[dict] | None = None) -> list[str]:
    """The section's lines: the rule, the power estimate, the verdict, the secondary
    comparisons, the curves, the diagnostics, the records' "why" and the peer protocol
    (apart); ``step_s`` is this machine's B=512 step from #31's T2 cells, for the cost
    target until the grid's own GRPO@512 cells time it; ``before``: #19's medium cells,
    for where the time went."""
    everything = group_cells(cells, "method", "budget")
    peer = {k: v for k, v in everything.items() if k in PEER}
    groups = {k: v for k, v in everything.items() if k not in PEER}  # the held-out protocol
    estimate = pilot_estimate(groups)
    n_seeds = planned_seeds(estimate)
    verdict = verdict_lines(groups, cells, n_seeds)
    # the README's results block opens with it (the pending line until the grid is in)
    ctx.blocks["fewshot"] = [x for x in verdict if x][:2]
    lines = ["### The verdict where RL climbs: from the few-shot start", "", *RULE, "",
             *_power_lines(estimate, n_seeds), *verdict,
             *_secondary(groups), *_cost_lines(cells, step_s, grid_step_seconds(groups),
                                             projected_hours(everything, n_seeds)),
             *time_lines(before or [], "#19's medium grid"), TIME_CUTS, "",
             *time_lines(cells, "this grid")]
    lines += ["Curves per arm and budget (seed mean and 95% t band; periodic greedy evals on "
              "20 eval states per task; held-out protocol):", "", _curves(groups, ctx), ""]
    lines += oracle_lines(groups, ctx, "sample_efficiency_fewshot_regret.png")
    lines += diagnostics_lines(groups)
    lines += _why_lines(groups)
    lines += peer_lines(peer, groups)
    return lines
