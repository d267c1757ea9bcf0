"""Tokens that fit a task on their own: ``K="auto"`` and ``features="auto"`` against a fixed K=3.

For every suite (the four of ``SUITES`` and the ``held_out`` one, whose push task moves
every object the same way in every mode, :class:`~torchrl_extoken.envs.suite.tasks.ApproachPushTask`),
demos are generated (``--demos-per-task`` per task, ``--seed``) and tokens are fitted per
task with the default :class:`~torchrl_extoken.tokens.StatePathEncoder` four ways:

* ``K=3``: the fixed K, the encoder's own features (every task of these suites has 3
  true modes, so this is the oracle K);
* ``K=auto``: K chosen per task by silhouette in ``2 .. --K-max``, the encoder's features;
* ``K=3 features=auto``: the fixed K, feature blocks weighted per task;
* ``auto`` (``K="auto", features="auto"``): both chosen per task.

Each book is fitted and scored by :func:`~torchrl_extoken.tokens.nmi_against_modes` (NMI
against the experts' modes, which the fitting never reads). The targets, checked from the
numbers: ``auto`` at least ``K=3``'s mean NMI on every suite of ``SUITES``, and at least
0.6 on the held-out task.

Writes ``--out/auto_tokens.json`` (per-task NMI, K and chosen features of every method)
and ``--out/auto_tokens.md``, each atomically (temporary file, then ``os.replace``).

Usage::

    python benchmarks/auto_tokens.py                        # 30 demos per task, ~6 min on one core
    python benchmarks/auto_tokens.py --suites held_out --demos-per-task 12
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.envs.suite.suites import HELD_OUT_SUITES, SUITES
from torchrl_extoken.recipes import command_line, source_fingerprint, versions, write_results
from torchrl_extoken.tokens import AUTO, StatePathEncoder, nmi_against_modes

#: method name -> fit_tokens keyword arguments (K_max is added for K="auto")
METHODS = {
    "K=3": {"K": 3},
    "K=auto": {"K": AUTO},
    "K=3 features=auto": {"K": 3, "features": AUTO},
    "auto": {"K": AUTO, "features": AUTO},
}
HELD_OUT_TARGET = 0.6


def _chosen_features(book, task: int) -> str:
    sel = (book.selection or {}).get("tasks", {}).get(str(task), {})
    return (sel.get("features") or {}).get("chosen", "encoder")


def run(args) -> dict:
    """Fits and scores every method on every suite; writes and returns the payload."""
    t0 = time.perf_counter()
    results = {}
    for suite in args.suites:
        ds = generate_demos(suite, args.demos_per_task, seed=args.seed, progress=False)
        methods = {m: {**kw, "K_max": args.K_max} if kw["K"] == AUTO else dict(kw)
                   for m, kw in METHODS.items()}

        def log(method, r, suite=suite):
            book = r["book"]
            print(f"{suite:9s} {method:18s} NMI {r['nmi']:.3f}  "
                  f"K {[book.num_tokens(t) for t in book.tasks]}  {r['seconds']:.1f}s", flush=True)

        scored = nmi_against_modes(ds, methods, seed=args.seed, on_fit=log)
        results[suite] = {
            method: {
                "nmi": r["nmi"],
                "purity": r["purity"],
                "seconds": round(r["seconds"], 2),
                "per_task": {
                    str(task): {"task": v["task"], "nmi": v["nmi"], "k": v["k"],
                                "features": _chosen_features(r["book"], task)}
                    for task, v in r["report"]["per_task"].items()
                },
                "selection": r["book"].selection,
            }
            for method, r in scored.items()
        }
    targets = {
        suite: {"auto": results[suite]["auto"]["nmi"], "K=3": results[suite]["K=3"]["nmi"],
                "met": results[suite]["auto"]["nmi"] >= results[suite]["K=3"]["nmi"] - 1e-9}
        for suite in results if suite in SUITES
    }
    for suite in results:
        if suite in HELD_OUT_SUITES:
            targets[suite] = {"auto": results[suite]["auto"]["nmi"], "target": HELD_OUT_TARGET,
                              "met": results[suite]["auto"]["nmi"] >= HELD_OUT_TARGET}
    payload = {
        "benchmark": "auto_tokens",
        "command": command_line(),
        "config": {k: v for k, v in vars(args).items() if k != "out"},
        "methods": {m: {k: v for k, v in kw.items()} for m, kw in METHODS.items()},
        "encoder": StatePathEncoder().config,
        "targets": targets,
        "seconds": round(time.perf_counter() - t0, 1),
        "versions": versions(),
        "source_sha1": source_fingerprint(),
        "results": results,
    }
    write_results(args.out, "auto_tokens", payload, table=format_table(payload))
    return payload


def format_table(payload: dict) -> str:
    """Markdown: NMI per suite and method, auto's K and features per task, the targets."""
    c = payload["config"]
    res = payload["results"]
    methods = list(METHODS)
    lines = [
        f"NMI of per-task tokens against the experts' modes (StatePathEncoder, task frame, "
        f"arc length); {c['demos_per_task']} demos per task, seed {c['seed']}, K_max "
        f"{c['K_max']}. Every task has 3 true modes, so `K=3` is the oracle K. The fitting "
        "never reads the modes.",
        "",
        "| suite | tasks | " + " | ".join(methods) + " | auto K (tasks with K=2..K_max) |",
        "|---|---|" + "---|" * len(methods) + "---|",
    ]
    for suite, by in res.items():
        ks = [v["k"] for v in by["auto"]["per_task"].values()]
        hist = np.bincount(ks, minlength=c["K_max"] + 1)[2:].tolist()
        lines.append(f"| {suite} | {len(ks)} | "
                     + " | ".join(f"{by[m]['nmi']:.3f}" for m in methods) + f" | {hist} |")
    four = [s for s in res if s in SUITES]
    if four:
        lines.append("| **mean of " + ", ".join(four) + "** | | "
                     + " | ".join(f"**{np.mean([res[s][m]['nmi'] for s in four]):.3f}**"
                                  for m in methods) + " | |")
    lines += ["", "Targets (from the numbers above):", ""]
    for suite, t in payload["targets"].items():
        if "K=3" in t:
            lines.append(f"- {suite}: auto {t['auto']:.3f} vs K=3 {t['K=3']:.3f}: "
                         f"{'met' if t['met'] else 'NOT met'}")
        else:
            lines.append(f"- {suite} (held out): auto {t['auto']:.3f} vs target "
                         f"{t['target']}: {'met' if t['met'] else 'NOT met'}")
    lines += ["", "Per task, `auto`: K, chosen features (blocks/weighting), NMI; and K=3's NMI.",
              "", "| suite | task | auto K | auto features | auto NMI | K=3 NMI |",
              "|---|---|---|---|---|---|"]
    for suite, by in res.items():
        for task, v in by["auto"]["per_task"].items():
            lines.append(f"| {suite} | {v['task']} | {v['k']} | {v['features']} | {v['nmi']:.3f} | "
                         f"{by['K=3']['per_task'][task]['nmi']:.3f} |")
    seconds = {m: round(sum(res[s][m]["seconds"] for s in res), 1) for m in methods}
    lines += [
        "",
        "Fit time summed over suites (s): " + ", ".join(f"{m} {v}" for m, v in seconds.items()) + ".",
        "",
        f"Command: `{payload['command']}`; source SHA-1 {payload['source_sha1']}; wall time "
        f"{payload['seconds']} s.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    choices = list(SUITES) + list(HELD_OUT_SUITES)
    p.add_argument("--suites", nargs="+", default=choices, choices=choices)
    p.add_argument("--demos-per-task", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--K-max", type=int, default=6, dest="K_max")
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    payload = run(args)
    print(format_table(payload))


if __name__ == "__main__":
    main()
