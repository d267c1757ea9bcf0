"""``train_recap``: RECAP, advantage-conditioned policy improvement, with exploration tokens.

RECAP (the offline-RL recipe of pi*0.6, which the ExToken paper runs on real robots)
improves a policy by supervised learning alone. Each **iteration**:

1. **collect** ``B`` whole episodes with the current policy conditioned on ``I = 1``
   (the same collectors, plan and seeds as :func:`~torchrl_extoken.training.train_grpo`;
   with tokens, every rollout carries its token, drawn uniformly or by the selector);
2. **selector** (mode ``extoken``): REINFORCE on the iteration's (s0, token, group mean
   success) records (:class:`~torchrl_extoken.training.SelectorTrainer`);
3. **value**: a :class:`~torchrl_extoken.modules.value.SuccessValueNet` (a TorchRL
   ``ValueOperator`` over state, task and token) is fitted on the *whole* dataset, demos
   and every rollout so far, to the Monte-Carlo discounted success-to-go;
4. **label** every row with ``I = [success_to_go - V > eps]`` (:func:`advantage_labels`;
   by default ``eps`` is set per task so that ``positive_fraction`` of its rows are
   positive, as RECAP sets it);
5. **SFT** the policy on the whole dataset conditioned on ``I``, with the indicator
   dropped (``-1``) on a random ``indicator_dropout`` share of the rows, so that the one
   model acts both conditioned and unconditioned (:func:`~torchrl_extoken.training.warmup`
   with a cosine rate decaying to ``lr_floor`` of the peak);
6. **evaluate** greedily on the eval init states with ``I = 1`` and the mode's token
   (the selector's argmax), exactly as :func:`~torchrl_extoken.training.evaluate_run`.

Unlike GRPO, every rollout is kept and reused by every later iteration, and failures
teach too (as ``I = 0``): that is why RECAP suits a small machine, and real robots.

**Checkpoints and the dataset.** With ``config.out``, the dataset
(:class:`~torchrl_extoken.training.recap_data.RecapDataset`, a TorchRL ``ReplayBuffer``
on ``LazyMemmapStorage``) is dumped atomically after the collection and at the end of
each iteration, and an atomic checkpoint names the dump it belongs to; the SFT phase
checkpoints itself every ``sft_checkpoint_every`` steps. A run cut anywhere resumes from
the last of these and ends with the weights of an uninterrupted run: the rollouts of a
cut iteration are never collected twice.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.data.vla.schema import INSTRUCTION_KEY, STATE_KEY

from ..checkpoint import load_checkpoint, save_checkpoint
from ..modules.value import make_success_value
from ..progress import progress_bar
from ..utils import atomic_write_json
from . import run_common
from .config_fields import RECAP_FIELDS, check_fields
from .device import collecting_policy, place_learner, sync_policy_weights
from .grpo_collection import make_grpo_collector, step_seed, trajectory_summary
from .grpo_config import GRPOConfig, GRPOResult, accepts_record_names, config_record
from .grpo_envs import as_policy_interface, max_decisions
from .recap_data import RecapDataset, demo_rows, rollout_rows
from .run_inputs import check_resume, run_inputs
from .selector_config import SelectorConfig
from .warmup import warmup

__all__ = ["RecapConfig", "RecapResult", "recap_config", "train_recap", "fit_value", "predict_value",
           "advantage_labels", "recap_samples"]

_ADVANTAGE = "advantage_indicator"


@accepts_record_names
@dataclass
class RecapConfig(GRPOConfig):
    """Every setting of a RECAP run: :class:`GRPOConfig`'s collection, token, selector,
    evaluation and bookkeeping fields, plus RECAP's own.

    ``steps`` counts RECAP **iterations** here, and ``lr`` is the SFT rate of the
    iterations. GRPO's loss fields (``clip_epsilon``, ``epochs``, ``minibatch_size``,
    ``kl_coef``, ``entropy_coef``, ``keep_return_bounds``, ``log_prob_level``,
    ``anneal_lr``) play no part, nor does ``checkpoint_every`` (RECAP checkpoints at every
    phase, and its SFT every ``sft_checkpoint_every`` steps); ``candidates_per_group`` is
    refused.

    Each iteration's SFT continues from the current weights: ``sft_steps=400`` at
    ``lr=1e-4`` with a cosine decay to 0.1 of the peak, the indicator dropped on 30% of
    the rows.

    Example:
        >>> cfg = RecapConfig(steps=4, rollouts_per_step=64, tokens="selector")
        >>> cfg.validate().positive_fraction
        0.3
    """

    steps: int = 8
    """RECAP iterations (collect, selector, value, labels, SFT, evaluation)"""
    lr: float = 1e-4
    """peak learning rate of each iteration's SFT (AdamW)"""
    sft_steps: int = 400
    """SFT steps per iteration, on minibatches of the whole dataset"""
    sft_batch_size: int = 256
    """rows per SFT step"""
    lr_floor: float = 0.1
    """each iteration's SFT rate decays along a cosine to lr_floor * lr"""
    indicator_dropout: float = 0.3
    """share of the SFT rows whose indicator is dropped (-1: unconditioned), drawn anew
    each iteration, so the same model also acts without the indicator"""
    sft_checkpoint_every: int = 100
    """SFT steps between the SFT phase's own checkpoints (needs out)"""
    gamma: float = 0.99
    """discount per env step of the success-to-go the value regresses"""
    value_steps: int = 300
    """Adam steps of the value fit per iteration (continuing from the last fit)"""
    value_lr: float = 1e-3
    """the value's learning rate"""
    value_batch_size: int = 512
    """rows per value step"""
    value_hidden: int = 128
    """hidden width of the value MLP"""
    advantage_threshold: float | None = None
    """eps of I = [advantage > eps]; None: per task, the quantile that makes
    positive_fraction of its rows positive"""
    positive_fraction: float = 0.3
    """with advantage_threshold=None: the share of each task's rows labelled I = 1"""
    selector: SelectorConfig = dataclasses.field(
        default_factory=functools.partial(SelectorConfig, every=1))
    """the selector's section; ``every`` counts iterations here (default 1: each
    iteration's records)"""

    def validate(self) -> RecapConfig:
        """Raises a ``ValueError`` naming the first bad setting; returns ``self``."""
        super().validate()
        if self.candidates_per_group is not None:
            raise ValueError("RECAP keeps every rollout: candidates_per_group (a GRPO rollout "
                             f"filter) must be None, got {self.candidates_per_group}.")
        check_fields(self, RECAP_FIELDS)
        grpo_only = {"skip_solved": 0, "target_kl": None, "adaptive_lr": False,
                     "noise_std_bounds": None}
        for name, off in grpo_only.items():
            if getattr(self, name) != off:
                raise ValueError(f"{name}={getattr(self, name)!r} is a GRPO update setting that "
                                 f"train_recap does not use (its policy update is SFT): leave it "
                                 f"at {off!r}.")
        return self


