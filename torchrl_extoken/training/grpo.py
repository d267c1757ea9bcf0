"""``train_grpo``: GRPO fine-tuning of a chunk policy on the embedded suite.

One RL step is synchronous and on-policy, the way TorchRL's ``vla_grpo`` recipe and
SimpleVLA-RL run it:

1. **collect** ``B = groups x G`` whole episodes from the *train* init states with the
   current weights: a TorchRL :class:`~torchrl.collectors.Collector` (or
   :class:`~torchrl.collectors.MultiSyncCollector`) with ``trajs_per_batch=B`` and
   ``reset_at_each_iter=True``, so every step starts fresh episodes and no decision comes
   from older weights;
2. **advantage**: the batch goes into a buffer whose ``MCAdvantage`` transform writes
   ``(R - mean) / std`` per group and drops all-fail / all-success groups;
3. **update**: ``epochs`` passes of ``ClipPPOLoss`` (no critic, clip ``(0.2, 0.28)``)
   over the kept decisions, in minibatches, with gradient-norm clipping and an optional
   KL to the warm-up policy;
4. every ``eval_every`` steps, **evaluate** greedily on the disjoint *eval* init states.

Every step is a pure function of the weights, the optimiser state, ``seed`` and the
step index: the env, the token transform and torch's generator are reseeded from
``(seed, step)`` at the start of each step. That is what makes a resumed run continue
exactly like an uninterrupted one.

With ``tokens=None`` this is the plain GRPO baseline; with ``tokens="uniform"`` each
rollout is conditioned on an exploration token held fixed for its episode (ExToken's
structured exploration), through :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`
slotted in unchanged. With ``tokens="selector"`` (ExToken complete, mode ``extoken``) a
:class:`~torchrl_extoken.modules.TokenSelector` draws each group's token from its
initial observation, and learns by REINFORCE from the groups' mean successes.

=========  ==================  ==========================================================
mode       ``config.tokens``   token of each GRPO group; at evaluation
=========  ==================  ==========================================================
grpo       ``None``            none (the ``use_token=False`` baseline policy)
uniform    ``"uniform"``       uniform in ``0..K-1``; uniform
extoken    ``"selector"``      the selector's draw at temperature 2; its argmax
selector_  ``"selector"`` and  as extoken, but GRPO's policy update is off
only       ``update_policy=``  (:data:`MODE_SETTINGS`): only the selector learns, and the
           ``False``           policy's parameters stay bit-identical
=========  ==================  ==========================================================

**Where tokens are drawn.** With ``token_draw="planned"`` (the default) the step's
(task, init state, token) of every rollout is drawn in this process before the
collection (:class:`~torchrl_extoken.training.step_plan.StepPlanner`, from ``(seed,
step)`` and the selector's weights only) and reaches the envs as reset targets
(:class:`~torchrl_extoken.transforms.ResetPlan`), so ``uniform`` and ``extoken`` run on
``MultiSyncCollector`` like ``grpo``, with the same plan on every collector. With
``token_assignment="per_rollout"`` the G rollouts of a group share their start but each
draws its own token.
"""


from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from ..objectives.grpo import ReferenceKL, make_grpo_buffer, make_grpo_loss
from ..progress import progress_bar
from ..utils import atomic_write_json
from .device import collecting_policy, place_learner, sync_policy_weights, to_learner
from .grpo_collection import make_grpo_collector, trajectory_summary
from .grpo_config import GRPOConfig, GRPOResult
from .grpo_envs import as_policy_interface, max_decisions
from .rollout_filter import RandomRolloutFilter
from .run_common import (
    close_collection,
    collect_step,
    configure_actor,
    evaluate_run,
    evaluation_due,
    first_evaluation,
    load_run_checkpoint,
    log_row,
    make_logger,
    make_planner,
    make_selector_trainer,
    make_watchdog,
    save_run_checkpoint,
    selector_step,
)
from .value_baseline import GAEBaseline, make_decision_buffer

__all__ = ["train_grpo", "grpo_update", "make_policy_optimizer"]

def _check_selector_only(config: GRPOConfig, actor) -> None:
    if not config.update_policy and not as_policy_interface(actor).use_token:
        raise ValueError("selector_only (update_policy=False) trains the token selector on a "
                         "token-conditioned policy's rollouts, but this policy takes no token "
                         "(use_token=False): pass the token policy of the warm-up.")


