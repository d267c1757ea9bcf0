"""Token quality on the embedded suite: NMI / purity of the tokens against the experts' modes.

For every suite, demos are generated (50 per task by default, one dataset per seed),
tokens are fitted with the default encoder (:class:`StatePathEncoder`) in both frames,
task and world, for K=6 and K=3, and each clustering is scored per task against the
ground-truth modes. The seed drives both the demo generation (mode draws, expert
noise) and K-means, so the spread over seeds covers both.

Writes, under ``--out`` (default ``results/tokens``):

* ``quality.json``: every report (per suite, frame, K, seed and task), plus means;
* ``quality.md``: the tables;
* ``{suite}_{frame}_k{K}.png``: 2D PCA of the embeddings (first seed), by token and
  by true mode.

Usage::

    python benchmarks/token_quality.py                      # all suites, ~2-3 min on 2 cores
    python benchmarks/token_quality.py --suites spatial --seeds 0 --demos-per-task 12
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.envs.suite.suites import SUITES
from torchrl_extoken.recipes import source_fingerprint, versions, write_results
from torchrl_extoken.tokens import StatePathEncoder, cluster_quality, fit_tokens, plot_embeddings

FRAMES = ("task", "world")
KS = (6, 3)


def run(suites, demos_per_task, seeds, ks, frames, out: Path) -> dict:
    """Runs the grid; returns the JSON payload (also written to ``out/quality.json``)."""
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    n_fits = len(suites) * len(seeds) * len(frames) * len(ks)
    bar = tqdm(total=len(suites) * len(seeds) + n_fits, desc="token quality", unit="job")
    deterministic = True
    t0 = time.perf_counter()
    for suite in suites:
        for seed in seeds:
            bar.set_postfix_str(f"demos {suite} seed={seed}")
            ds = generate_demos(suite, demos_per_task, seed=seed, progress=False)
            bar.update()
            for frame in frames:
                for k in ks:
                    bar.set_postfix_str(f"{suite} {frame} K={k} seed={seed}")
                    book = fit_tokens(ds, StatePathEncoder(frame=frame), K=k, seed=seed)
                    report = cluster_quality(book, ds)
                    cell = results.setdefault(suite, {}).setdefault(frame, {}).setdefault(
                        f"K={k}", {"per_seed": {}})
                    cell["per_seed"][str(seed)] = report
                    if seed == seeds[0]:
                        again = fit_tokens(ds, StatePathEncoder(frame=frame), K=k, seed=seed)
                        deterministic &= again == book
                        plot_embeddings(book, ds, out / f"{suite}_{frame}_k{k}.png",
                                        title=f"{suite}: frame={frame}, K={k}, seed={seed}")
                    bar.update()
    bar.close()
    for by_frame in results.values():
        for by_k in by_frame.values():
            for cell in by_k.values():
                runs = list(cell["per_seed"].values())
                means = [r["mean"]["nmi"] for r in runs]
                cell["nmi_mean"] = float(np.mean(means))
                cell["nmi_std"] = float(np.std(means))
                cell["purity_mean"] = float(np.mean([r["mean"]["purity"] for r in runs]))
                cell["per_task_nmi_mean"] = {
                    r0["task"]: float(np.mean([r["per_task"][t]["nmi"] for r in runs]))
                    for t, r0 in runs[0]["per_task"].items()
                }
    payload = {
        "benchmark": "token_quality",
        "encoder": StatePathEncoder().config,
        "demos_per_task": demos_per_task,
        "seeds": list(seeds),
        "frames": list(frames),
        "ks": list(ks),
        "same_seed_identical_book": bool(deterministic),
        "seconds": round(time.perf_counter() - t0, 1),
        "versions": versions(),
        "suite_source_sha1": source_fingerprint("envs"),
        "results": results,
    }
    write_results(out, "quality", payload, table=format_tables(payload))
    return payload


def format_tables(payload: dict) -> str:
    """Markdown: per-task NMI (mean over seeds) and per-suite mean +- std over seeds."""
    res = payload["results"]
    cols = [(f, f"K={k}") for f in payload["frames"] for k in payload["ks"]]
    head = " | ".join(f"{f} {k}" for f, k in cols)
    lines = [
        f"NMI of the tokens against the experts' modes: StatePathEncoder, "
        f"{payload['demos_per_task']} demos per task, seeds {payload['seeds']} "
        f"(mean over seeds; suite rows: mean +- std of the per-task average).",
        "",
        f"| suite | task | {head} |",
        "|---|---|" + "---|" * len(cols),
    ]
    for suite, by_frame in res.items():
        first = by_frame[cols[0][0]][cols[0][1]]
        for task in first["per_task_nmi_mean"]:
            vals = " | ".join(f"{by_frame[f][k]['per_task_nmi_mean'][task]:.3f}" for f, k in cols)
            lines.append(f"| {suite} | {task} | {vals} |")
        vals = " | ".join(
            f"**{by_frame[f][k]['nmi_mean']:.3f} +- {by_frame[f][k]['nmi_std']:.3f}**" for f, k in cols
        )
        lines.append(f"| **{suite}** | **average** | {vals} |")
    overall = " | ".join(
        f"**{np.mean([res[s][f][k]['nmi_mean'] for s in res]):.3f}**" for f, k in cols
    )
    lines.append(f"| **all** | **average over suites** | {overall} |")
    lines += ["", f"Same seed gives an identical TokenBook: {payload['same_seed_identical_book']}.",
              f"Suite source SHA-1: {payload['suite_source_sha1']}; wall time: {payload['seconds']} s.",
              ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    p.add_argument("--demos-per-task", type=int, default=50)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--K", nargs="+", type=int, default=list(KS), dest="ks")
    p.add_argument("--frames", nargs="+", default=list(FRAMES), choices=FRAMES)
    p.add_argument("--out", default="results/tokens")
    args = p.parse_args(argv)
    payload = run(args.suites, args.demos_per_task, args.seeds, args.ks, args.frames, Path(args.out))
    print(format_tables(payload))


if __name__ == "__main__":
    main()