@dataclass
class RecapResult(GRPOResult):
    """What :func:`train_recap` returns: :class:`GRPOResult`'s record (``to_dict`` is
    the same JSON), plus the run's dataset and its fitted value.

    Attributes:
        dataset (RecapDataset): every row, with the last iteration's labels.
        value: the success value (a ``ValueOperator``).
    """

    dataset: RecapDataset | None = None
    value: object = None


def fit_value(value, optimizer, data: TensorDict, *, steps: int, batch_size: int, seed: int,
              target_key="success_to_go") -> dict:
    """Fits the success value to ``data``'s Monte-Carlo targets (binary cross-entropy).

    Minibatches are drawn with a generator seeded by ``seed`` alone, so the fit is a pure
    function of the value's weights, the optimiser's state, the data and the seed.

    Args:
        value: a ``ValueOperator`` from :func:`~torchrl_extoken.modules.value.make_success_value`.
        optimizer: its optimiser.
        data (TensorDict): rows with the value's inputs and ``target_key`` in ``[0, 1]``.

    Keyword Args:
        steps (int): optimiser steps.
        batch_size (int): rows per step.
        seed (int): seeds the minibatch draws.
        target_key (NestedKey): the target. Defaults to ``"success_to_go"``.

    Returns:
        ``{"value/loss_first", "value/loss_last", "value/mae"}`` (the mean absolute
        error over every row after the fit).

    Example:
        >>> fit_value(value, torch.optim.Adam(value.parameters()), rows, steps=200,
        ...           batch_size=256, seed=0)  # doctest: +SKIP
    """
    target = data.get(target_key, None)
    if target is None:
        raise ValueError(f"The value's data has no {target_key!r} entry: RECAP's dataset rows "
                         "need the episodes' success (rollout_rows / demo_rows).")
    target = target.float().reshape(-1, 1)
    if ((target < 0) | (target > 1)).any() or not torch.isfinite(target).all():
        raise ValueError(f"The value targets {target_key!r} must lie in [0, 1], got "
                         f"[{float(target.min())}, {float(target.max())}].")
    n = data.batch_size[0]
    gen = torch.Generator().manual_seed(int(seed))
    out_key = value.out_keys[0]
    first = last = math.nan
    for step in range(int(steps)):
        idx = torch.randint(n, (min(int(batch_size), n),), generator=gen)
        pred = value(data[idx].select(*value.in_keys)).get(out_key)
        loss = torch.nn.functional.binary_cross_entropy(
            pred.clamp(1e-6, 1 - 1e-6), target[idx])
        if not torch.isfinite(loss):
            raise FloatingPointError(f"The value loss is {float(loss)} at step {step}.")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        last = float(loss.detach())
        first = last if step == 0 else first
    with torch.no_grad():
        mae = float((predict_value(value, data) - target.reshape(-1)).abs().mean())
    return {"value/loss_first": first, "value/loss_last": last, "value/mae": mae}


