"""The run skeleton that :func:`~torchrl_extoken.training.train_grpo` and
:func:`~torchrl_extoken.training.train_recap` share.

Both trainers run the same outer loop: configure the actor, build the selector's trainer
and the step planner, evaluate once before any update, collect a step's whole episodes
(:func:`collect_step`) under a :class:`~torchrl_extoken.training.watchdog.WorkerWatchdog`,
log a row per step, checkpoint, and close the collection. What differs, the update, lives
in each trainer's own module.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..checkpoint import load_checkpoint, save_checkpoint
from ..evaluation.rollout import evaluate, evaluate_tokens
from ..transforms import ResetPlan
from .grpo_collection import canonical_order, seed_step
from .grpo_config import GRPOConfig, config_record
from .grpo_envs import as_policy_interface
from .run_inputs import check_resume, config_changes, run_inputs
from .selector import SelectorTrainer, token_records
from .step_plan import StepPlanner
from .watchdog import COLLECT_TIMEOUT_S, WorkerWatchdog

__all__ = ["make_logger", "log_row", "evaluate_run", "oracle_due", "first_evaluation", "evaluation_due",
           "configure_actor",
           "make_selector_trainer", "selector_step", "make_planner", "worker_processes",
           "make_watchdog", "collect_step", "close_collection", "check_same_run",
           "save_run_checkpoint", "load_run_checkpoint"]


def make_logger(config: GRPOConfig, exp_name: str = "grpo"):
    """The run's TorchRL logger under ``config.out/logs`` (``config.logger``); ``None``
    without ``out``.

    Example:
        >>> make_logger(GRPOConfig()) is None
        True
    """
    if config.out is None:
        return None
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    cls = CSVLogger if config.logger == "csv" else TensorboardLogger
    return cls(exp_name=exp_name, log_dir=str(Path(config.out) / "logs"))


def evaluate_run(actor, config: GRPOConfig, *, selector=None, step: int = 0,
                 n_init_states: int | None = None, episodes: bool = False,
                 oracle: bool | None = None) -> dict:
    """The evaluation :func:`train_grpo` runs: greedy, on the eval init states, per mode.

    The policy decodes with ``config.eval_decoding``; the token comes from the mode
    (``config.tokens``): none, a uniform draw per episode, or the selector's argmax.
    With ``oracle`` (default ``config.eval_oracle``) every fixed token is evaluated too,
    on the same init states, and the row gains ``"token_success"`` (per token),
    ``"oracle"`` (best-of-K per init state: an upper bound, chosen after the outcome)
    and, with the selector, ``"selector_regret"`` (``oracle - success``).

    Args:
        actor: the policy (an :class:`~torchrl_extoken.modules.ExTokenActor` or HF policy).
        config (GRPOConfig): the run's settings (suite, tasks, tokens, seed, decoding).

    Keyword Args:
        selector (TokenSelector, optional): required with ``config.tokens="selector"``.
        step (int): the RL step the row is labelled with. Defaults to ``0``.
        n_init_states (int, optional): eval init states per task (default
            ``config.eval_init_states``; the first ones of the eval split, so a periodic
            eval's states are a subset of a larger final one's).
        episodes (bool): also return each episode's success and token
            (``"episodes"``, ``[n_tasks, n_init]`` lists) for paired comparisons.
        oracle (bool, optional): sweep every token as above; default
            :func:`oracle_due` (``config.eval_oracle``, thinned by ``eval_oracle_every``).

    Returns:
        a dict: ``step``, ``success``, ``per_task``, ``tokens`` (with the selector),
        and what the options add.

    Example:
        >>> row = evaluate_run(actor, config, n_init_states=50, episodes=True)  # doctest: +SKIP
        >>> len(row["episodes"]["success"][0])  # doctest: +SKIP
        50
    """
    n = config.eval_init_states if n_init_states is None else int(n_init_states)
    oracle = oracle_due(config, step) if oracle is None else bool(oracle)
    config.check_eval_oracle(oracle)
    previous = actor.decoding
    actor.set_distribution(decoding=config.eval_decoding)
    try:
        res = _run_eval(actor, config, n, selector)
        sweep = None
        if oracle:
            sweep = evaluate_tokens(actor, config.suite, split="eval", n_init_states=n,
                                    tasks=config.tasks, seed=config.seed, deterministic=True,
                                    progress=False, token_mask=_mask(config),
                                    num_envs=config.eval_num_envs)
    finally:
        actor.set_distribution(decoding=previous)
    row = {"step": step, "success": res.mean, "per_task": res.per_task()}
    if config.tokens == "selector":
        # the selector's argmax token per eval episode: what it learned to choose
        row["tokens"] = res.tokens.tolist()
    if episodes:
        row["episodes"] = {"success": res.success.int().tolist(), "tokens": res.tokens.tolist()}
        if sweep is not None:
            row["episodes"]["token_success"] = sweep.success.int().tolist()  # [K, tasks, init]
    if sweep is not None:
        row["token_success"] = sweep.success.float().mean((1, 2)).tolist()
        row["oracle"] = sweep.oracle().mean
        if config.tokens == "selector":
            row["selector_regret"] = row["oracle"] - row["success"]
    return row


def oracle_due(config: GRPOConfig, step: int) -> bool:
    """Whether the evaluation at ``step`` sweeps every token (``config.eval_oracle``).

    Every evaluation does, unless ``config.eval_oracle_every`` thins the sweeps out to
    its multiples; the first (step 0) and the last (``config.steps``) always do.

    Example:
        >>> config = GRPOConfig(tokens="uniform", steps=50, eval_oracle=True, eval_oracle_every=20)
        >>> [s for s in range(0, 51, 10) if oracle_due(config, s)]
        [0, 20, 40, 50]
    """
    every = config.eval_oracle_every
    return bool(config.eval_oracle) and (not every or step % every == 0 or step == config.steps)


def _mask(config: GRPOConfig):
    return None if config.token_mask is None else torch.tensor(config.token_mask)


def _run_eval(actor, config: GRPOConfig, n_init_states: int, selector=None):
    tokens = selector if config.tokens == "selector" else config.tokens
    # the uniform draw picks among each task's own tokens; a selector masks its own logits
    mask = _mask(config) if config.tokens == "uniform" else None
    return evaluate(actor, config.suite, tokens=tokens, split="eval",
                    n_init_states=n_init_states, tasks=config.tasks,
                    seed=config.seed, deterministic=True, progress=False, token_mask=mask,
                    num_envs=config.eval_num_envs)


def first_evaluation(actor, config: GRPOConfig, *, selector, evals: list, wall: dict,
                     logger) -> None:
    """The evaluation at step 0, before any update, unless ``evals`` (resumed) has it.

    Appends its row to ``evals``, adds its time to ``wall["eval"]`` and logs it.

    Example:
        >>> first_evaluation(actor, config, selector=None, evals=evals, wall=wall,
        ...                  logger=None)  # doctest: +SKIP
    """
    if evals:
        return
    t0 = time.perf_counter()
    evals.append({**evaluate_run(actor, config, selector=selector, step=0), "interactions": 0})
    wall["eval"] += time.perf_counter() - t0
    log_row(logger, {"eval/success": evals[-1]["success"]}, 0)


def evaluation_due(config: GRPOConfig, done: int) -> bool:
    """Whether the run evaluates after ``done`` steps: every ``eval_every``, and at the end.

    Example:
        >>> [evaluation_due(GRPOConfig(steps=5, eval_every=2), i) for i in range(1, 6)]
        [False, True, False, True, True]
    """
    return bool(config.eval_every and done % config.eval_every == 0) or done == config.steps


def make_watchdog(collector, env, config: GRPOConfig, hint: str) -> WorkerWatchdog:
    """The :class:`~torchrl_extoken.training.watchdog.WorkerWatchdog` of the collection's
    worker processes; ``hint`` tells the user how to go on after a worker died.

    Example:
        >>> with make_watchdog(collector, env, config, "Rerun to resume."):  # doctest: +SKIP
        ...     batch = collect_step(iterator, collector, config, 0, row)
    """
    return WorkerWatchdog(worker_processes(collector, env),
                          what=f"{config.resolved_collector} worker", hint=hint)


def save_run_checkpoint(path: Path, actor, optim, step, history, evals, wall, config,
                        selector_trainer=None, planner=None, baseline=None) -> None:
    """Writes a GRPO run's checkpoint: the policy, its optimiser, the logs and the config.

    Args:
        path: the checkpoint file.
        actor, optim: the policy and its optimiser.
        step (int): RL steps done.
        history, evals (list of dict), wall (dict): the run's rows, evaluations and times.
        config (GRPOConfig): the run (its :func:`config_record` and
            :func:`~torchrl_extoken.training.run_inputs.run_inputs`, for the resume check).
        selector_trainer, planner, baseline (optional): their states, when the run has them.

    Example:
        >>> save_run_checkpoint(out / "checkpoint.pt", actor, optim, 3, history, evals,
        ...                     wall, config)  # doctest: +SKIP
    """
    extra = {"history": history, "evals": evals, "wall": wall,
             "config": config_record(config), "inputs": run_inputs(config)}
    if baseline is not None:
        extra["value_baseline"] = baseline.state_dict()
    if selector_trainer is not None:
        extra["selector_trainer"] = selector_trainer.state_dict()
    if planner is not None:
        extra["planner"] = planner.state_dict()
    save_checkpoint(path, step=step, modules={"policy": actor}, optimizers={"optimizer": optim},
                    extra=extra)


def load_run_checkpoint(path: Path, actor, optim, config: GRPOConfig, selector_trainer=None,
                        baseline=None):
    """Restores :func:`save_run_checkpoint`'s state in place, after
    :func:`~torchrl_extoken.training.run_inputs.check_resume` (the config and the env spec
    must be the checkpoint's, unless ``config.resume="force"``).

    Returns:
        ``(step, history, evals, wall, planner_state)``.

    Example:
        >>> step, history, evals, wall, planner_state = load_run_checkpoint(
        ...     path, actor, optim, config)  # doctest: +SKIP
    """
    ckpt = load_checkpoint(path, restore_rng=False)
    check_resume(path, ckpt.extra, config)
    if baseline is not None:
        baseline.load_state_dict(ckpt.extra["value_baseline"])
    ckpt.restore(modules={"policy": actor}, optimizers={"optimizer": optim}, rng=False)
    for group in optim.param_groups:
        # checkpoints written before the optimiser's groups recorded their base rate
        group.setdefault("base_lr", config.lr)
    if selector_trainer is not None:
        selector_trainer.load_state_dict(ckpt.extra["selector_trainer"])
    return (ckpt.step, ckpt.extra["history"], ckpt.extra["evals"], ckpt.extra["wall"],
            ckpt.extra.get("planner"))


def check_same_run(path, saved: dict, config: GRPOConfig) -> None:
    """Refuses to resume from a checkpoint whose run had other settings.

    Only a run's length, its bookkeeping (``steps``, ``out``, ``resume``, ``progress``,
    ``checkpoint_every``, ``logger``) and the learner's ``device`` may change
    (:data:`~torchrl_extoken.training.run_inputs.FREE_ON_RESUME`); a field added after the
    checkpoint was written ran at its default value then. :func:`load_run_checkpoint`
    checks the run's other inputs too (:func:`~torchrl_extoken.training.run_inputs.check_resume`).

    Args:
        path: the checkpoint (for the message).
        saved (dict): the :func:`config_record` the checkpoint holds.
        config (GRPOConfig): this run's config (or a subclass's, e.g. ``RecapConfig``).

    Example:
        >>> check_same_run("ckpt.pt", config_record(GRPOConfig(seed=1)), GRPOConfig(seed=2))
        Traceback (most recent call last):
        ...
        ValueError: 'ckpt.pt' was saved by a run with other settings (['seed']: seed 1 in the checkpoint, 2 now); resume with the same config, or use another out directory.
    """
    changed = config_changes(saved, config)
    if changed:
        values = ", ".join(f"{k} {a!r} in the checkpoint, {b!r} now"
                           for k, (a, b) in changed.items())
        raise ValueError(f"{str(path)!r} was saved by a run with other settings "
                         f"({sorted(changed)}: {values}); resume with the same config, or "
                         "use another out directory.")


def make_selector_trainer(config: GRPOConfig, actor, selector) -> SelectorTrainer | None:
    """The selector's REINFORCE trainer with ``config.tokens="selector"`` (else ``None``).

    Sets the selector's sampling temperature and epsilon from the config, and checks it
    draws as many tokens as the policy reads.

    Raises:
        ValueError: for a selector without ``tokens="selector"``, or the reverse.

    Example:
        >>> make_selector_trainer(GRPOConfig(), actor, None) is None  # doctest: +SKIP
        True
    """
    if config.tokens != "selector":
        if selector is not None:
            raise ValueError(f"A selector was given but tokens={config.tokens!r}: set "
                             "tokens='selector' (mode extoken) to train it.")
        return None
    if selector is None:
        raise ValueError("tokens='selector' (mode extoken) needs selector= (a TokenSelector).")
    num_tokens = as_policy_interface(actor).num_tokens
    selector.check_num_tokens(num_tokens)
    return SelectorTrainer.from_config(selector, config.selector, num_tasks=config.env.num_tasks,
                                       num_tokens=num_tokens, device=config.device)


def make_planner(config: GRPOConfig, actor, selector):
    """The step planner and its shared reset plan (``config.plans_every_start``), else
    ``(None, None)``.

    Example:
        >>> planner, plan = make_planner(config, actor, selector)  # doctest: +SKIP
    """
    if not config.plans_every_start:
        return None, None
    iface = as_policy_interface(actor)
    instruction_key = None
    if selector is not None:
        key = selector.net.tensor_keys.instruction
        instruction_key = key if key in selector.in_keys else None
    planner = StepPlanner(config, num_tokens=iface.num_tokens, selector=selector,
                          instruction_key=instruction_key, token_mask=config.token_mask)
    # shared memory: the multi-process collectors' workers read their rows of it
    return planner, ResetPlan(config.rollouts_per_step, share=True)


def selector_step(trainer: SelectorTrainer, batch, step: int, token_key) -> dict:
    """Adds this step's (group, token, mean success) records; updates when due.

    Returns:
        the update's metrics as ``selector/*`` log entries (empty when none was due).

    Example:
        >>> row.update(selector_step(trainer, batch, step, "exploration_token"))  # doctest: +SKIP
    """
    keys = list(dict.fromkeys([*trainer.selector.in_keys, "task_id"]))
    trainer.add_records(token_records(batch, in_keys=keys, token_key=token_key))
    metrics = trainer.step(step)
    return {} if metrics is None else {f"selector/{k}": v for k, v in metrics.items()
                                       if k != "rl_step"}


def collect_step(iterator, collector, config: GRPOConfig, step: int, row: dict, *,
                 planner: StepPlanner | None = None, plan: ResetPlan | None = None,
                 watchdog: WorkerWatchdog | None = None):
    """One step's collection: the plan drawn and written, the seeds set, ``B`` episodes.

    Shared by :func:`train_grpo` and :func:`~torchrl_extoken.training.train_recap`: the
    step's (task, init state, token) plan is drawn in this process (when planned), every
    RNG is reseeded from ``(config.seed, step)``, and the batch is put in a canonical
    order, so a step's data is a pure function of the weights, the seed and the step.

    Args:
        iterator: ``iter(collector)``.
        collector: from :func:`~torchrl_extoken.training.make_grpo_collector`.
        config (GRPOConfig): the run.
        step (int): the RL step (or RECAP iteration), 0-based.
        row (dict): the step's log row; ``time/collect`` (and ``train/token_entropy``
            when planned) are written into it.

    Keyword Args:
        planner (StepPlanner, optional), plan (ResetPlan, optional): the step planner and
            its shared reset plan (``token_draw="planned"`` with tokens).
        watchdog (WorkerWatchdog, optional): bounds the collection's wait
            (:data:`~torchrl_extoken.training.watchdog.COLLECT_TIMEOUT_S`): a worker that
            never answers raises
            :class:`~torchrl_extoken.training.watchdog.CollectionTimeoutError`.

    Returns:
        the flat batch of decisions.

    Example:
        >>> batch = collect_step(iterator, collector, config, 0, row)  # doctest: +SKIP
    """
    if planner is not None:
        draw = planner.draw(step)
        plan.write(task=draw.task, init=draw.init, token=draw.token, log_prob=draw.log_prob)
        row["train/token_entropy"] = draw.entropy
    seed_step(collector, config, step)
    t0 = time.perf_counter()
    bound = contextlib.nullcontext() if watchdog is None else watchdog.deadline(
        f"step {step + 1}'s collection ({config.rollouts_per_step} episodes)",
        COLLECT_TIMEOUT_S)
    with bound, set_exploration_type(ExplorationType.RANDOM):
        batch = next(iterator)
    row["time/collect"] = time.perf_counter() - t0
    batch = batch.reshape(-1)
    if config.resolved_collector in ("multisync", "ray"):
        batch = canonical_order(batch)  # workers' arrival order varies
    return batch


def close_collection(collector, watchdog: WorkerWatchdog, planner: StepPlanner | None = None,
                     plan: ResetPlan | None = None) -> None:
    """Shuts the collector down (boundedly after a worker died) and frees the step plan.

    Example:
        >>> close_collection(collector, watchdog, planner, plan)  # doctest: +SKIP
    """
    _shutdown(collector, watchdog)
    if planner is not None:
        planner.close()
        plan.close()


def worker_processes(collector, env):
    """The worker processes of the collection, read lazily (none for one process).

    Returns:
        a callable returning the list of processes (what a
        :class:`~torchrl_extoken.training.watchdog.WorkerWatchdog` watches).

    Example:
        >>> worker_processes(collector, env)()  # doctest: +SKIP
        []
    """
    def processes():
        procs = getattr(collector, "procs", None)
        if procs is None and env is not None:
            procs = getattr(env, "_workers", None)
        return list(procs or ())
    return processes


def _shutdown(collector, watchdog: WorkerWatchdog) -> None:
    if watchdog.error is None:
        collector.shutdown()
        return
    # a worker died: the others were killed; a graceful shutdown would wait on their
    # pipes, so only give it a bounded try
    try:
        collector.shutdown(timeout=5.0)
    except Exception:  # noqa: BLE001 - the WorkerDiedError being raised says what happened
        pass
    # TorchRL's weight-sync schemes otherwise shut down in __del__ at interpreter exit,
    # where putting "stop" on their queues starts a feeder thread and hangs the exit
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        try:
            scheme.shutdown()
        except Exception:  # noqa: BLE001
            pass
        for name in ("_weight_init_queues", "_instruction_queues", "_ack_queues"):
            for queue in (getattr(scheme, name, None) or {}).values():
                queue.cancel_join_thread()


def configure_actor(actor, config: GRPOConfig) -> None:
    """Sets the actor's rollout distribution from ``config``, after checking that its
    learned noise and mean offset match the config's.

    Raises:
        TypeError: for an actor without ``set_distribution``.
        ValueError: for a learned std or a mean offset that the config does not declare.

    Example:
        >>> configure_actor(actor, GRPOConfig(temperature=1.0))  # doctest: +SKIP
    """
    # one distribution for collection and for the loss: the ratio starts at exactly 1
    if not hasattr(actor, "set_distribution"):
        raise TypeError(f"train_grpo needs an ExTokenActor-like actor with set_distribution(); "
                        f"got {type(actor).__name__}.")
    learned = bool(getattr(actor, "learned_noise", False))
    if config.noise_std_bounds is not None:
        bounds = tuple(float(b) for b in config.noise_std_bounds)
        if not learned or tuple(actor.noise_bounds) != bounds:
            raise ValueError(
                f"noise_std_bounds={bounds} learns the rollout std, but the actor "
                + ("learns it within " + str(tuple(actor.noise_bounds)) if learned
                   else "has a fixed one")
                + f": pass actor.with_learned_noise({config.noise_std}, {bounds}) (run_mode "
                "does this).")
    elif learned:
        raise ValueError(f"The actor learns its rollout std (bounds {actor.noise_bounds}), but "
                         "config.noise_std_bounds is None: set it to those bounds.")
    if bool(getattr(actor, "mean_offset", False)) != bool(config.mean_offset):
        raise ValueError(
            f"config.mean_offset={config.mean_offset} but the actor "
            + ("has" if config.mean_offset is False else "has no")
            + " mean offset: " + ("pass actor.with_mean_offset() (run_mode does this)."
                                  if config.mean_offset else "set mean_offset=True."))
    actor.set_distribution(temperature=config.temperature,
                           log_prob_level=config.log_prob_level, sampling=config.sampling,
                           noise_std=None if learned else config.noise_std,
                           noise_correlation=config.noise_correlation)


def log_row(logger, row: dict, step: int) -> None:
    """Logs every numeric entry of ``row`` (but ``"step"``) as a scalar at ``step``.

    Example:
        >>> log_row(None, {"train/success": 0.5}, 1)  # no logger: nothing happens
    """
    if logger is None:
        return
    for k, v in row.items():
        if k != "step" and isinstance(v, int | float) and v is not None:
            logger.log_scalar(k, float(v), step=step)