def _rollout_filter(config: GRPOConfig, rollout_filter):
    """The filter of ``config.candidates_per_group``, checked against ``config.rollout_filter``."""
    if config.candidates_per_group is None:
        if rollout_filter is not None:
            raise ValueError("A rollout_filter was given but candidates_per_group is None: set "
                             "candidates_per_group > group_size (and rollout_filter) in the config.")
        return None
    if rollout_filter is None:
        if config.rollout_filter != "random":
            raise ValueError(f"rollout_filter={config.rollout_filter!r} needs the filter: pass "
                             "train_grpo(..., rollout_filter=...) (e.g. a DiverseRolloutFilter).")
        return RandomRolloutFilter()
    if not callable(rollout_filter):
        raise TypeError(f"rollout_filter must be a callable (batch, keep) -> batch, got "
                        f"{type(rollout_filter).__name__}.")
    name = getattr(rollout_filter, "name", "custom")
    if name != config.rollout_filter:
        raise ValueError(f"The rollout filter given is {name!r} but config.rollout_filter is "
                         f"{config.rollout_filter!r}: they must agree (the config is the record).")
    return rollout_filter


def train_grpo(config: GRPOConfig, actor, *, reference=None, selector=None,
               rollout_filter=None) -> GRPOResult:
    """Fine-tunes ``actor`` with GRPO on ``config.suite`` (see the module docstring): an
    embedded suite, or any env that meets the GRPO env contract through its
    :class:`~torchrl_extoken.envs.GRPOEnvSpec`.

    The actor is trained in place. Its sampling temperature and log-prob level are set
    from ``config`` (the same distribution collects and enters the loss, so the PPO ratio
    is exactly 1 at the first minibatch of every step).

    Logged every step (CSV by default, under ``config.out/logs``): ``train/success``
    (sampled), ``train/groups_kept``, ``train/groups_dropped``, ``losses/clipfrac``,
    ``losses/approx_kl``, ``losses/entropy``, ``losses/ratio_first`` (the mean ratio of
    the first minibatch: 1), ``charts/env_decisions``, ``charts/interactions`` (env steps
    so far), ``time/collect``, ``time/update``, ``time/eval``; ``eval/success`` (greedy,
    eval init states) every ``eval_every`` steps and at the start and end.

    Args:
        config (GRPOConfig): the run.
        actor: an :class:`~torchrl_extoken.modules.ExTokenActor` (the warm-up policy).

    Keyword Args:
        reference: the frozen policy of the KL term (default: a copy of ``actor`` as given;
            only used when ``config.kl_coef > 0``).
        selector (TokenSelector, optional): with ``config.tokens="selector"`` (mode
            ``extoken``), the token selector: it draws each group's token at reset (at
            ``config.selector.temperature``), is updated by REINFORCE on (s0, task,
            token, group mean success) records every ``config.selector.every`` steps
            (:class:`~torchrl_extoken.training.SelectorTrainer`), and picks its argmax
            token at evaluation. Trained in place; its state is checkpointed.
        rollout_filter (callable, optional): with ``config.candidates_per_group = C``,
            ``rollout_filter(batch, G) -> batch`` keeps ``G`` whole trajectories of each
            group of ``C`` before the advantages (e.g.
            :class:`~torchrl_extoken.training.rollout_filter.DiverseRolloutFilter`); its
            ``name`` must equal ``config.rollout_filter``. Default with
            ``rollout_filter="random"``: a
            :class:`~torchrl_extoken.training.rollout_filter.RandomRolloutFilter`.
            ``charts/interactions`` and ``train/success`` count all ``C`` candidates.

    Returns:
        a :class:`GRPOResult`.

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=0)
        >>> cfg = GRPOConfig(rollouts_per_step=16, steps=1, tasks=[0], eval_init_states=2,
        ...                  collector="single", progress=False)
        >>> result = train_grpo(cfg, actor)  # doctest: +SKIP
    """
    config.validate()
    rollout_filter = _rollout_filter(config, rollout_filter)
    configure_actor(actor, config)
    _check_selector_only(config, actor)
    device = place_learner(config.device, actor, reference)
    selector_trainer = make_selector_trainer(config, actor, selector)
    params = [p for p in actor.parameters() if p.requires_grad]
    optim = make_policy_optimizer(actor, config)
    kl_term = ReferenceKL(actor, reference=reference) if config.kl_coef > 0 else None
    loss_module = make_grpo_loss(actor, clip_epsilon=tuple(config.clip_epsilon),
                                 entropy_coef=config.entropy_coef)
    out = None if config.out is None else Path(config.out)
    ckpt = None if out is None else out / "checkpoint.pt"
    history, evals, wall = [], [], {"collect": 0.0, "update": 0.0, "eval": 0.0}
    baseline = _make_baseline(config, actor)
    start, planner_state = 0, None
    if ckpt is not None and config.resume and ckpt.exists():
        start, history, evals, wall, planner_state = load_run_checkpoint(
            ckpt, actor, optim, config, selector_trainer, baseline)
    logger = make_logger(config)
    interactions = history[-1]["charts/interactions"] if history else 0
    collecting = collecting_policy(actor, device)  # the envs' side: a CPU copy
    first_evaluation(collecting, config, selector=selector, evals=evals, wall=wall, logger=logger)

    collection = config.collection_config()
    planner, plan = make_planner(collection, actor, selector)
    if planner is not None and planner_state is not None:
        planner.load_state_dict(planner_state)
    collector, env = make_grpo_collector(collection, collecting, selector=selector, plan=plan)
    iface = as_policy_interface(actor)
    rb = _make_buffer(config, baseline, config.rollouts_per_step * max_decisions(
        config, iface.chunk_size))
    bar = progress_bar(range(start, config.steps), initial=start, total=config.steps,
                       progress=config.progress, desc=f"GRPO {config.env.name}")
    watchdog = make_watchdog(collector, env, config, hint=(
        "Rerun with the same config: it resumes from the last checkpoint in "
        f"{str(out)!r} (every {config.checkpoint_every} steps)." if out is not None
        else "Set out= to checkpoint, so that a rerun can resume."))
    try:
        with watchdog:
            iterator = iter(collector)
            for step in bar:
                row = {"step": step + 1}
                if config.anneal_lr:
                    for group in optim.param_groups:
                        group["lr"] = group.get("base_lr", config.lr) * (1.0 - step / config.steps)
                row["charts/lr"] = optim.param_groups[0]["lr"]
                # ---- plan (tokens, init states) in this process, then collect
                batch = collect_step(iterator, collector, config, step, row,
                                     planner=planner, plan=plan, watchdog=watchdog)
                summary = trajectory_summary(batch)
                interactions += int(summary["env_steps"].sum())
                row["train/success"] = float(summary["success"].mean())
                row.update(_per_task_success(summary, config))
                if config.skip_solved:
                    row["train/starts_solved"] = planner.record(
                        summary["task"], summary["init"], summary["success"])
                    row["train/starts_marked"] = len(planner.solved)
                row["charts/env_decisions"] = int(batch.numel())
                row["charts/interactions"] = int(interactions)
                if rollout_filter is not None:
                    batch = _filter_candidates(rollout_filter, batch, config, row)
                # ---- advantage (MCAdvantage, dynamic sampling) and update
                t0 = time.perf_counter()
                rb.empty()
                if baseline is not None:
                    batch = baseline.advantages(batch)
                rb.extend(batch)
                n_groups = int(summary["group"].unique().numel())
                kept = _kept_groups(rb)
                row["train/groups_kept"] = kept
                row["train/groups_dropped"] = n_groups - kept
                if len(rb) == 0 or not config.update_policy:
                    # selector_only: the policy update is off, not merely small
                    row["train/skipped"] = 1
                else:
                    row.update(grpo_update(rb, loss_module, optim, params, config, kl_term))
                    row["train/skipped"] = 0
                    sync_policy_weights(collector, actor, collecting)
                    row.update(_after_update(actor, optim, config, row, baseline, batch, step))
                if selector_trainer is not None:
                    row.update(selector_step(selector_trainer, batch, step, iface.token_key))
                row["time/update"] = time.perf_counter() - t0
                if evaluation_due(config, step + 1):
                    _evaluate_step(collecting, config, selector, step + 1, interactions, evals, row)
                for k in ("collect", "update", "eval"):
                    wall[k] += row.get(f"time/{k}", 0.0)
                history.append(row)
                log_row(logger, row, step + 1)
                bar.set_postfix(success=f"{row['train/success']:.2f}",
                                kept=f"{kept}/{n_groups}",
                                eval=f"{evals[-1]['success']:.2f}")
                if ckpt is not None and ((step + 1) % config.checkpoint_every == 0
                                         or step + 1 == config.steps):
                    save_run_checkpoint(ckpt, actor, optim, step + 1, history, evals, wall,
                                        config, selector_trainer, planner, baseline)
    finally:
        close_collection(collector, watchdog, planner, plan)
    result = GRPOResult(history, evals, config, wall)
    if out is not None:
        atomic_write_json(out / "result.json", result.to_dict())
    return result