def predict_value(value, data: TensorDict, chunk: int = 8192) -> torch.Tensor:
    """The value of every row of ``data``, ``[n]`` (in chunks, without gradients)."""
    out = []
    with torch.no_grad():
        for start in range(0, data.batch_size[0], chunk):
            rows = data[start:start + chunk].select(*value.in_keys)
            out.append(value(rows).get(value.out_keys[0]).reshape(-1))
    return torch.cat(out)


def advantage_labels(advantage: torch.Tensor, task_id: torch.Tensor, *,
                     threshold: float | None = None, positive_fraction: float = 0.3
                     ) -> tuple[torch.Tensor, dict]:
    """RECAP's binary indicator ``I = [advantage > eps]``.

    Args:
        advantage (torch.Tensor): ``[n]`` advantages.
        task_id (torch.Tensor): ``[n]`` (or ``[n, 1]``) task ids.

    Keyword Args:
        threshold (float, optional): ``eps`` for every task. It must lie inside the
            advantages' range ``[min, max)``, else every label would be the same.
        positive_fraction (float): without ``threshold``: per task, ``eps`` is the
            ``1 - positive_fraction`` quantile of its advantages.

    Returns:
        ``(indicator, thresholds)``: int64 ``[n]`` in ``{0, 1}``, and ``{task: eps}``.

    Example:
        >>> adv = torch.tensor([-0.5, 0.1, 0.4, 0.9])
        >>> advantage_labels(adv, torch.zeros(4), threshold=0.2)[0].tolist()
        [0, 0, 1, 1]
    """
    advantage = advantage.reshape(-1).float()
    task = task_id.reshape(-1).long()
    if advantage.shape != task.shape:
        raise ValueError(f"Expected one task id per advantage ({advantage.numel()}), got "
                         f"{task.numel()}.")
    if advantage.numel() == 0 or not torch.isfinite(advantage).all():
        raise ValueError("advantage_labels needs finite advantages, one per row.")
    if threshold is not None:
        low, high = float(advantage.min()), float(advantage.max())
        if not low <= float(threshold) < high:
            raise ValueError(f"The advantage threshold eps={threshold} lies outside the "
                             f"advantages' range [{low:.4g}, {high:.4g}): every row would get "
                             "the same label. Choose eps inside it, or advantage_threshold="
                             "None (a per-task quantile).")
        return (advantage > float(threshold)).long(), {int(t): float(threshold)
                                                       for t in task.unique().tolist()}
    if not 0.0 < positive_fraction < 1.0:
        raise ValueError(f"positive_fraction must be in (0, 1), got {positive_fraction}.")
    indicator = torch.zeros_like(task)
    thresholds = {}
    for t in task.unique().tolist():
        rows = task == t
        eps = float(torch.quantile(advantage[rows], 1.0 - positive_fraction))
        indicator[rows] = (advantage[rows] > eps).long()
        thresholds[int(t)] = eps
    return indicator, thresholds


