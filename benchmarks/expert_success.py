"""Expert success per task and mode, over every feasible (init state, mode) pair.

For each suite task and each split, runs the scripted expert once per init state and
per mode that is feasible from it (and, for contrast, per infeasible one), and writes
``results/expert_success.json`` and a Markdown table ``results/expert_success.md``.

Usage::

    python benchmarks/expert_success.py [--suites spatial object goal long] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mujoco
import numpy as np
from tqdm.auto import tqdm

from torchrl_extoken.envs import SUITES, get_suite, init_states
from torchrl_extoken.envs.suite.experts import rollout_experts
from torchrl_extoken.recipes import versions, write_results


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suites", nargs="+", default=list(SUITES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/expert_success")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    jobs = [(s, t) for s in args.suites for t in range(len(get_suite(s).tasks))]
    for suite, task_id in tqdm(jobs, desc="experts"):
        task = get_suite(suite).tasks[task_id]
        for split in ("train", "eval"):
            layouts, variants = init_states(suite, task_id, split)
            feas = np.stack([task.feasible_modes(layouts[i], variants[i])
                             for i in range(len(layouts))])
            inits, modes = np.nonzero(np.ones_like(feas))
            out = rollout_experts(suite, task_id, inits, modes, split=split,
                                  rng=np.random.default_rng([args.seed, task_id]))
            ok = feas[inits, modes]
            for m, mode in enumerate(task.modes):
                sel_f, sel_i = (modes == m) & ok, (modes == m) & ~ok
                rows.append({
                    "suite": suite, "task": task.name, "split": split, "mode": mode,
                    "feasible_episodes": int(sel_f.sum()),
                    "feasible_success": float(out["success"][sel_f].mean()) if sel_f.any() else None,
                    "mean_length": float(out["length"][sel_f & out["success"]].mean())
                    if (sel_f & out["success"]).any() else None,
                    "infeasible_episodes": int(sel_i.sum()),
                    "infeasible_success": float(out["success"][sel_i].mean()) if sel_i.any() else None,
                })
    feasible = [r for r in rows if r["feasible_episodes"]]
    total = sum(r["feasible_episodes"] for r in feasible)
    overall = sum(r["feasible_success"] * r["feasible_episodes"] for r in feasible) / total
    result = {"rows": rows, "overall_feasible_success": overall, "episodes": total,
              "versions": versions(), "seed": args.seed,
              "seconds": time.perf_counter() - t0}

    def fmt(v):
        return "–" if v is None else f"{v:.2f}"

    lines = ["| suite | task | mode | train success (n) | eval success (n) | "
             "mean length | infeasible success (n) |", "|---|---|---|---|---|---|---|"]
    by_key = {(r["suite"], r["task"], r["mode"], r["split"]): r for r in rows}
    for suite in args.suites:
        for task in get_suite(suite).tasks:
            for mode in task.modes:
                tr, ev = by_key[(suite, task.name, mode, "train")], by_key[(suite, task.name, mode, "eval")]
                inf_n = tr["infeasible_episodes"] + ev["infeasible_episodes"]
                inf_s = [x for x in (tr, ev) if x["infeasible_episodes"]]
                inf_rate = (sum(x["infeasible_success"] * x["infeasible_episodes"] for x in inf_s)
                            / inf_n) if inf_n else None
                lines.append(
                    f"| {suite} | {task.name} | {mode} | {fmt(tr['feasible_success'])} "
                    f"({tr['feasible_episodes']}) | {fmt(ev['feasible_success'])} "
                    f"({ev['feasible_episodes']}) | {fmt(tr['mean_length']) if tr['mean_length'] is None else round(tr['mean_length'])} | "
                    f"{fmt(inf_rate)} ({inf_n}) |")
    lines.append(f"\nOverall feasible success: {overall:.4f} over {total} episodes "
                 f"(mujoco {mujoco.__version__}).")
    text = "\n".join(lines) + "\n"
    out = Path(args.out)
    write_results(out.parent, out.name, result, table=text)
    print(text)
    return result


if __name__ == "__main__":
    main()
