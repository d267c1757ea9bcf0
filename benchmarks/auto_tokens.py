"""Tokens that fit a task on their own: ``K="auto", features="auto"`` against a fixed K=3.

Two parts, each fitted with the default :class:`~torchrl_extoken.tokens.StatePathEncoder`
and scored by :func:`~torchrl_extoken.tokens.nmi_against_modes` (NMI against the true
modes, which the fitting never reads), three ways:

* ``K=3``: the fixed K, the encoder's own features (every task here has 3 true modes, so
  this is the oracle K);
* ``auto``: ``K="auto", features="auto"`` (the rule of :mod:`torchrl_extoken.tokens.auto`);
* ``auto, no splits``: the same without the split steps (``split_se=math.inf``): the
  parsimonious ``k`` alone, the rule before the split steps.

**Our suites** (the four of ``SUITES`` and ``held_out``), ``--demos-per-task`` demos per
task from ``generate_demos``. The target: ``auto`` within 0.02 of ``K=3``'s mean NMI on
every suite of ``SUITES``.

**A task that is not ours** (``--held-out``): Meta-World's ``push-v3`` through the
project's adapter (:func:`~torchrl_extoken.envs.adapters.metaworld.metaworld_env_spec`,
``collect_demos``), with three scripted modes of this file's own
(:class:`ViaPointPush`): the hand first flies to a via point beside the puck (left,
right) or high above it, then Meta-World's own push policy takes over. The labels are
the modes. This task was kept out of the tuning of the rule: its number is a
measurement, reported once, with no target.

Writes ``--out/auto_tokens.json`` and ``--out/auto_tokens.md`` atomically, and prints
a progress line per suite and method.

Usage::

    python benchmarks/auto_tokens.py                     # 30 demos per task and per mode, ~3 min on one core
    python benchmarks/auto_tokens.py --suites spatial --demos-per-task 12 --held-out-demos 12
"""

from __future__ import annotations

import argparse
import math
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
    "auto": {"K": AUTO, "features": AUTO},
    "auto, no splits": {"K": AUTO, "features": AUTO, "split_se": math.inf},
}
#: how far below K=3's mean NMI ``auto`` may be on a suite of SUITES
TOLERANCE = 0.02
#: the held-out task's name in the results
HELD_OUT_TASK = "metaworld push-v3, 3 approaches"
#: via point of each scripted mode, relative to the puck's start (metres)
VIA_POINTS = {"left": (-0.12, -0.04, 0.12), "right": (0.12, -0.04, 0.12), "high": (0.0, -0.06, 0.30)}


class ViaPointPush:
    """Meta-World ``push-v3``'s scripted policy, reached through a via point of one mode.

    At an episode's first step (Meta-World's observation then repeats its current frame
    as the previous one) the via point is fixed at the puck's start plus the mode's
    offset; the hand flies there (proportional control, gain 10, gripper open) until
    within 2 cm, then Meta-World's own push policy runs. One sub-env at a time: the
    policy keeps the episode's phase.

    Args:
        mode (str): a key of :data:`VIA_POINTS`.

    Example:
        >>> policy = ViaPointPush("left")  # doctest: +SKIP
    """

    def __init__(self, mode: str):
        from torchrl_extoken.envs.adapters.metaworld import MetaWorldExperts

        if mode not in VIA_POINTS:
            raise ValueError(f"mode must be one of {sorted(VIA_POINTS)}, got {mode!r}.")
        self.offset = np.asarray(VIA_POINTS[mode], np.float64)
        self.expert = MetaWorldExperts(["push-v3"])
        self.via = None

    def __call__(self, observation: np.ndarray, task_id: int) -> np.ndarray:
        hand = observation[0:3].astype(np.float64)
        if np.array_equal(observation[18:36], observation[0:18]):
            self.via = observation[4:7].astype(np.float64) + self.offset
        if self.via is not None:
            if np.linalg.norm(hand - self.via) < 0.02:
                self.via = None
            else:
                return np.concatenate([np.clip(10.0 * (self.via - hand), -1.0, 1.0), [0.0]])
        return self.expert(observation, 0)