def recap_samples(data: TensorDict, indicator: torch.Tensor, *, dropout: float, seed: int,
                  instructions=None) -> TensorDict:
    """The SFT samples of one iteration: every row, its indicator, a dropped share.

    Args:
        data (TensorDict): the dataset's rows (:meth:`RecapDataset.data`).
        indicator (torch.Tensor): ``[n]`` labels in ``{0, 1}``.

    Keyword Args:
        dropout (float): share of rows whose indicator becomes ``-1`` (unconditioned).
        seed (int): seeds which rows.
        instructions (sequence of str, optional): the instruction of each task id, for a
            policy that reads instruction strings.

    Returns:
        a TensorDict the warm-up's :class:`~torchrl_extoken.objectives.TokenBCLoss` reads.

    Example:
        >>> samples = recap_samples(rows, labels, dropout=0.3, seed=0)  # doctest: +SKIP
    """
    n = data.batch_size[0]
    gen = torch.Generator().manual_seed(int(seed))
    label = indicator.reshape(n).long().clone()
    label[torch.rand(n, generator=gen) < float(dropout)] = -1
    out = data.select(STATE_KEY, "task_id", "exploration_token", "action", "action_is_pad")
    out.set(_ADVANTAGE, label.reshape(n, 1))
    if instructions is not None:
        task = out["task_id"].reshape(-1).tolist()
        out.set(INSTRUCTION_KEY, NonTensorStack(*[instructions[i] for i in task]))
    return out


def _check_actor(actor, config: RecapConfig) -> None:
    if not getattr(actor, "advantage_input", False):
        raise ValueError("train_recap conditions the policy on the advantage indicator, but "
                         "this policy was built without one: pass actor.with_advantage_input() "
                         "(an ExTokenActor with the indicator input; it starts out acting as "
                         "the given policy).")
    iface = as_policy_interface(actor)
    if iface.use_token and config.tokens is None:
        raise ValueError("The policy is token-conditioned but tokens=None: use the baseline "
                         "policy for RECAP without tokens, or tokens='uniform' / 'selector'.")


def _make_value(actor, config: RecapConfig):
    """The success value over the policy's state, task and token, and its Adam."""
    iface, net = as_policy_interface(actor), actor.net
    num_tokens = iface.num_tokens if config.tokens is not None else 0
    value = make_success_value(net.state_dim, config.env.num_tasks, num_tokens,
                               hidden=config.value_hidden, seed=config.seed,
                               state_key=net.tensor_keys.state,
                               task_id_key=net.tensor_keys.task_id, token_key=iface.token_key)
    return value, torch.optim.Adam(value.parameters(), lr=config.value_lr)


def _capacity(config: RecapConfig, chunk: int, demo_count: int) -> int:
    return demo_count + config.steps * config.rollouts_per_step * max_decisions(config, chunk)


