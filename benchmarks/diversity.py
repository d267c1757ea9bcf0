"""Diversity: mode collapse under GRPO, "diversity beats quantity", and workspace coverage.

Three questions, one warm-up (demos, token book, both SFT policies and the token
selector, cached in ``<out>/shared/`` and shared by every cell):

**(a) Mode collapse** (benchmark ``diversity``, methods ``grpo``, ``uniform``,
``extoken``, and ``grpo_bins``: GRPO that samples the action bins at T = 1, the
distribution under which sampling can switch modes). Each method trains in chunks of ``measure_every`` RL steps
(``train_grpo`` resumes from its checkpoint when called again with more ``steps``). At
step 0 and after every chunk the *current* policy is rolled out sampled (the RL
rollout distribution; ``uniform``: a uniform token per episode; ``extoken``: the
selector's draw at its RL temperature) ``measure_seeds`` times on the first
``measure_init_states`` train init states of each task, with recorded paths. Per init
state, two numbers, averaged over init states:

* ``similarity``: :func:`~torchrl_extoken.analysis.mean_pairwise_similarity` of the
  rollouts' embeddings in the token book's space (lower: more diverse);
* ``mode_entropy``: :func:`~torchrl_extoken.analysis.mode_entropy` (nats) of the
  executed expert modes, each rollout's mode being the majority expert mode of the demos
  in its nearest token cluster.

**(b) Diversity beats quantity** (same benchmark, methods ``2B``, ``diverse_B``,
``random_B``; ``grpo`` is the ``B`` arm). The same groups per step (the env draws a
group's init state from the step seed and the group index only, so every arm sees the
same init states): ``B`` collects ``G = 8`` per init state; ``2B`` collects and trains on
16; ``diverse_B`` collects 16 and keeps the 8 most mutually distant
(:class:`~torchrl_extoken.training.rollout_filter.DiverseRolloutFilter`); ``random_B``
collects 16 and keeps 8 at random (the control). Interactions count every collected
rollout. Final greedy eval success and the success and diversity curves.

**(c) Coverage** (benchmark ``coverage``, methods ``uniform``, ``baseline``): the
warm-up policy with a uniform token per episode and the no-token warm-up baseline,
sampled ``coverage_seeds`` times on the same train init states; the convex-hull volume
(:func:`~torchrl_extoken.analysis.convex_hull_volume`, m^3) of all visited end-effector
positions, per token, and the mean over init states of each init state's own hull; a
per-token 3-D scatter (``<out>/plots/coverage_<method>__seed=<s>.png``).

Cells (``recipes.cells``) write ``<out>/cells/*.json`` (diversity) and
``<out>/coverage/cells/*.json`` as each finishes; a rerun skips finished cells and a cut
cell resumes from its GRPO checkpoint and the measurements it already saved
(``<out>/scratch/<cell>/``).

Scales::

    small   spatial, tasks 0 and 5, B = 64 (8 init states x 8), 10 steps, 3 seeds (~40 min, 1 core)
    medium  spatial, 4 tasks, B = 128, 40 steps, 3 seeds
    paper   spatial, all tasks, B = 256, 100 steps, 3 seeds

Usage::

    python benchmarks/diversity.py --scale small
    python benchmarks/make_results.py
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_extoken.analysis import (
    convex_hull_volume,
    plot_token_scatter,
    rollout_diversity,
)
from torchrl_extoken.envs import load_demos
from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.recipes import (
    MODES,
    RECIPE_K,
    RECIPE_WARMUP_STEPS,
    Grid,
    add_cell_arguments,
    default_out,
    make_book,
    make_demos,
    make_selector,
    make_warmup,
    mode_policy,
    run_cells,
)
from torchrl_extoken.tokens import TokenBook, cluster_modes
from torchrl_extoken.training import GRPOConfig, train_grpo
from torchrl_extoken.training.rollout_filter import DiverseRolloutFilter, book_encoder
from torchrl_extoken.utils import atomic_write_json

BENCHMARK = "diversity"
COVERAGE = "coverage"

#: per method: the trainer mode and how a step's rollouts are collected and kept, in
#: units of the scale's B and G (``candidates``: C = that many times G per init state)
METHODS = {
    "grpo": dict(mode="grpo", rollouts=1, group=1, candidates=None),   # the B arm
    "uniform": dict(mode="uniform", rollouts=1, group=1, candidates=None),
    "extoken": dict(mode="extoken", rollouts=1, group=1, candidates=None),
    "2B": dict(mode="grpo", rollouts=2, group=2, candidates=None),
    "diverse_B": dict(mode="grpo", rollouts=1, group=1, candidates=2, filter="diverse"),
    "random_B": dict(mode="grpo", rollouts=1, group=1, candidates=2, filter="random"),
    # GRPO sampling the 256-bin categoricals at T = 1 (#9's first distribution, at its
    # learning rate): per-element draws can switch modes, so it has modes to collapse,
    # whereas Gaussian noise of std 0.1 around the expected bin value rarely leaves the
    # mode the mean takes (the grpo arm starts at a mode entropy near 0)
    "grpo_bins": dict(mode="grpo", rollouts=1, group=1, candidates=None,
                      overrides={"sampling": "bins", "lr": 1e-4}),
}
COVERAGE_METHODS = ["uniform", "baseline"]

#: what every cell of a scale shares (recorded in each cell)
SCALES = {
    "small": dict(suite="spatial", tasks=[0, 5], demos_per_task=50, K=6, warmup_steps=3000,
                  selector_warmup_steps=300, budget=64, group_size=8, steps=10,
                  measure_every=5, measure_init_states=4, measure_seeds=4,
                  eval_init_states=10, seeds=[0, 1, 2], coverage_init_states=4,
                  coverage_seeds=4),
    # small: the record of the first, weak setting (K=6, 3,000 SFT steps), kept as run;
    # medium and paper start from the recipe's RL start (K=3, converged warm-up)
    "medium": dict(suite="spatial", tasks=[0, 2, 5, 9], demos_per_task=50, K=RECIPE_K,
                   warmup_steps=RECIPE_WARMUP_STEPS, selector_warmup_steps=300, budget=128, group_size=8,
                   steps=40, measure_every=10, measure_init_states=8, measure_seeds=8,
                   eval_init_states=20, seeds=[0, 1, 2], coverage_init_states=10,
                   coverage_seeds=8),
    "paper": dict(suite="spatial", tasks=None, demos_per_task=50, K=RECIPE_K,
                  warmup_steps=RECIPE_WARMUP_STEPS,
                  selector_warmup_steps=300, budget=256, group_size=8, steps=100,
                  measure_every=10, measure_init_states=10, measure_seeds=8,
                  eval_init_states=50, seeds=[0, 1, 2], coverage_init_states=20,
                  coverage_seeds=8),
}
#: GRPO settings of every arm (the recipe's: Gaussian rollouts around the mean action)
GRPO = dict(sampling="gaussian", noise_std=0.1, lr=3e-5, epochs=4, minibatch_size=256,
            eval_decoding="mean", token_assignment="per_group", selector_every=5)
#: seed offsets of the measurement rollouts: disjoint from the RL seeds' own streams
MEASURE_SEED, COVERAGE_SEED = 1000, 2000


# ---------------------------------------------------------------- the shared start


@dataclasses.dataclass
class Start:
    """What every cell starts from (one per benchmark run, cached on disk)."""

    demos: object
    book: TokenBook
    warmup: object
    selector: object
    # {task: int64 [K]}: the majority expert mode of each token (tokens.cluster_modes); a
    # rollout's executed mode is token_modes[task][book.assign(embedding, task)]
    token_modes: dict


def prepare(settings: dict, shared: Path, progress: bool) -> Start:
    """Demos, book, warm-up and selector, cached under ``shared`` (reused by every cell)."""
    shared.mkdir(parents=True, exist_ok=True)
    s = settings
    demo_path = shared / "demos"
    if (demo_path / "meta.json").exists():
        demos = load_demos(demo_path)
    else:  # written atomically: a folder that exists is complete
        demos = make_demos(s["suite"], s["demos_per_task"], seed=0, tasks=s["tasks"],
                           path=demo_path, progress=progress)
    book_path = shared / f"token_book_K{s['K']}.pt"
    book = (TokenBook.load(book_path) if book_path.exists()
            else make_book(demos, s["K"], seed=0, path=book_path))
    warmup = make_warmup(demos, book, steps=s["warmup_steps"], seed=0, instruction="task_id",
                         demos_used="all", decoding="mean", progress=progress,
                         checkpoint_dir=shared / f"warmup_K{s['K']}")
    selector, _ = make_selector(demos, book, steps=s["selector_warmup_steps"], seed=0)
    return Start(demos, book, warmup, selector, cluster_modes(book, demos))


def _set_rollout_distribution(actor, config: GRPOConfig) -> None:
    # the distribution train_grpo collects with, so step 0 is measured like later steps
    actor.set_distribution(temperature=config.temperature, log_prob_level=config.log_prob_level,
                           sampling=config.sampling, noise_std=config.noise_std)


# ---------------------------------------------------------------- (a), (b): diversity cells


def measure_diversity(actor, tokens, start: Start, settings: dict, encoder) -> dict:
    """Similarity and mode entropy of sampled rollouts, grouped by train init state.

    :func:`~torchrl_extoken.analysis.rollout_diversity` on the first
    ``measure_init_states`` train states per task, ``measure_seeds`` rollouts each.

    Args:
        actor: the policy (its current rollout distribution is used).
        tokens: ``None``, ``"uniform"`` or a token selector (see ``evaluate``).
        start (Start): the demos and the book.
        settings (dict): ``suite``, ``tasks``, ``measure_init_states``, ``measure_seeds``.
        encoder: the book's fitted encoder.

    Returns:
        ``{"similarity", "mode_entropy", "sampled_success", "episodes"}``.
    """
    s = settings
    d = rollout_diversity(actor, s["suite"], start.book, start.demos, tokens=tokens,
                          split="train", n_init_states=s["measure_init_states"],
                          repeats=s["measure_seeds"], tasks=s["tasks"], seed=MEASURE_SEED,
                          encoder=encoder)
    return {k: d[k] for k in ("similarity", "mode_entropy", "sampled_success", "episodes")}


def arm_config(method: str, settings: dict, seed: int, out) -> GRPOConfig:
    """The GRPO config of ``method``'s arm at ``settings``' scale (``steps`` = the full run)."""
    m = METHODS[method]
    s = settings
    G = s["group_size"] * m["group"]
    return GRPOConfig(
        suite=s["suite"], tasks=s["tasks"], steps=s["steps"], group_size=G,
        rollouts_per_step=s["budget"] * m["rollouts"],
        candidates_per_group=None if m["candidates"] is None else s["group_size"] * m["candidates"],
        rollout_filter=m.get("filter"), tokens=MODES[m["mode"]],
        eval_every=s["measure_every"], checkpoint_every=s["measure_every"],
        eval_init_states=s["eval_init_states"], seed=seed, out=str(out), progress=False,
        collector="single",  # the collector the recorded cells ran with
        **{**GRPO, **m.get("overrides", {})})


def make_diversity_fn(start_of, progress: bool):
    """The diversity cell function: one arm trained in chunks, measured after each."""

    def run(cell) -> dict:
        start = start_of(cell.settings)
        s, method = cell.settings, cell.params["method"]
        m = METHODS[method]
        cell.scratch.mkdir(parents=True, exist_ok=True)
        config = arm_config(method, s, cell.seed, cell.scratch / "grpo")
        actor = mode_policy(m["mode"], start.warmup)
        _set_rollout_distribution(actor, config)
        selector = None
        if m["mode"] == "extoken":
            selector = copy.deepcopy(start.selector)
            selector.set_temperature(config.selector.temperature)
        tokens = {"grpo": None, "uniform": "uniform", "extoken": selector}[m["mode"]]
        rollout_filter = (DiverseRolloutFilter(start.book, suite=s["suite"])
                          if m.get("filter") == "diverse" else None)
        encoder = book_encoder(start.book)
        # measurements already taken by a cut run: the checkpoint holds their weights
        saved = cell.scratch / "measurements.json"
        points = json.loads(saved.read_text()) if saved.exists() else []
        targets = list(range(0, s["steps"] + 1, s["measure_every"]))
        if targets[-1] != s["steps"]:
            targets.append(s["steps"])
        result, t_measure = None, 0.0
        for target in targets:
            if target > 0:  # train (or reload the checkpoint) up to this step
                result = train_grpo(dataclasses.replace(config, steps=target), actor,
                                    selector=selector, rollout_filter=rollout_filter)
            if any(p["step"] == target for p in points):
                continue
            t0 = time.perf_counter()
            point = measure_diversity(actor, tokens, start, s, encoder)
            t_measure += time.perf_counter() - t0
            history = [] if result is None else result.history
            point.update(step=target, interactions=history[-1]["charts/interactions"]
                         if history else 0)
            points.append(point)
            atomic_write_json(saved, points)
        evals = {e["step"]: e for e in result.evals}
        points.sort(key=lambda p: p["step"])
        curve = {k: [p[k] for p in points]
                 for k in ("interactions", "step", "similarity", "mode_entropy",
                           "sampled_success")}
        curve["success"] = [evals[p["step"]]["success"] if p["step"] in evals else None
                            for p in points]
        curve["steps"] = curve.pop("step")
        return {
            "curve": curve,
            "mode_entropy_unit": "nats",
            "final_success": result.evals[-1]["success"],
            "initial_success": result.evals[0]["success"],
            "arm": {"mode": m["mode"], "group_size": config.group_size,
                    "rollouts_per_step": config.rollouts_per_step,
                    "candidates_per_group": config.candidates_per_group,
                    "rollout_filter": config.rollout_filter,
                    "collected_per_step": config.groups_per_step
                    * (config.candidates_per_group or config.group_size)},
            "train_success": [h["train/success"] for h in result.history],
            "groups_kept": [h["train/groups_kept"] for h in result.history],
            "wall_time": {**result.wall_time, "measure": round(t_measure, 3)},
        }

    return run


# ---------------------------------------------------------------- (c): coverage cells


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    stride = max(1, -(-len(points) // n))
    return points[::stride]


def make_coverage_fn(start_of, plots: Path, progress: bool):
    """The coverage cell function: sampled warm-up rollouts, end-effector hull volumes."""

    def run(cell) -> dict:
        start = start_of(cell.settings)
        s, method = cell.settings, cell.params["method"]
        actor = mode_policy("uniform" if method == "uniform" else "grpo", start.warmup)
        _set_rollout_distribution(actor, GRPOConfig(**GRPO))
        tokens = "uniform" if method == "uniform" else None
        n = s["coverage_init_states"]
        points, token_of, init_of = [], [], []
        for r in range(s["coverage_seeds"]):
            res = evaluate(actor, s["suite"], tokens=tokens, split="train", n_init_states=n,
                           tasks=s["tasks"], seed=COVERAGE_SEED + 1000 * cell.seed + r,
                           deterministic=False, record_paths=True, progress=False)
            ee, lengths = res.ee_paths, res.lengths
            for row in range(res.n_tasks):
                for i in range(n):
                    p = ee[row, i, : int(lengths[row, i]) + 1].numpy().astype(np.float64)
                    points.append(p)
                    token_of.append(np.full(len(p), int(res.tokens[row, i])))
                    init_of.append(np.full(len(p), row * n + i))
        pts, tok, ini = np.concatenate(points), np.concatenate(token_of), np.concatenate(init_of)
        labels = sorted(set(tok.tolist()))
        by_token = {("none" if k < 0 else str(k)): pts[tok == k] for k in labels}
        per_init = [convex_hull_volume(pts[ini == g]) for g in np.unique(ini)]
        shown = {k: _subsample(v, max(20, 300 // len(by_token))).round(4).tolist()
                 for k, v in by_token.items()}
        plot_token_scatter(shown, plots / f"coverage_{method}__seed={cell.seed}.png",
                           title=f"{method}: end-effector points, {s['suite']} tasks {s['tasks']}")
        return {
            "hull_volume": convex_hull_volume(pts),
            "hull_volume_per_token": {k: convex_hull_volume(v) for k, v in by_token.items()},
            "mean_hull_volume_per_init_state": float(np.mean(per_init)),
            "points_by_token": shown,
            "n_points": int(len(pts)),
            "episodes": int(s["coverage_seeds"] * len(np.unique(ini))),
        }

    return run


# ---------------------------------------------------------------- grids and main


def make_grids(settings: dict, methods=None, coverage_methods=None) -> tuple[Grid, Grid]:
    """The diversity (method x seed) and coverage (method x seed) grids of ``settings``."""
    shared = {k: v for k, v in settings.items() if k != "seeds"}
    diversity = Grid(BENCHMARK, {"method": list(methods or METHODS), "seed": settings["seeds"]},
                     {**shared, "grpo": GRPO})
    coverage = Grid(COVERAGE, {"method": list(coverage_methods or COVERAGE_METHODS),
                               "seed": settings["seeds"]},
                    {k: shared[k] for k in ("suite", "tasks", "demos_per_task", "K",
                                            "warmup_steps", "coverage_init_states",
                                            "coverage_seeds")})
    return diversity, coverage


def run(settings: dict, out, *, scale: str = "small", methods=None, coverage_methods=None,
        argv=None, progress: bool = True, shard=None) -> dict:
    """Runs (or resumes) every diversity and coverage cell of ``settings`` under ``out``.

    Args:
        settings (dict): a :data:`SCALES` entry (or a smaller one, for tests).
        out (path): ``<out>/cells``, ``<out>/coverage/cells``, ``<out>/plots``,
            ``<out>/shared`` (the cached warm-up) and ``<out>/scratch``.

    Keyword Args:
        scale (str): the scale recorded in the cells.
        methods, coverage_methods (list of str, optional): a subset of the methods.
        shard (tuple of int, optional): ``(index, count)``: this process's share of each
            grid (see :func:`~torchrl_extoken.recipes.run_cells`).

    Returns:
        ``{"diversity": records, "coverage": records}``.

    Example:
        >>> records = run(SCALES["small"], "results/diversity/small")  # doctest: +SKIP
    """
    out = Path(out)
    cache = {}

    def start_of(_cell_settings):
        # one warm-up per benchmark run, shared by every cell of both grids (built from
        # the full settings: the coverage grid records only the ones it depends on)
        if "start" not in cache:
            cache["start"] = prepare(settings, out / "shared", progress)
        return cache["start"]

    diversity, coverage = make_grids(settings, methods, coverage_methods)
    pending = [c for grid, folder in ((diversity, out), (coverage, out / "coverage"))
               for c in grid.cells(scale, folder)
               if not (folder / "cells" / f"{c.name}.json").exists()]
    if pending:  # before the first cell, so that no cell's wall time includes the warm-up
        start_of(settings)
    cov = run_cells(coverage, make_coverage_fn(start_of, out / "plots", progress),
                    out / "coverage", scale=scale, argv=argv, progress=progress, shard=shard)
    div = run_cells(diversity, make_diversity_fn(start_of, progress), out, scale=scale,
                    argv=argv, progress=progress, shard=shard)
    return {"diversity": div, "coverage": cov}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_cell_arguments(parser)
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=None,
                        help="run only these diversity methods")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = default_out(BENCHMARK, args.scale) if args.out is None else Path(args.out)
    return run(SCALES[args.scale], out, scale=args.scale, methods=args.methods, argv=argv,
               progress=args.progress, shard=args.shard)


if __name__ == "__main__":
    main()