def via_point_push_demos(demos_per_mode: int, *, seed: int, max_steps: int = 200,
                         action_noise: float = 0.1):
    """Demos of the three :class:`ViaPointPush` modes, one TensorDict with ``"mode"`` set.

    Mode ``m`` is collected through ``collect_demos`` with noise seed ``seed + m``; every
    mode starts from the same init states ``0 .. demos_per_mode - 1``.
    """
    from torchrl_extoken.envs.adapters.metaworld import METAWORLD_LAYOUT, metaworld_env_spec
    from torchrl_extoken.envs.user_demos import collect_demos

    spec = metaworld_env_spec(["push-v3"], max_steps=max_steps)
    parts = []
    for m, mode in enumerate(VIA_POINTS):
        t0 = time.perf_counter()
        ds = collect_demos(spec, ViaPointPush(mode), METAWORLD_LAYOUT,
                           demos_per_task=demos_per_mode, action_noise=action_noise,
                           seed=seed + m, n_init_states=max(demos_per_mode, 1), num_envs=1)
        td = ds.td.clone()
        td["mode"] = torch.full((len(ds),), m, dtype=torch.int64)
        parts.append(td)
        print(f"held-out  demos {mode:5s} {len(ds)} (success {float(td['success'].float().mean()):.2f}) "
              f"{time.perf_counter() - t0:.1f}s", flush=True)
    return torch.cat(parts)


def _per_task(book, report) -> dict:
    tasks = (book.selection or {}).get("tasks", {})
    out = {}
    for task, v in report["per_task"].items():
        rec = tasks.get(str(task), {})
        out[str(task)] = {"task": v["task"], "nmi": v["nmi"], "k": v["k"],
                          "parsimonious_k": rec.get("parsimonious_k"),
                          "features": (rec.get("features") or {}).get("chosen", "encoder")}
    return out


def _score(name: str, demos, args) -> dict:
    methods = {m: {**kw, "K_max": args.K_max} if kw["K"] == AUTO else dict(kw)
               for m, kw in METHODS.items()}

    def log(method, r):
        book = r["book"]
        print(f"{name:9s} {method:16s} NMI {r['nmi']:.3f}  K {[book.num_tokens(t) for t in book.tasks]}"
              f"  {r['seconds']:.1f}s", flush=True)

    scored = nmi_against_modes(demos, methods, seed=args.seed, on_fit=log)
    return {method: {"nmi": r["nmi"], "purity": r["purity"], "seconds": round(r["seconds"], 2),
                     "per_task": _per_task(r["book"], r["report"]),
                     "selection": _json_safe(r["book"].selection)}
            for method, r in scored.items()}


def _json_safe(selection):
    # split_se=inf (no split steps) has no JSON number
    if selection is None or math.isfinite(selection.get("split_se", 0.0)):
        return selection
    return {**selection, "split_se": "inf"}