class _Run:
    """The state a RECAP run checkpoints: weights, dataset dump, logs, position."""

    def __init__(self, out: Path | None, config: RecapConfig, first_rows=None):
        self.out = out
        self.ckpt = None if out is None else out / "checkpoint.pt"
        # the demos' rows (tokens included) are an input a resume checks
        self.first_rows = first_rows
        self.inputs = run_inputs(config, demos=first_rows)

    def save(self, *, iteration, phase, dataset_dir, actor, value, value_optim, history,
             evals, wall, interactions, config, selector_trainer, pending_row):
        extra = {"iteration": iteration, "phase": phase, "dataset": dataset_dir.name,
                 "history": history, "evals": evals, "wall": wall,
                 "interactions": interactions, "config": config_record(config),
                 "inputs": self.inputs, "pending_row": pending_row}
        if selector_trainer is not None:
            extra["selector_trainer"] = selector_trainer.state_dict()
        save_checkpoint(self.ckpt, step=iteration, modules={"policy": actor, "value": value},
                        optimizers={"value_optimizer": value_optim}, extra=extra)
        # the checkpoint has landed: older dumps and finished SFT checkpoints can go
        RecapDataset.clean(self.out, keep=dataset_dir)
        if phase == "done":
            for sft in self.out.glob("sft-*.pt"):
                sft.unlink(missing_ok=True)

    def load(self, actor, value, value_optim, selector_trainer, config, capacity):
        """Restores the checkpoint in place (after the same-run check) and loads its dump.

        Returns:
            ``(iteration, phase, interactions, history, evals, wall, pending_row, dataset)``.
        """
        ckpt = load_checkpoint(self.ckpt, restore_rng=False)
        check_resume(self.ckpt, ckpt.extra, config, demos=self.first_rows)
        ckpt.restore(modules={"policy": actor, "value": value},
                     optimizers={"value_optimizer": value_optim}, rng=False)
        if selector_trainer is not None:
            selector_trainer.load_state_dict(ckpt.extra["selector_trainer"])
        x = ckpt.extra
        dataset = RecapDataset.load(self.out / x["dataset"], capacity, gamma=config.gamma)
        RecapDataset.clean(self.out, keep=x["dataset"])  # a dump cut mid-write, if any
        return (x["iteration"], x["phase"], x["interactions"], x["history"], x["evals"],
                x["wall"], x["pending_row"], dataset)


