"""RL that climbs (#31): GRPO levers from the recipe's start, under one written protocol.

**The protocol, fixed before any cell ran.**

* *Start*: the recipe's RL start (``recipes.prepare_rl``: K=3, 50 demos per task, the
  12,000-step warm-up), warm-up seed = RL seed, mode ``grpo`` (the ``use_token=False``
  baseline policy), spatial, all 10 tasks.
* *Budget*: 512 rollouts per step (64 groups of G=8); one process per cell, one cell per
  core (``collector="single"``), so step times compare within a run.
* *Protocol* ``held_out`` (train on the train split, evaluate on the disjoint eval split)
  unless a cell says ``peer`` (train and evaluate on the same 50 eval states per task).
* *Metric*: greedy success (expected-value decoding) on all 500 eval states at steps 0,
  20, 40 and 60 (never the best of noisy periodic evals); the per-step log keeps the
  approximate KL, the clip fraction, the gradient norm before clipping, sampled success
  (overall and per task), the groups kept and the learning rate.
* *Early stop*: a cell stops at the first eval that falls 5 points below its start.
* *Screen* (``--scale small``): each lever 20 steps on seed 0, against ``v1`` (today's
  ``RECIPE_GRPO``, frozen as ``RECIPE_GRPO_V1``) in the same run.
* *Confirm* (``--scale medium``): the best two screened levers (by the step-20 gain over
  the start), and ``v1`` as the control, for 60 steps on seeds 0, 1, 2. Ties on the gain
  are broken by the gain on the two stacking tasks (the weakest skill). (The tie-break was
  written when ``mean_offset`` and ``skip_solved`` had tied at +0.070, before ``gae``'s
  screen cell had finished.)
* *The rule that makes a lever the recipe's default*: in the confirmation, the lever with
  the highest seed-mean greedy success at step 60 becomes ``RECIPE_GRPO`` if that mean
  beats ``v1``'s seed mean at step 60 by at least 3 points and none of its seeds ends
  below its own start. Otherwise ``RECIPE_GRPO`` stays ``RECIPE_GRPO_V1``. (Written
  while the screen's first cells ran, before any confirmation cell; the starts were
  rebuilt this session, so the medium sample-efficiency grid's GRPO@512 cells, whose
  starts differ, are not the control.)

Levers (GRPOConfig fields over ``RECIPE_GRPO_V1``; :data:`LEVERS`):

* ``learned_std``: the Gaussian rollouts' std learned per action dimension, bounded to
  [0.01, 0.2] (DPPO's bounds, ResiP's state-independent log-std), starting at 0.1;
* ``kl_adaptive``: KL control, target KL 0.02: the epochs stop after an epoch whose mean
  KL passes the target, and the learning rate adapts to the last epoch's KL within
  [3e-6, 3e-4] (RSL-RL). (Its first cell ran a per-minibatch stop, which one noisy
  estimate tripped at the second minibatch of every step, so the logged KL read 0 and the
  rate climbed to 3e-4; that cell was discarded, the rule fixed, the cell rerun.)
* ``skip_solved``: dynamic init-state sampling (RIPT-VLA): a state whose last group all
  succeeded is passed over 3 times, so the budget goes to unsolved states;
* ``clip_epochs``: a clip sized for the Gaussian ratio (0.05 both ways) with 8 epochs;
* ``mean_offset``: a zero-initialised continuous residual on the decoded action, so the
  gradient moves the deployed action with Jacobian 1 instead of through the bins' softmax
  (added after the diagnosis: the expected bin value's Jacobian is 0.022 per unit logit
  at the recipe's start, 0.62x the 3,000-step start's that did climb);
* ``chunk_noise``: the Gaussian noise correlated over a chunk's 8 steps (rho = 0.8): the
  diagnosis found every failure a timeout, and white per-step noise is averaged away by
  the position controller, so rollouts barely differ in speed or direction (added after
  the diagnosis, before its cell ran);
* ``learned_std_fast``: ``learned_std`` with the std's own learning rate, 3e-3 (100x the
  policy's): at 3e-5 the std stayed at 0.1002 after 20 steps (added after that cell);
* ``gae``: a value baseline: a learned V(s) and per-decision GAE (gamma 0.99 per decision,
  lambda 0.95) instead of the group mean, every group kept (the diagnosis: timeouts, so
  credit for speed and for the decision that helped, not the whole episode);
* ``combo``: ``mean_offset``, ``skip_solved``, ``gae`` and ``kl_adaptive`` together
  (defined after the screen, where each gained 6-7 points alone; not part of the first
  confirmation);
* ``lr_1e-4``, ``lr_3e-4``: ``v1`` at a larger learning rate, for the largest lr at which
  greedy eval does not drop over 20 steps.

Usage::

    python benchmarks/rl_climb.py --scale small --shard 0/2 &   # the screen, 2 cores
    python benchmarks/rl_climb.py --scale small --shard 1/2
    python benchmarks/make_results.py
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

from torchrl_extoken.recipes import (
    FEW_SHOT_START,
    RECIPE_GRPO_V1,
    RECIPE_START,
    Grid,
    benchmark_start,
    run_mode,
)
from torchrl_extoken.recipes.cells import grid_main
from torchrl_extoken.training import GRPOConfig, config_record
from torchrl_extoken.utils import atomic_write

BENCHMARK = "rl_climb"
#: each lever's GRPOConfig fields over RECIPE_GRPO_V1
LEVERS = {
    "v1": {},
    "learned_std": dict(noise_std_bounds=(0.01, 0.2)),
    "kl_adaptive": dict(target_kl=0.02, adaptive_lr=True),
    "skip_solved": dict(skip_solved=3),
    "clip_epochs": dict(clip_epsilon=(0.05, 0.05), epochs=8),
    "mean_offset": dict(mean_offset=True),
    "chunk_noise": dict(noise_correlation=0.8),
    "learned_std_fast": dict(noise_std_bounds=(0.01, 0.2), noise_std_lr=3e-3),
    "gae": dict(advantage="gae"),
    # the screen's orthogonal levers stacked (defined after the screen, not yet run): per-
    # decision credit, the residual mean, unsolved starts and KL control together
    "combo": dict(mean_offset=True, skip_solved=3, advantage="gae", target_kl=0.02,
                  adaptive_lr=True),
    # the step-size question: the largest lr at which greedy eval does not drop in 20 steps
    "lr_1e-4": dict(lr=1e-4),
    "lr_3e-4": dict(lr=3e-4),
}
#: the protocols: what RL trains on
PROTOCOLS = {"held_out": dict(train_split="train"), "peer": dict(train_split="eval")}
#: points of a cell's eval below its start that stop it
STOP_DROP = 0.05

SCALES = {
    "small": dict(suite="spatial", **RECIPE_START, levers=list(LEVERS), seeds=[0],
                  protocols=["held_out"], steps=20, eval_every=20, eval_init_states=50,
                  budget=512),
    # the confirmation's levers are filled in by the screen's rule (the best two by gain);
    # the few-shot start (T2), the peer protocol and another suite (T3) run as cells of the
    # same grid, chosen on the command line (--starts, --protocols, --suites, --seeds)
    "medium": dict(suites=["spatial"], starts=["recipe"], levers=[], seeds=[0, 1, 2],
                   protocols=["held_out"], start_settings={"recipe": RECIPE_START,
                                                           "fewshot": FEW_SHOT_START},
                   steps_by_start={"recipe": 60, "fewshot": 100}, eval_every=20,
                   eval_init_states=50, budget=512),
}
#: the axes of each scale, outermost first (small: its cells predate the others)
AXES = {"small": ("protocol", "lever", "seed"),
        "medium": ("suite", "start", "protocol", "lever", "seed")}


def make_grid(scale: str) -> Grid:
    s = SCALES[scale]
    plural = {a: a + "s" for a in AXES[scale]}
    settings = {k: v for k, v in s.items() if k not in plural.values()}
    # each cell reads its lever's changes from LEVERS and records them: levers can be
    # added without touching the settings that earlier cells were recorded with
    settings["grpo"] = RECIPE_GRPO_V1
    # seed-major: every lever's seed 0 first, so a cut run still compares levers
    priority = (lambda p: p["seed"]) if scale == "medium" else None
    return Grid(BENCHMARK, {a: s[plural[a]] for a in AXES[scale]}, settings, priority=priority)


def cell_settings(cell) -> dict:
    """The suite, start and steps of a cell, whichever scale it belongs to."""
    s, p = cell.settings, cell.params
    if "start_settings" not in s:  # the screen: the recipe's start on spatial
        return {**s, "start": "recipe"}
    start = p["start"]
    return {**s, **s["start_settings"][start], "suite": p["suite"], "start": start,
            "steps": s["steps_by_start"][start]}


def lever_config(cell, out: str, progress) -> GRPOConfig:
    s, p = cell_settings(cell), cell.params
    changes = LEVERS[p["lever"]]
    return GRPOConfig(suite=s["suite"], tasks=s["tasks"], steps=s["eval_every"],
                      rollouts_per_step=s["budget"], eval_every=s["eval_every"],
                      eval_init_states=s["eval_init_states"], seed=cell.seed, out=out,
                      progress=progress, collector="single",
                      **{**s["grpo"], **PROTOCOLS[p["protocol"]], **changes})


#: the per-step log entries a cell keeps (every train/success/<task> too)
KEPT = ("train/success", "train/groups_kept", "losses/approx_kl",
        "losses/approx_kl_last_epoch", "losses/clipfrac",
        "losses/grad_norm", "losses/ratio_first", "train/optim_steps", "charts/lr",
        "train/noise_std", "train/starts_marked", "time/collect", "time/update", "time/eval",
        "charts/interactions")


def _resume_from_screen(cell, out: Path) -> None:
    """A confirmation cell starts from its screen cell's checkpoint when this machine has it.

    The screen ran the same config for its first 20 steps (only ``steps`` differs, which a
    resume may change), so continuing from it is exactly the uninterrupted run:
    ``train_grpo`` refuses a checkpoint of other settings. Scratch folders are not
    committed, so elsewhere the cell runs from step 0, to the same numbers.
    """
    p = cell.params
    if cell.scale != "medium" or (p["suite"], p["start"]) != ("spatial", "recipe"):
        return
    own = Path(cell.scratch) / "checkpoint.pt"
    name = f"protocol={p['protocol']}__lever={p['lever']}__seed={p['seed']}"
    screen = out.parent / "small" / "scratch" / name / "checkpoint.pt"
    if not own.exists() and screen.exists():
        # a copy cut short must not leave a truncated checkpoint the cell would resume from
        atomic_write(own, lambda tmp: shutil.copyfile(screen, tmp))
        print(f"{cell.name}: resuming from the screen's checkpoint {screen}", flush=True)


def make_cell_fn(out: Path, progress):
    starts = {}

    def run(cell) -> dict:
        s = cell_settings(cell)
        key = (s["suite"], s["start"], cell.seed)
        if key not in starts:
            # mode grpo trains the baseline alone: the token policy is not needed here
            starts[key] = benchmark_start(s, cell.seed, out / "shared", progress=progress,
                                          token_policy=False)
        start = starts[key]
        config = lever_config(cell, str(cell.scratch), progress)
        _resume_from_screen(cell, out)
        t0 = time.perf_counter()
        stopped = None
        result = policy = None
        for end in range(s["eval_every"], s["steps"] + 1, s["eval_every"]):
            # one segment at a time (a resume: steps may grow), so a falling lever stops
            config = dataclasses.replace(config, steps=end)
            result, policy, _ = run_mode("grpo", start.warmup, config)
            first, last = result.evals[0]["success"], result.evals[-1]["success"]
            if last <= first - STOP_DROP:
                stopped = end
                break
        history = result.history
        keys = [k for k in KEPT if any(k in h for h in history)]
        keys += sorted({k for h in history for k in h if k.startswith("train/success/")})
        steps_run = len(history)
        return {
            "curve": result.eval_curve(),
            "initial_success": result.evals[0]["success"],
            "final_success": result.evals[-1]["success"],
            "final_per_task": result.evals[-1]["per_task"],
            "initial_per_task": result.evals[0]["per_task"],
            "stopped_at": stopped,
            "history": {k: [h.get(k) for h in history] for k in keys},
            "wall_time": result.wall_time,
            "step_seconds": (result.wall_time["collect"] + result.wall_time["update"])
                            / max(steps_run, 1),
            "cell_seconds": time.perf_counter() - t0,
            "lever_changes": {k: list(v) if isinstance(v, tuple) else v
                              for k, v in LEVERS[cell.params["lever"]].items()},
            "config": {k: v for k, v in config_record(config).items()
                       if k not in ("out", "progress")},
        }

    return run


def main(argv=None) -> list[dict]:
    return grid_main(BENCHMARK, lambda args: make_grid(args.scale), make_cell_fn, argv,
                     description=__doc__.split("\n\n")[0], add_arguments=_add_arguments,
                     before_cells=_set_axes)


def _add_arguments(parser) -> None:
    parser.add_argument("--levers", default=None,
                        help="comma-separated levers for --scale medium (the screen's best two)")
    for axis in ("suites", "starts", "protocols", "seeds"):
        parser.add_argument(f"--{axis}", default=None,
                            help=f"comma-separated {axis} for --scale medium")


def _set_axes(args, parser) -> None:
    """Narrows the scales' axes to the ones the command line names."""
    if args.levers:
        SCALES[args.scale]["levers"] = args.levers.split(",")
    for axis in ("suites", "starts", "protocols", "seeds"):
        value = getattr(args, axis)
        if value:
            if args.scale != "medium":
                parser.error(f"--{axis} applies to --scale medium")
            items = value.split(",")
            SCALES["medium"][axis] = [int(v) for v in items] if axis == "seeds" else items
    if not SCALES[args.scale]["levers"]:
        parser.error(f"--scale {args.scale} needs --levers (the screen's best two).")


if __name__ == "__main__":
    main()