def _make_buffer(config: GRPOConfig, baseline, capacity: int):
    """The step's buffer: GRPO's group advantages, or the decisions of ``advantage="gae"``."""
    if baseline is None:
        return make_grpo_buffer(config.group_size, capacity,
                                minibatch_size=config.minibatch_size,
                                keep_return_bounds=config.keep_return_bounds)
    return make_decision_buffer(capacity, minibatch_size=config.minibatch_size)


def _filter_candidates(rollout_filter, batch, config: GRPOConfig, row: dict):
    """Keeps ``group_size`` of each group's candidates; only the kept enter the advantages
    (all of them cost interactions)."""
    batch = rollout_filter(batch, config.group_size)
    kept_summary = trajectory_summary(batch)
    _, per_group = kept_summary["group"].unique(return_counts=True)
    if (per_group != config.group_size).any():
        raise ValueError(f"The rollout filter must keep group_size={config.group_size} "
                         f"whole trajectories per group, kept {per_group.tolist()}.")
    row["train/success_kept"] = float(kept_summary["success"].mean())
    return batch


def _after_update(actor, optim, config: GRPOConfig, row: dict, baseline, batch,
                  step: int) -> dict:
    """What follows a policy update: the adaptive rate, the value fit, the learned std."""
    out = {}
    if config.adaptive_lr:
        # how far the whole step moved the policy: its last epoch's KL
        _adapt_lr(optim, config, row["losses/approx_kl_last_epoch"])
    if baseline is not None:
        gen = torch.Generator().manual_seed(
            int(np.random.SeedSequence([config.seed, step, 0x56414C]).generate_state(1)[0]))
        out.update(baseline.fit(batch, generator=gen))
    if getattr(actor, "learned_noise", False):
        out["train/noise_std"] = float(actor.net.noise_std_value().detach().mean())
    return out


