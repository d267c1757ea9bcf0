"""Speed invariance of the trajectory encoder: NMI of the tokens, time vs arc-length resampling.

For every suite, demos are generated (``--demos-per-task`` per task, one dataset per
seed); tokens are fitted per task with :class:`~torchrl_extoken.tokens.StatePathEncoder`
(task frame) resampled in *time* and along the end-effector path's *arc length*, for
each ``K``, and scored with :func:`~torchrl_extoken.tokens.nmi_against_modes` (NMI, purity)
against the experts' true modes. The seed drives the demos (mode draws, expert noise)
and K-means.

Two conditions:

* ``demos``: the expert demos as recorded (the experts drive every route at the same
  controller speeds, so speed barely varies);
* ``warped``: the same demos, each re-timed by a random monotone time warp (speed
  changing by a factor in ``[1/warp, warp]``, piecewise constant over
  ``--warp-block`` steps, seeded), the situation of policy rollouts that run the same
  route slower or hesitantly. Routes and modes are unchanged, so a speed-invariant
  encoder should keep its NMI.

The default encoder is chosen by the mean NMI on the ``demos`` condition over suites,
seeds and ``K`` (ties keep ``"time"``, the existing default).

Writes ``--out/encoder_nmi.json`` (every report) and ``--out/encoder_nmi.md``.

Usage::

    python benchmarks/encoder_nmi.py                     # all suites, 3 seeds, ~8 min on 2 cores
    python benchmarks/encoder_nmi.py --suites spatial --seeds 0 --demos-per-task 12
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.envs.suite.suites import SUITES
from torchrl_extoken.recipes import command_line, source_fingerprint, versions, write_results
from torchrl_extoken.tokens import RESAMPLINGS, StatePathEncoder, nmi_against_modes
from torchrl_extoken.tokens.paths import resample_at

KS = (6, 3)
CONDITIONS = ("demos", "warped")


def time_warp(td: TensorDict, warp: float, block: int, seed: int) -> TensorDict:
    """The demos re-timed by random monotone time warps (same routes, other speeds).

    New step ``u`` of demo ``i`` shows the recorded state at fractional step ``pos(u)``,
    where ``pos`` advances by a rate drawn log-uniformly in ``[1/warp, warp]``, constant
    over blocks of ``block`` new steps, until it reaches the demo's last step.

    Args:
        td: demo TensorDict (docs/CONTRACTS.md), batch ``[D]``.
        warp: largest speed factor (``>= 1``).
        block: new steps per constant-speed block.
        seed: seeds the rates.

    Returns:
        a TensorDict with the entries the encoder and the scoring read (``task_id``,
        ``mode``, ``success``, ``length``, ``frame_origin``, ``frame_yaw`` and ``steps``
        with ``ee_pos``, ``gripper``, ``object_pos``, ``mask``).
    """
    gen = np.random.default_rng(seed)
    length = td["length"].long()
    n, t = td["steps"].batch_size
    t_new = int(np.ceil(t * warp)) + block
    n_blocks = -(-t_new // block)
    rates = np.exp(gen.uniform(-np.log(warp), np.log(warp), (n, n_blocks))).repeat(block, 1)
    pos = np.concatenate([np.zeros((n, 1)), np.cumsum(rates[:, : t_new - 1], 1)], 1)
    pos = torch.as_tensor(np.minimum(pos, length.numpy()[:, None]), dtype=torch.float64)
    # the new last step: the first one at which the demo's last recorded step is reached
    new_len = (pos < length[:, None]).sum(1)
    steps = td["steps"]
    out = {k: resample_at(steps[k], pos).float() for k in ("ee_pos", "gripper", "object_pos")}
    out["mask"] = torch.arange(t_new)[None] <= new_len[:, None]
    return TensorDict(
        {**{k: td[k] for k in ("task_id", "mode", "success", "frame_origin", "frame_yaw")},
         "length": new_len, "steps": TensorDict(out, batch_size=[n, t_new])},
        batch_size=[n],
    )


def run(args) -> dict:
    """Runs the grid; returns the JSON payload (also written to ``--out``)."""
    out = Path(args.out)
    results: dict = {}
    jobs = len(args.suites) * len(args.seeds) * (1 + len(CONDITIONS) * len(RESAMPLINGS) * len(args.ks))
    bar = tqdm(total=jobs, desc="encoder NMI", unit="job")
    t0 = time.perf_counter()
    for suite in args.suites:
        for seed in args.seeds:
            bar.set_postfix_str(f"demos {suite} seed={seed}")
            ds = generate_demos(suite, args.demos_per_task, seed=seed, progress=False)
            data = {"demos": ds.td.to_tensordict() if hasattr(ds.td, "to_tensordict") else ds.td,
                    "warped": time_warp(ds.td, args.warp, args.warp_block, seed)}
            bar.update()
            methods = {(how, k): {"encoder": StatePathEncoder(resample=how), "K": k}
                       for how in RESAMPLINGS for k in args.ks}
            for cond, td in data.items():
                bar.set_postfix_str(f"{suite} {cond} seed={seed}")
                scored = nmi_against_modes(td, methods, seed=seed, modes=td["mode"],
                                           on_fit=lambda name, result: bar.update())
                for (how, k), result in scored.items():
                    cell = (results.setdefault(suite, {}).setdefault(cond, {})
                            .setdefault(how, {}).setdefault(f"K={k}", {"per_seed": {}}))
                    cell["per_seed"][str(seed)] = result["report"]
    bar.close()
    for by_cond in results.values():
        for by_how in by_cond.values():
            for by_k in by_how.values():
                for cell in by_k.values():
                    nmi = [r["mean"]["nmi"] for r in cell["per_seed"].values()]
                    cell["nmi_mean"], cell["nmi_std"] = float(np.mean(nmi)), float(np.std(nmi))
                    cell["purity_mean"] = float(np.mean(
                        [r["mean"]["purity"] for r in cell["per_seed"].values()]))
                    cell["nmi_per_seed"] = nmi
    overall = {cond: {how: float(np.mean([results[s][cond][how][f"K={k}"]["nmi_mean"]
                                          for s in results for k in args.ks]))
                      for how in RESAMPLINGS} for cond in CONDITIONS}
    by_demos = overall["demos"]
    # a strict improvement is needed to move the default off "time"
    chosen = "arc_length" if by_demos["arc_length"] > by_demos["time"] + 1e-3 else "time"
    payload = {
        "benchmark": "encoder_nmi",
        "command": command_line(),
        "config": {k: v for k, v in vars(args).items() if k != "out"},
        "encoder": {how: StatePathEncoder(resample=how).config for how in RESAMPLINGS},
        "overall_nmi": overall,
        "chosen_default": chosen,
        "choice_rule": "higher mean NMI on the recorded demos over suites, seeds and K; "
                       "ties (within 1e-3) keep 'time'",
        "seconds": round(time.perf_counter() - t0, 1),
        "versions": versions(),
        "source_sha1": source_fingerprint(),
        "results": results,
    }
    write_results(out, "encoder_nmi", payload, table=format_table(payload))
    return payload


def format_table(payload: dict) -> str:
    """Markdown: per suite, condition and K, NMI mean +- std over seeds for both resamplings."""
    c = payload["config"]
    ks = [f"K={k}" for k in c["ks"]]
    cols = [(cond, how, k) for cond in CONDITIONS for k in ks for how in RESAMPLINGS]
    head = " | ".join(f"{cond} {k} {how}" for cond, how, k in cols)
    lines = [
        f"NMI of per-task K-means tokens against the experts' modes: StatePathEncoder (task "
        f"frame), resampled in time vs along the end-effector arc length; "
        f"{c['demos_per_task']} demos per task, seeds {c['seeds']}; mean +- std over seeds "
        f"of the per-task average. `warped`: the same demos re-timed by random time warps "
        f"(speed factor in [1/{c['warp']}, {c['warp']}], blocks of {c['warp_block']} steps).",
        "",
        f"| suite | {head} |",
        "|---|" + "---|" * len(cols),
    ]
    for suite, by_cond in payload["results"].items():
        vals = " | ".join(f"{by_cond[cond][how][k]['nmi_mean']:.3f} +- "
                          f"{by_cond[cond][how][k]['nmi_std']:.3f}" for cond, how, k in cols)
        lines.append(f"| {suite} | {vals} |")
    res = payload["results"]
    means = " | ".join(f"**{np.mean([res[s][cond][how][k]['nmi_mean'] for s in res]):.3f}**"
                       for cond, how, k in cols)
    lines.append(f"| **mean** | {means} |")
    o = payload["overall_nmi"]
    lines += [
        "",
        "Mean NMI over suites, seeds and K: " + "; ".join(
            f"{cond}: time {o[cond]['time']:.3f}, arc length {o[cond]['arc_length']:.3f}"
            for cond in CONDITIONS) + ".",
        f"Chosen default: `resample={payload['chosen_default']!r}` ({payload['choice_rule']}).",
        "",
        f"Command: `{payload['command']}`; source SHA-1 {payload['source_sha1']}; wall time "
        f"{payload['seconds']} s.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    p.add_argument("--demos-per-task", type=int, default=50)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--K", nargs="+", type=int, default=list(KS), dest="ks")
    p.add_argument("--warp", type=float, default=2.0, help="largest speed factor of the warp")
    p.add_argument("--warp-block", type=int, default=25, help="steps per constant-speed block")
    p.add_argument("--out", default="results/encoder_nmi")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    payload = run(args)
    print(format_table(payload))


if __name__ == "__main__":
    main()