def run(args) -> dict:
    """Fits and scores every method on every suite and the held-out task; writes the payload."""
    t0 = time.perf_counter()
    results = {}
    for suite in args.suites:
        results[suite] = _score(suite, generate_demos(suite, args.demos_per_task, seed=args.seed,
                                                      progress=False), args)
    held_out = None
    if args.held_out_demos > 0:
        try:
            demos = via_point_push_demos(args.held_out_demos, seed=args.seed)
        except ImportError as e:
            held_out = {"skipped": str(e)}
            print(f"held-out  skipped: {e}", flush=True)
        else:
            held_out = _score("held-out", demos, args)
    targets = {suite: {"auto": results[suite]["auto"]["nmi"], "K=3": results[suite]["K=3"]["nmi"],
                       "met": results[suite]["auto"]["nmi"] >= results[suite]["K=3"]["nmi"] - TOLERANCE}
               for suite in results if suite in SUITES}
    payload = {
        "benchmark": "auto_tokens",
        "command": command_line(),
        "config": {k: v for k, v in vars(args).items() if k != "out"},
        "methods": {m: {k: (str(v) if isinstance(v, float) else v) for k, v in kw.items()}
                    for m, kw in METHODS.items()},
        "encoder": StatePathEncoder().config,
        "tolerance": TOLERANCE,
        "targets": targets,
        "held_out_task": {"name": HELD_OUT_TASK, "via_points": VIA_POINTS, "results": held_out},
        "seconds": round(time.perf_counter() - t0, 1),
        "versions": versions(),
        "source_sha1": source_fingerprint(),
        "results": results,
    }
    write_results(args.out, "auto_tokens", payload, table=format_table(payload))
    return payload


def format_table(payload: dict) -> str:
    """Markdown: NMI per suite and method, the held-out task, the targets, auto per task."""
    c = payload["config"]
    res = dict(payload["results"])
    held = payload["held_out_task"]["results"]
    methods = list(METHODS)
    lines = [
        f"NMI of per-task tokens against the true modes (StatePathEncoder); {c['demos_per_task']} "
        f"demos per task, seed {c['seed']}, K_max {c['K_max']}. Every task has 3 true modes, "
        "so `K=3` is the oracle K. The fitting never reads the modes.",
        "",
        "| suite | tasks | " + " | ".join(methods) + " | auto K (tasks with K=2..K_max) |",
        "|---|---|" + "---|" * len(methods) + "---|",
    ]
    rows = list(res.items())
    if held and "skipped" not in held:
        rows.append((f"{HELD_OUT_TASK} (not ours, not tuned on)", held))
    for suite, by in rows:
        ks = [v["k"] for v in by["auto"]["per_task"].values()]
        hist = np.bincount(ks, minlength=c["K_max"] + 1)[2:].tolist()
        lines.append(f"| {suite} | {len(ks)} | " + " | ".join(f"{by[m]['nmi']:.3f}" for m in methods)
                     + f" | {hist} |")
    if held and "skipped" in held:
        lines += ["", f"Held-out task skipped: {held['skipped']}"]
    lines += ["", f"Targets: auto within {payload['tolerance']} of K=3 on every suite of SUITES.", ""]
    for suite, t in payload["targets"].items():
        lines.append(f"- {suite}: auto {t['auto']:.3f} vs K=3 {t['K=3']:.3f}: "
                     f"{'met' if t['met'] else 'NOT met'}")
    lines += ["", "Per task, `auto`: parsimonious k, final K (after split steps), features, NMI; "
              "K=3's NMI.", "", "| suite | task | k0 | auto K | auto features | auto NMI | K=3 NMI |",
              "|---|---|---|---|---|---|---|"]
    for suite, by in rows:
        for task, v in by["auto"]["per_task"].items():
            lines.append(f"| {suite} | {v['task']} | {v['parsimonious_k']} | {v['k']} | {v['features']} "
                         f"| {v['nmi']:.3f} | {by['K=3']['per_task'][task]['nmi']:.3f} |")
    lines += ["", f"Command: `{payload['command']}`; source SHA-1 {payload['source_sha1']}; wall time "
              f"{payload['seconds']} s.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    choices = list(SUITES) + list(HELD_OUT_SUITES)
    p.add_argument("--suites", nargs="*", default=choices, choices=choices)
    p.add_argument("--demos-per-task", type=int, default=30)
    p.add_argument("--held-out-demos", type=int, default=30,
                   help="demos per mode of the Meta-World task (0: skip it)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--K-max", type=int, default=6, dest="K_max")
    p.add_argument("--out", default="results/auto_tokens")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    payload = run(args)
    print(format_table(payload))


if __name__ == "__main__":
    main()