def _evaluate_step(actor, config: GRPOConfig, selector, done: int, interactions: int,
                   evals: list, row: dict) -> None:
    t0 = time.perf_counter()
    evals.append({**evaluate_run(actor, config, selector=selector, step=done),
                  "interactions": int(interactions)})
    row["time/eval"] = time.perf_counter() - t0
    row["eval/success"] = evals[-1]["success"]
    for key in ("oracle", "selector_regret"):
        if key in evals[-1]:
            row[f"eval/{key}"] = evals[-1][key]


def _make_baseline(config: GRPOConfig, actor) -> GAEBaseline | None:
    """The learned value of ``advantage="gae"`` (None for GRPO's group advantage)."""
    if config.advantage != "gae":
        return None
    iface = as_policy_interface(actor)
    state_dim = getattr(getattr(actor, "net", None), "state_dim", None)
    if state_dim is None:
        from ..envs.spec import env_sizes

        state_dim = env_sizes(config.env)[0]
    return GAEBaseline(int(state_dim), config.env.num_tasks,
                       num_tokens=iface.num_tokens if iface.use_token else 0,
                       gamma=config.gae_gamma, lmbda=config.gae_lambda, lr=config.value_lr,
                       minibatch_size=config.minibatch_size, seed=config.seed)


def _per_task_success(summary: dict, config: GRPOConfig) -> dict:
    """``train/success/<task name>``: the step's sampled success per task it collected."""
    names = config.env.task_names
    row = {}
    for task in summary["task"].unique().tolist():
        mask = summary["task"] == task
        row[f"train/success/{names[int(task)]}"] = float(summary["success"][mask].mean())
    return row


def _kept_groups(rb) -> int:
    if len(rb) == 0:
        return 0
    return int(rb[:].get("group_id").unique().numel())


