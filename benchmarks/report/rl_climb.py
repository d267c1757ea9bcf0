"""The ``rl_climb`` section: the GRPO levers' screen and confirmation, and the recipe
the pre-registered rule chose.
"""

from __future__ import annotations

import json

import numpy as np
from matplotlib.figure import Figure

from torchrl_extoken.analysis import curve_bands
from torchrl_extoken.recipes import RECIPE_GRPO_V1

from .context import NA, PRIMARY_SEEDS, Context, ci, fmt, group_cells, md_table, rate, result_file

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
    groups = group_cells(confirm, "lever")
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


#: token following before and after ExToken RL under RECIPE_GRPO (benchmarks/selector_learning.py
#: --following), the kept target "token following after RL stays >= 0.95"
FOLLOWING_FILE = "selector_learning/small/following.json"


def _following_lines(ctx: Context) -> list[str]:
    payload, label = result_file(ctx, FOLLOWING_FILE)
    if payload is None or "before" not in payload or "recipe" not in payload:
        return [f"Token following after RL: not measured yet (`{label}`).", ""]
    before, after = payload["before"], payload["recipe"]
    steps = len(after.get("train_success", []))
    kept = "kept" if after["following"] >= 0.95 else "NOT kept"
    return [f"Token following after RL (the kept target, >= 0.95): {before['following']:.3f} "
            f"at the recipe's start, {after['following']:.3f} after {steps} steps of `extoken` "
            f"RL with `RECIPE_GRPO` and `RECIPE_SELECTOR` at 256 rollouts per step (seed 0; "
            f"every token on 20 eval states per task, feasible tokens, "
            f"{after['n_counted']} episodes counted): {kept}. From `{label}` "
            "(`python benchmarks/selector_learning.py --following`).", ""]


def rl_climb(cells: list[dict], ctx: Context) -> list[str]:
    """The section's lines: the targets, the diagnosis, the levers' table and curves,
    and the recipe the rule chose."""
    summary, intervals = [], []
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
        starts = [c["result"]["curve"]["success"][0] for c in pool]
        steps = pool[0]["result"]["curve"]["steps"][-1]
        intervals.append(f"{target} ({start} start, {suite}, step {steps}): start "
                         f"{rate(starts)}, end {rate(ends)}, gain "
                         f"{ci([b - a for a, b in zip(starts, ends)])}")
        if target == "T1":
            summary.append(f"T1: greedy {fmt(float(np.mean(ends)))} (lowest seed "
                           f"{fmt(min(ends))}) at step {steps}")
        else:
            gains = [c["result"]["curve"]["success"][-1] - c["result"]["curve"]["success"][0]
                     for c in pool]
            summary.append(f"{target}: {float(np.mean(gains)):+.3f}"
                           + (f" ({suite}, {len(pool)} seed{'s' * (len(pool) > 1)}, "
                              f"{steps} steps)" if target == "T3" else ""))
    lines = ["**" + "; ".join(summary) + "**", ""]
    if intervals:
        lines += ["Over seeds (greedy success on the 500 held-out eval states, mean [95% t "
                  "interval]): " + "; ".join(intervals) + ".", ""]
    lines += _following_lines(ctx)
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
        for (protocol, start, lever), group in group_cells(
                [{**c, "params": {**c["params"], "start": _climb_start(c)}} for c in part],
                "protocol", "start", "lever").items():
            res = [c["result"] for c in group]
            hist = [r["history"] for r in res]

            def mean_of(key, hist=hist):
                vals = [v for h in hist for v in h.get(key, []) if v is not None]
                return float(np.mean(vals)) if vals else None
            reach = [_steps_to_gain(c) for c in group]
            reached = [r for r in reach if r is not None]
            stopped = [r["stopped_at"] for r in res if r.get("stopped_at")]
            rows.append([f"{'screen' if scale == 'small' else 'confirm'}", protocol, start,
                         f"`{lever}`", rate([r["curve"]["success"][0] for r in res]),
                         rate([r["curve"]["success"][-1] for r in res]),
                         str(max(r["curve"]["steps"][-1] for r in res)),
                         str(int(np.median(reached))) if len(reached) == len(reach) else
                         (f"{len(reached)}/{len(reach)} seeds" if reached else NA),
                         fmt(mean_of("losses/approx_kl"), 4), fmt(mean_of("losses/clipfrac")),
                         fmt(mean_of("losses/grad_norm"), 2),
                         fmt(mean_of("train/groups_kept"), 1),
                         fmt(float(np.mean([r["step_seconds"] for r in res])), 1),
                         str(len(res)) + (f" (stopped: {stopped})" if stopped else "")])
    lines += md_table(["phase", "protocol", "start", "lever", "start success", "final success",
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
            for (lever,), group in group_cells(part, "lever").items():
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
        lines.append(f"Best confirmed lever `{why['best']}`: {fmt(why['best_mean'])} against "
                     f"`v1`'s {fmt(why['control_mean'])} at step 60 (seeds below their start: "
                     f"{why['seeds_below_start'] or 'none'}); the rule chose `{chosen}`.")
    recipe = dict(RECIPE_GRPO_V1) if chosen == "v1" else {
        **RECIPE_GRPO_V1, **next(c["result"]["lever_changes"] for c in cells
                                 if c["params"]["lever"] == chosen)}
    lines += ["", f"RECIPE_GRPO = `{json.dumps(recipe, sort_keys=True)}`", ""]
    return lines