def train_recap(config: RecapConfig, actor, selector=None, *, demos=None, demo_tokens=None
                ) -> RecapResult:
    """RECAP on ``config.suite`` (see the module docstring), with or without tokens.

    The modes are :func:`~torchrl_extoken.training.train_grpo`'s: ``tokens=None`` (RECAP
    alone, on the baseline policy), ``"uniform"`` (a uniform token per group) and
    ``"selector"`` (the selector's tokens, trained by REINFORCE every
    ``config.selector.every`` iterations; its argmax at evaluation). ``update_policy=False``
    trains only the selector.

    Logged per iteration (CSV by default): ``train/success`` (sampled, ``I = 1``),
    ``charts/interactions``, ``data/rows``, ``data/positive``, ``value/*``, ``sft/loss_bc``,
    ``selector/*``, ``eval/success`` and the phases' ``time/*``.

    Args:
        config (RecapConfig): the run.
        actor: an :class:`~torchrl_extoken.modules.ExTokenActor` with the advantage input
            (``warmup_policy.with_advantage_input()``); trained in place.
        selector (TokenSelector, optional): required with ``tokens="selector"``.

    Keyword Args:
        demos (DemoDataset, optional): the warm-up's demos: they enter the dataset at the
            start (labelled like every row).
        demo_tokens (TokenBook or torch.Tensor, optional): the demos' tokens (required
            with ``demos`` in a token mode).

    Returns:
        a :class:`RecapResult` (history, evals, config, wall time, the dataset and the
        value), its record also written to ``out/result.json``.

    Example:
        >>> recap_actor = warmup_policy.with_advantage_input()  # doctest: +SKIP
        >>> result = train_recap(RecapConfig(steps=4, tokens="selector"), recap_actor,
        ...                      selector, demos=demos, demo_tokens=book)  # doctest: +SKIP
    """
    config.validate()
    _check_actor(actor, config)
    if demos is not None and config.tokens is not None and demo_tokens is None:
        raise ValueError(f"tokens={config.tokens!r}: the demos need their tokens "
                         "(demo_tokens=book) to enter a token-conditioned dataset.")
    run_common.configure_actor(actor, config)
    actor.set_advantage(1)  # collection (every worker's copy) and evaluation: I = 1
    iface = as_policy_interface(actor)
    selector_trainer = run_common.make_selector_trainer(config, actor, selector)
    value, value_optim = _make_value(actor, config)
    instructions = list(config.env.instructions) if iface.instruction_key is not None else None

    out = None if config.out is None else Path(config.out)
    first_rows = None if demos is None else demo_rows(
        demos, iface.chunk_size, tokens=demo_tokens if config.tokens is not None else None,
        gamma=config.gamma)
    run = _Run(out, config, first_rows)
    capacity = _capacity(config, iface.chunk_size,
                         0 if first_rows is None else first_rows.batch_size[0])
    history, evals = [], []
    wall = {"collect": 0.0, "value": 0.0, "sft": 0.0, "eval": 0.0}
    start, phase, interactions, pending_row = 0, "done", 0, None
    dataset = None
    if run.ckpt is not None and config.resume and run.ckpt.exists():
        (start, phase, interactions, history, evals, wall, pending_row,
         dataset) = run.load(actor, value, value_optim, selector_trainer, config, capacity)
    if dataset is None:
        dataset = RecapDataset(capacity, gamma=config.gamma)
        if first_rows is not None:
            dataset.add(first_rows)
    logger = run_common.make_logger(config, "recap")
    # the learner on config.device; the envs' side runs a CPU copy
    collecting = collecting_policy(actor, place_learner(config.device, actor))
    run_common.first_evaluation(collecting, config, selector=selector, evals=evals, wall=wall,
                                logger=logger)

    planner, plan = run_common.make_planner(config, actor, selector)
    collector, env = make_grpo_collector(config, collecting, selector=selector, plan=plan)
    bar = progress_bar(range(start, config.steps), initial=start, total=config.steps,
                       progress=config.progress, desc=f"RECAP {config.env.name}")
    watchdog = run_common.make_watchdog(collector, env, config,
                             hint="Rerun with the same config and out= to resume.")
    try:
        with watchdog:
            iterator = iter(collector)
            for it in bar:
                i = it + 1
                if phase == "collected":
                    row = dict(pending_row)  # this iteration's rollouts are in the dataset
                else:
                    row = {"step": i}
                    batch = run_common.collect_step(iterator, collector, config, it, row,
                                                    planner=planner, plan=plan, watchdog=watchdog)
                    summary = trajectory_summary(batch)
                    interactions += int(summary["env_steps"].sum())
                    row["train/success"] = float(summary["success"].mean())
                    row["charts/interactions"] = int(interactions)
                    if selector_trainer is not None:
                        row.update(run_common.selector_step(selector_trainer, batch, it,
                                                            iface.token_key))
                    dataset.add(rollout_rows(batch, iteration=i, gamma=config.gamma,
                                             episode_offset=dataset.num_episodes,
                                             token_key=iface.token_key))
                    if out is not None:
                        dump = dataset.save(out / f"dataset-{i:04d}-collected")
                        run.save(iteration=it, phase="collected", dataset_dir=dump, actor=actor,
                                 value=value, value_optim=value_optim, history=history,
                                 evals=evals, wall=wall, interactions=interactions,
                                 config=config, selector_trainer=selector_trainer,
                                 pending_row=row)
                phase = "done"
                wall["collect"] += row.get("time/collect", 0.0)
                data, indicator = _label_phase(value, value_optim, dataset, config, i, row)
                _sft_phase(actor, data, indicator, config, i, out, instructions, row)
                sync_policy_weights(collector, actor, collecting)
                # ---- evaluate (greedy, I = 1, the mode's token)
                if run_common.evaluation_due(config, i):
                    t0 = time.perf_counter()
                    evals.append({**run_common.evaluate_run(collecting, config, selector=selector,
                                                            step=i),
                                  "interactions": int(interactions)})
                    row["time/eval"] = time.perf_counter() - t0
                    row["eval/success"] = evals[-1]["success"]
                for k in ("value", "sft", "eval"):
                    wall[k] += row.get(f"time/{k}", 0.0)
                history.append(row)
                run_common.log_row(logger, row, i)
                bar.set_postfix(success=f"{row['train/success']:.2f}",
                                positive=f"{row['data/positive']:.2f}",
                                eval=f"{evals[-1]['success']:.2f}")
                if out is not None:
                    dump = dataset.save(out / f"dataset-{i:04d}")
                    run.save(iteration=i, phase="done", dataset_dir=dump, actor=actor,
                             value=value, value_optim=value_optim, history=history,
                             evals=evals, wall=wall, interactions=interactions, config=config,
                             selector_trainer=selector_trainer, pending_row=None)
    finally:
        run_common.close_collection(collector, watchdog, planner, plan)
    result = RecapResult(history, evals, config, wall, dataset=dataset, value=value)
    if out is not None:
        atomic_write_json(out / "result.json", result.to_dict())
    return result