def grpo_update(rb, loss_module, optim, params, config: GRPOConfig, kl_term=None) -> dict:
    """One step's update: ``config.epochs`` passes over the buffer in minibatches.

    Each minibatch: the GRPO loss (plus ``config.kl_coef`` times ``kl_term`` when given),
    a NaN check before the optimiser sees anything, gradient-norm clipping, an optimiser
    step. The mean ratio of the first minibatch is measured (1 for on-policy data).

    Args:
        rb: the step's buffer (:func:`~torchrl_extoken.objectives.make_grpo_buffer`).
        loss_module: :func:`~torchrl_extoken.objectives.make_grpo_loss`'s loss.
        optim: the optimiser of ``params``.
        params: the trained parameters (for gradient clipping).
        config (GRPOConfig): ``epochs``, ``minibatch_size``, ``max_grad_norm``, ``kl_coef``.
        kl_term (ReferenceKL, optional): the KL to the reference policy.

    Returns:
        a dict of ``losses/*`` diagnostics and ``train/decisions_kept``,
        ``train/optim_steps``.

    Example:
        >>> stats = grpo_update(rb, loss, optim, params, config)  # doctest: +SKIP
    """
    n = len(rb)
    device = config.torch_device
    per_epoch = math.ceil(n / config.minibatch_size)
    stats = {"clip": [], "kl": [], "ent": [], "ref_kl": [], "grad_norm": []}
    ratio_first = None
    for epoch in range(config.epochs):
        epoch_kl = []
        for it in range(epoch * per_epoch, (epoch + 1) * per_epoch):
            mb = to_learner(rb.sample(), device)
            out = loss_module(mb)
            loss = out["loss_objective"] + out.get("loss_entropy", 0.0)
            if kl_term is not None:
                ref_kl = kl_term(mb)
                loss = loss + config.kl_coef * ref_kl
                stats["ref_kl"].append(float(ref_kl.detach()))
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"The GRPO loss is {float(loss)} at update {it}: refusing to step the "
                    "optimiser (check the advantages and the learning rate).")
            if it == 0:
                with torch.no_grad():
                    ratio_first = _mean_ratio(loss_module, mb)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            # the norm before clipping: how far the clip scales the step (inf: no clip)
            grad_norm = torch.nn.utils.clip_grad_norm_(
                params, math.inf if config.max_grad_norm is None else config.max_grad_norm)
            optim.step()
            stats["grad_norm"].append(float(grad_norm))
            stats["clip"].append(float(out["clip_fraction"]))
            stats["kl"].append(float(out["kl_approx"]))
            stats["ent"].append(float(out["entropy"]))
            epoch_kl.append(float(out["kl_approx"]))
        # KL control at the epoch's end, on the epoch's mean: one minibatch's estimate of a
        # per-element KL is too noisy to stop on (CleanRL checks after each epoch too)
        last_epoch_kl = float(np.mean(epoch_kl))
        if config.target_kl is not None and last_epoch_kl > config.target_kl:
            break
    row = {"losses/clipfrac": float(np.mean(stats["clip"])),
           "losses/approx_kl": float(np.mean(stats["kl"])),
           "losses/entropy": float(np.mean(stats["ent"])),
           "losses/ratio_first": ratio_first,
           "losses/grad_norm": float(np.mean(stats["grad_norm"])),
           "losses/approx_kl_last_epoch": last_epoch_kl,
           "train/decisions_kept": n,
           "train/optim_steps": len(stats["grad_norm"])}
    if stats["ref_kl"]:
        row["losses/ref_kl"] = float(np.mean(stats["ref_kl"]))
    return row


#: adaptive_lr's factor and its range around config.lr
_LR_FACTOR, _LR_RANGE = 1.5, 10.0


def _adapt_lr(optim, config: GRPOConfig, kl: float) -> None:
    """RSL-RL's adaptive schedule: the step's KL against ``config.target_kl`` sets the next lr
    (every parameter group keeps its ratio to the policy's rate)."""
    for group in optim.param_groups:
        lr, base = group["lr"], group.get("base_lr", config.lr)
        if kl > 2 * config.target_kl:
            lr = max(lr / _LR_FACTOR, base / _LR_RANGE)
        elif kl < config.target_kl / 2:
            lr = min(lr * _LR_FACTOR, base * _LR_RANGE)
        group["lr"] = lr


def make_policy_optimizer(actor, config: GRPOConfig) -> torch.optim.Adam:
    """The policy's Adam: ``config.lr``, and ``config.noise_std_lr`` for a learned rollout std.

    Every group records its ``base_lr``, which ``anneal_lr`` and ``adaptive_lr`` scale.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="none", sampling="gaussian").with_learned_noise()
        >>> opt = make_policy_optimizer(actor, GRPOConfig(noise_std_bounds=(0.01, 0.2),
        ...                                               noise_std_lr=3e-3))
        >>> [g["lr"] for g in opt.param_groups]
        [3e-05, 0.003]
    """
    params = [p for p in actor.parameters() if p.requires_grad]
    std = getattr(getattr(actor, "net", None), "noise_logit", None)
    if config.noise_std_lr is None or std is None:
        groups = [{"params": params, "base_lr": config.lr}]
    else:
        rest = [p for p in params if p is not std]
        groups = [{"params": rest, "base_lr": config.lr},
                  {"params": [std], "base_lr": config.noise_std_lr}]
    for group in groups:
        group["lr"] = group["base_lr"]
    return torch.optim.Adam(groups, lr=config.lr)


def _mean_ratio(loss_module, mb) -> float:
    actor = loss_module.actor_network
    key = loss_module.tensor_keys.sample_log_prob
    dist = actor.get_dist(mb.copy())
    lp = dist.log_prob(mb.get(loss_module.tensor_keys.action))
    return float((lp - mb.get(key)).exp().mean())