def _label_phase(value, value_optim, dataset: RecapDataset, config: RecapConfig, i: int,
                 row: dict):
    """Fits the value on the whole dataset and labels every row with ``I``."""
    t0 = time.perf_counter()
    data = dataset.data()
    row.update(fit_value(value, value_optim, data, steps=config.value_steps,
                         batch_size=config.value_batch_size,
                         seed=step_seed(config.seed, 2 * i)))
    advantage = data["success_to_go"] - predict_value(value, data)
    indicator, thresholds = advantage_labels(
        advantage, data["task_id"], threshold=config.advantage_threshold,
        positive_fraction=config.positive_fraction)
    dataset.set_labels(advantage, indicator)
    row["data/rows"] = int(data.batch_size[0])
    row["data/positive"] = float(indicator.float().mean())
    row["data/mean_threshold"] = float(sum(thresholds.values()) / len(thresholds))
    row["time/value"] = time.perf_counter() - t0
    return data, indicator


def _sft_phase(actor, data, indicator, config: RecapConfig, i: int, out: Path | None,
               instructions, row: dict) -> None:
    """SFT on every row, conditioned on ``I`` (a share of the rows dropped)."""
    t0 = time.perf_counter()
    if config.update_policy and config.sft_steps > 0:
        samples = recap_samples(data, indicator, dropout=config.indicator_dropout,
                                seed=step_seed(config.seed, 2 * i + 1),
                                instructions=instructions)
        actor.set_advantage("input")
        try:
            sft = warmup(actor, samples, steps=config.sft_steps,
                         batch_size=config.sft_batch_size, lr=config.lr,
                         lr_schedule="cosine", lr_floor=config.lr_floor,
                         max_grad_norm=config.max_grad_norm,
                         seed=step_seed(config.seed, 2 * i + 1),
                         checkpoint=None if out is None else out / f"sft-{i:04d}.pt",
                         checkpoint_every=config.sft_checkpoint_every,
                         log_every=max(config.sft_steps // 4, 1), progress=False,
                         device=config.torch_device)
        finally:
            actor.set_advantage(1)
        if sft.history:
            row["sft/loss_bc"] = sft.history[-1]["loss_bc"]
    row["time/sft"] = time.perf_counter() - t0


def recap_config(config: GRPOConfig, **overrides) -> RecapConfig:
    """A :class:`RecapConfig` with ``config``'s shared fields (e.g. a benchmark's GRPO run).

    Example:
        >>> recap_config(GRPOConfig(seed=3, group_size=4), steps=2).seed
        3
    """
    shared = {f.name: getattr(config, f.name) for f in dataclasses.fields(GRPOConfig)
              if f.name not in ("steps", "lr")}
    # the selector's schedule counts iterations in RECAP: RecapConfig's own
    shared["selector"] = dataclasses.replace(config.selector,
                                             every=RecapConfig().selector.every)
    return RecapConfig(**{**shared, **overrides})
