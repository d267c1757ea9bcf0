"""Warm-up SFT: behaviour cloning of demo action chunks, token-conditioned or not.

:func:`chunk_dataset` turns demo trajectories into (observation at ``t``, chunk
``t .. t+H-1``) pairs, with each demo's exploration token; :func:`warmup` fits a policy
to them with :class:`~torchrl_extoken.objectives.TokenBCLoss`. The baseline's
unconditioned SFT uses the very same pairs (it ignores the token entry).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla.schema import ACTION_IS_PAD_KEY, ACTION_KEY, INSTRUCTION_KEY

from ..arguments import check_arguments, choice, count, flag, number, optional
from ..checkpoint import load_checkpoint, save_checkpoint
from ..objectives.bc import TokenBCLoss
from ..progress import progress_bar
from ..validation import MissingKeyError, TokenPolicy, check_index, check_int, check_one_of
from .device import resolve_device, to_learner
from .run_inputs import tensordict_digest

__all__ = ["LR_SCHEDULES", "WarmupResult", "chunk_dataset", "lr_at", "warmup"]


def chunk_dataset(
    dataset,
    chunk_size: int,
    tokens: torch.Tensor | None = None,
    demo_indices: Sequence[int] | torch.Tensor | None = None,
    *,
    successful_only: bool = True,
    instructions: Sequence[str] | None = None,
    include_image: bool = True,
    token_key: NestedKey = "exploration_token",
) -> TensorDict:
    """Builds behaviour-cloning samples from demo trajectories.

    For every kept demo and every step ``t < length``, a sample holds the observation at
    ``t`` and the action chunk ``t .. t+H-1``. Chunk steps past the demo's last action
    repeat that action and are flagged in ``"action_is_pad"``, so that a loss can mask
    them (:class:`~torchrl_extoken.objectives.TokenBCLoss` does) or train on the repeat.

    Args:
        dataset: a :class:`~torchrl_extoken.envs.dataset.DemoDataset`, or its TensorDict
            (batch ``[D]``, layout in docs/CONTRACTS.md).
        chunk_size (int): ``H``.
        tokens (torch.Tensor or TokenBook, optional): int64 ``[D]``, the exploration token
            of every demo of ``dataset`` (indexed by demo). A TokenBook-like object (with
            ``labels`` and ``demo_index``) is read as such. ``None`` for the baseline: no
            token entry is written.
        demo_indices (sequence of int, optional): the demos to use (the warm-up subset).
            Defaults to all.

    Keyword Args:
        successful_only (bool): drop demos whose ``"success"`` is ``False``. Defaults to
            ``True``: a failed demo teaches the failure.
        instructions (sequence of str, optional): instruction per task id; read from
            ``dataset.meta["instructions"]`` when ``dataset`` is a DemoDataset. Without
            either, no instruction entry is written.
        include_image (bool): copy ``("observation", "image")`` when the demos have it.
            Defaults to ``True``.
        token_key (NestedKey): where the token goes. Defaults to ``"exploration_token"``.

    Returns:
        a TensorDict, batch ``[M]``: ``("observation", "state")`` ``[M, S]`` (and
        ``"image"``), ``"action"`` ``[M, H, A]``, ``"action_is_pad"`` bool ``[M, H]``,
        ``"task_id"`` ``[M, 1]``, ``"language_instruction"``, ``token_key`` ``[M, 1]``
        (when ``tokens`` is given), and ``"demo_index"``/``"t"`` ``[M]`` for provenance.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> D, T = 2, 6
        >>> demos = TensorDict({
        ...     "task_id": torch.zeros(D, dtype=torch.long),
        ...     "length": torch.tensor([5, 3]),
        ...     "success": torch.ones(D, dtype=torch.bool),
        ...     "steps": TensorDict({
        ...         ("observation", "state"): torch.zeros(D, T, 31),
        ...         "action": torch.zeros(D, T, 4),
        ...         "mask": torch.ones(D, T, dtype=torch.bool),
        ...     }, [D, T]),
        ... }, [D])
        >>> data = chunk_dataset(demos, 4, tokens=torch.tensor([1, 0]))
        >>> data.batch_size, data["action"].shape, data["exploration_token"].shape
        (torch.Size([8]), torch.Size([8, 4, 4]), torch.Size([8, 1]))
    """
    td = getattr(dataset, "td", dataset)
    if not isinstance(td, TensorDictBase) or td.batch_dims != 1:
        raise TypeError(
            "chunk_dataset expects a DemoDataset or a demo TensorDict with batch [D], got "
            f"{type(dataset).__name__}."
        )
    chunk_size = check_int("chunk_size", chunk_size)
    for key in ("length", "task_id", ("steps", "action"), ("steps", "observation", "state")):
        if td.get(key, None) is None:
            raise MissingKeyError(
                f"The demo TensorDict has no {key!r} entry (see docs/CONTRACTS.md, demo "
                f"dataset); present keys: {sorted(str(k) for k in td.keys(True, True))}."
            )
    num_demos = td.batch_size[0]
    if instructions is None and hasattr(dataset, "meta"):
        instructions = dataset.meta.get("instructions")

    if demo_indices is None:
        demos = torch.arange(num_demos)
    else:
        demos = check_index(torch.as_tensor(demo_indices).reshape(-1), num_demos,
                            what="demo_indices", hint=f" (the dataset has {num_demos} demos)")
    if tokens is not None and hasattr(tokens, "labels") and hasattr(tokens, "demo_index"):
        # a TokenBook: labels of the demos it was fitted on, -1 (no token) elsewhere
        book = tokens
        tokens = torch.full((num_demos,), -1, dtype=torch.long)
        tokens[torch.as_tensor(book.demo_index).long()] = torch.as_tensor(book.labels).long()
    if tokens is not None:
        tokens = torch.as_tensor(tokens).reshape(-1)
        if tokens.shape[0] != num_demos:
            raise ValueError(
                f"tokens must hold one token per demo of the dataset ({num_demos}), "
                f"got {tokens.shape[0]}."
            )
        # -1 marks demos without a token, so only the selected ones must have one; the
        # upper bound is the policy's K, which warmup() checks
        check_index(tokens[demos], None, what="tokens of the selected demos")
        tokens = tokens.long()
    if successful_only and td.get("success", None) is not None:
        demos = demos[td["success"][demos].to(torch.bool)]
    if demos.numel() == 0:
        raise ValueError("No demos left to build samples from (check demo_indices / success).")

    length = td["length"][demos].long()
    steps = td["steps"][demos]
    t_max = steps.batch_size[1]
    if (length < 1).any() or (length > t_max).any():
        raise ValueError(f"demo lengths must lie in [1, {t_max}], got {length.tolist()}.")
    t = torch.arange(t_max)
    keep = t[None, :] < length[:, None]  # [n, T]: one sample per action taken
    d_idx, t_idx = keep.nonzero(as_tuple=True)
    k = torch.arange(chunk_size)
    raw = t_idx[:, None] + k[None, :]  # [M, H]
    last = (length[d_idx] - 1)[:, None]
    src = torch.minimum(raw, last)
    actions = steps["action"]
    chunk = actions[d_idx[:, None], src]  # [M, H, A]
    out = {
        ("observation", "state"): steps["observation", "state"][d_idx, t_idx].float(),
        ACTION_KEY: chunk.float(),
        ACTION_IS_PAD_KEY: raw > last,
        "task_id": td["task_id"][demos][d_idx].long().unsqueeze(-1),
        "demo_index": demos[d_idx],
        "t": t_idx,
    }
    image = steps.get(("observation", "image"), None) if include_image else None
    if image is not None:
        out[("observation", "image")] = image[d_idx, t_idx]
    if tokens is not None:
        out[token_key] = tokens[demos][d_idx].unsqueeze(-1)
    data = TensorDict(out, batch_size=[d_idx.shape[0]])
    if instructions is not None:
        task = data["task_id"].squeeze(-1).tolist()
        data.set(INSTRUCTION_KEY, NonTensorStack(*[instructions[i] for i in task]))
    return data


@dataclass
class WarmupResult:
    """What :func:`warmup` returns.

    Attributes:
        steps (int): optimisation steps done in total (resumed ones included).
        history (list of dict): per logged step: ``step`` and the loss outputs.
        val_history (list of dict): with ``val_data``: ``{"step", "val_loss_bc"}`` per
            validation.
        best_step (int, optional): with ``val_data``: the step whose weights were kept
            (lowest held-out loss).
        stopped_early (bool): whether early stopping ended the run before ``steps``.
    """

    steps: int
    history: list[dict] = field(default_factory=list)
    val_history: list[dict] = field(default_factory=list)
    best_step: int | None = None
    stopped_early: bool = False

    def losses(self) -> list[float]:
        """``loss_bc`` at every logged step."""
        return [h["loss_bc"] for h in self.history]


#: the learning-rate schedules :func:`warmup` accepts
LR_SCHEDULES = ("constant", "cosine")
#: the rules of :func:`warmup`'s scalar arguments
WARMUP_ARGUMENTS = {
    "steps": count(0), "batch_size": count(1), "lr": number(0, low_open=True),
    "lr_floor": number(0, 1), "weight_decay": number(0),
    "max_grad_norm": optional(number(0, low_open=True)), "seed": count(None),
    "checkpoint_every": count(1), "resume": flag(), "log_every": count(1),
    "progress": choice(True, False, "lines"), "val_every": count(1),
    "patience": optional(count(1)),
}


def lr_at(step: int, steps: int, lr: float, schedule: str = "constant",
          floor: float = 0.0) -> float:
    """The warm-up's learning rate at ``step`` (0-based) of ``steps``.

    ``"cosine"`` decays from ``lr`` at step 0 towards zero at ``steps`` along a half
    cosine. It is not the default: a warm-up still far from converged gains from a rate
    that stays up.

    Args:
        step (int): the optimisation step.
        steps (int): the run's total steps.
        lr (float): the peak (initial) rate.
        schedule (str): one of :data:`LR_SCHEDULES`.
        floor (float): ``"cosine"`` decays to ``floor * lr`` instead of zero (RECAP's
            iterations decay to 0.1 of the peak). Defaults to ``0.0``.

    Example:
        >>> lr_at(0, 100, 1e-3, "cosine"), lr_at(50, 100, 1e-3, "cosine"), lr_at(50, 100, 1e-3)
        (0.001, 0.0005, 0.001)
        >>> round(lr_at(100, 100, 1e-3, "cosine", floor=0.1), 6)
        0.0001
    """
    check_one_of("schedule", schedule, LR_SCHEDULES)
    if not 0.0 <= float(floor) <= 1.0:
        raise ValueError(f"floor must be in [0, 1] (a fraction of the peak rate), got {floor}.")
    if schedule == "constant" or steps <= 0:
        return float(lr)
    decay = 0.5 * (1.0 + math.cos(math.pi * min(step, steps) / steps))
    if floor == 0.0:
        return float(lr) * decay  # the same floats as before the floor existed
    return float(lr) * (float(floor) + (1.0 - float(floor)) * decay)


def _batch_indices(step: int, n: int, batch_size: int, seed: int) -> torch.Tensor:
    # the order is a pure function of (seed, step): a resumed run sees the very batches
    # an uninterrupted one would, with no sampler state to checkpoint
    per_epoch = max(n // batch_size, 1)
    epoch, pos = divmod(step, per_epoch)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=gen)
    return perm[pos * batch_size : (pos + 1) * batch_size]


def _check_tokens(policy, data: TensorDictBase) -> None:
    """Raises unless a token-conditioned policy's samples hold valid tokens."""
    if not (isinstance(policy, TokenPolicy) and policy.use_token):
        return
    key = policy.token_key
    if data.get(key, None) is None:
        raise MissingKeyError(
            f"The policy is token-conditioned (num_tokens={policy.num_tokens}) but the "
            f"samples have no {key!r} entry: pass tokens= to chunk_dataset, or train the "
            "use_token=False baseline."
        )
    check_index(data.get(key), policy.num_tokens, what=f"The samples' tokens at {key!r}",
                hint=" (the policy's num_tokens)")


def _resume(checkpoint, run: dict, policy: nn.Module, optim) -> tuple[int, list[dict]]:
    """Restores a warm-up checkpoint of the same run; returns ``(step, history)``."""
    ckpt = load_checkpoint(checkpoint, restore_rng=False)
    # a checkpoint without the schedule entries trained at a constant rate
    constant = {"lr_schedule": "constant", "schedule_steps": None, "lr_floor": 0.0,
                # one written before the samples were fingerprinted: checked on their count
                "data_sha256": run["data_sha256"]}
    saved = {k: ckpt.extra.get(k, constant.get(k)) for k in run}
    if saved != run:
        diff = [k for k in run if saved[k] != run[k]]
        raise ValueError(
            f"The checkpoint at {str(checkpoint)!r} was made with seed={saved['seed']}, "
            f"batch_size={saved['batch_size']}, {saved['num_samples']} samples, "
            f"lr_schedule={saved['lr_schedule']!r} (schedule_steps={saved['schedule_steps']}); "
            f"this call has seed={run['seed']}, batch_size={run['batch_size']}, "
            f"{run['num_samples']} samples, lr_schedule={run['lr_schedule']!r} "
            f"(schedule_steps={run['schedule_steps']}). "
            + (f"The samples differ (sha256 {saved['data_sha256']} in the checkpoint, "
               f"{run['data_sha256']} now). " if "data_sha256" in diff else "")
            + f"Resuming would change {', '.join(diff)}: pass the same arguments, or "
            "resume=False to start over."
        )
    ckpt.restore(modules={"policy": policy}, optimizers={"optimizer": optim})
    return ckpt.step, list(ckpt.extra["history"])


class _BestWeights:
    """The held-out loss of each validation, and the weights with the lowest one."""

    def __init__(self, policy: nn.Module, loss_fn, val_data, patience: int | None) -> None:
        self.policy, self.loss_fn, self.val_data, self.patience = policy, loss_fn, val_data, patience
        self.loss, self.step, self.state, self.bad = math.inf, None, None, 0
        self.history: list[dict] = []

    def validate(self, step: int) -> bool:
        """Measures the held-out loss; True when early stopping says stop."""
        with torch.no_grad():
            loss = float(self.loss_fn(self.val_data.clone())["loss_bc"])
        self.history.append({"step": step, "val_loss_bc": loss})
        if loss < self.loss:
            self.loss, self.step, self.bad = loss, step, 0
            self.state = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
        else:
            self.bad += 1
        return self.patience is not None and self.bad >= self.patience


def warmup(
    policy: nn.Module,
    data: TensorDictBase,
    *,
    steps: int = 2000,
    batch_size: int = 128,
    lr: float = 3e-4,
    lr_schedule: str = "constant",
    lr_floor: float = 0.0,
    weight_decay: float = 0.0,
    max_grad_norm: float | None = 1.0,
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 500,
    resume: bool = True,
    log_every: int = 10,
    progress: bool = True,
    loss_module: TokenBCLoss | None = None,
    val_data: TensorDictBase | None = None,
    val_every: int = 100,
    patience: int | None = None,
    device: str | torch.device = "cpu",
) -> WarmupResult:
    """Behaviour-clones ``policy`` on chunk samples (the warm-up SFT).

    AdamW on :class:`~torchrl_extoken.objectives.TokenBCLoss`, shuffled minibatches drawn
    without replacement epoch by epoch. The minibatch order depends on ``seed`` only, and
    the policy's own initialisation on its ``seed``: the same seeds give the same weights,
    and a run resumed from a checkpoint ends with the weights of an uninterrupted one.

    Args:
        policy (nn.Module): an :class:`~torchrl_extoken.modules.ExTokenActor` (or any
            actor ``TokenBCLoss`` accepts). A token-conditioned policy needs the token entry
            in ``data``; the baseline ignores it.
        data (TensorDictBase): samples from :func:`chunk_dataset`, batch ``[M]``.

    Keyword Args:
        steps (int): total optimisation steps. Defaults to ``2000``.
        batch_size (int): minibatch size. Defaults to ``128``.
        lr (float): learning rate. Defaults to ``3e-4``.
        lr_schedule (str): ``"constant"`` (default) or ``"cosine"``: the rate decays from
            ``lr`` to zero over ``steps`` along a half cosine (:func:`lr_at`). The rate is
            a function of the step alone, so a resumed run follows the same schedule.
        lr_floor (float): ``"cosine"`` decays to ``lr_floor * lr`` (:func:`lr_at`).
            Defaults to ``0.0``.
        weight_decay (float): AdamW weight decay. Defaults to ``0.0``.
        max_grad_norm (float, optional): gradient-norm clip; ``None`` disables it.
            Defaults to ``1.0``.
        seed (int): seeds the minibatch order. Defaults to ``0``.
        checkpoint (path, optional): checkpoint file
            (:func:`~torchrl_extoken.checkpoint.save_checkpoint`: the policy as
            ``"policy"``, the optimiser as ``"optimizer"``, the RNG states, and ``seed``,
            ``batch_size``, ``num_samples``, ``history`` in ``extra``), written atomically
            every ``checkpoint_every`` steps and at the end.
        checkpoint_every (int): steps between checkpoints. Defaults to ``500``.
        resume (bool): continue from ``checkpoint`` when the file exists. Defaults to
            ``True``.
        log_every (int): steps between entries of the returned history. Defaults to ``10``.
        progress (bool or str): a bar at a terminal, log lines elsewhere, ``"lines"``
            or ``False`` (:func:`~torchrl_extoken.progress.progress_bar`). Defaults to ``True``.
        loss_module (TokenBCLoss, optional): a configured loss (e.g. other keys); built
            from ``policy`` when omitted.
        val_data (TensorDictBase, optional): held-out samples (e.g. from demos not in
            ``data``). Their BC loss is measured every ``val_every`` steps and at the end;
            the weights with the lowest one are restored at the end (``best_step``).
        val_every (int): steps between validations. Defaults to ``100``.
        patience (int, optional): with ``val_data``, stop after this many validations
            without improvement (early stopping); ``None`` trains all ``steps``.
        device (str or torch.device): where the policy, its loss and its optimiser train:
            ``"cpu"`` (default), ``"cuda"``, ``"cuda:N"`` or ``"auto"``
            (:func:`~torchrl_extoken.training.device.resolve_device`). The samples move
            there a minibatch at a time; the policy is left on it.

    Returns:
        a :class:`WarmupResult`.

    Examples:
        >>> from torchrl_extoken.envs import generate_demos  # doctest: +SKIP
        >>> from torchrl_extoken.modules import ExTokenActor  # doctest: +SKIP
        >>> demos = generate_demos("spatial", demos_per_task=6, progress=False)  # doctest: +SKIP
        >>> data = chunk_dataset(demos, 8, tokens=labels)  # doctest: +SKIP
        >>> actor = ExTokenActor(num_tokens=3, chunk_size=8, seed=0)  # doctest: +SKIP
        >>> result = warmup(actor, data, steps=500, checkpoint="warmup.pt")  # doctest: +SKIP
    """
    check_arguments(WARMUP_ARGUMENTS, steps=steps, batch_size=batch_size, lr=lr,
                    lr_floor=lr_floor, weight_decay=weight_decay,
                    max_grad_norm=max_grad_norm, seed=seed, checkpoint_every=checkpoint_every,
                    resume=resume, log_every=log_every, progress=progress, val_every=val_every,
                    patience=patience)
    check_one_of("lr_schedule", lr_schedule, LR_SCHEDULES)
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"data must be a TensorDict of chunk samples (chunk_dataset), got "
                        f"{type(data).__name__}.")
    if data.batch_dims != 1 or data.batch_size[0] == 0:
        raise ValueError(f"data must be a non-empty TensorDict with batch [M], got {data.batch_size}.")
    _check_tokens(policy, data)
    if patience is not None and val_data is None:
        raise ValueError(f"patience={patience} needs val_data (held-out samples) to stop on.")
    if val_data is not None:
        if checkpoint is not None:
            raise ValueError("Early stopping (val_data) keeps its best weights in memory and does "
                             "not resume from a checkpoint: pass checkpoint=None.")
    device = resolve_device(device)
    policy.to(device)
    loss_fn = TokenBCLoss(policy) if loss_module is None else loss_module
    if loss_module is not None:
        loss_fn.to(device)
    if val_data is not None:
        val_data = to_learner(val_data, device)
    optim = torch.optim.AdamW(loss_fn.parameters(), lr=lr, weight_decay=weight_decay)
    n = data.batch_size[0]
    batch_size = min(batch_size, n)

    start, history = 0, []
    # a decaying rate depends on the run's length, so a cosine run resumes only to the
    # same total steps; a constant one may be resumed to more steps
    run = {"seed": seed, "batch_size": batch_size, "num_samples": n, "lr_schedule": lr_schedule,
           "schedule_steps": None if lr_schedule == "constant" else steps,
           "lr_floor": float(lr_floor),
           "data_sha256": None if checkpoint is None else tensordict_digest(data)}
    if checkpoint is not None and resume and Path(checkpoint).exists():
        start, history = _resume(checkpoint, run, policy, optim)

    def _save(step: int) -> None:
        save_checkpoint(checkpoint, step=step, modules={"policy": policy},
                        optimizers={"optimizer": optim}, extra={**run, "history": history})

    best = _BestWeights(policy, loss_fn, val_data, patience)

    stopped = False
    policy.train()
    bar = progress_bar(range(start, steps), desc="warm-up SFT", progress=progress, initial=start,
               total=steps)
    for step in bar:
        batch = to_learner(data[_batch_indices(step, n, batch_size, seed)], device)
        for group in optim.param_groups:
            group["lr"] = lr_at(step, steps, lr, lr_schedule, lr_floor)
        out = loss_fn(batch)
        optim.zero_grad(set_to_none=True)
        out["loss_bc"].backward()
        if max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), max_grad_norm)
        optim.step()
        if step % log_every == 0 or step == steps - 1:
            record = {"step": step, **{k: float(v.detach()) for k, v in out.items()}}
            history.append(record)
            bar.set_postfix(loss=f"{record['loss_bc']:.3f}", acc=f"{record['bin_accuracy']:.2f}")
            if not math.isfinite(record["loss_bc"]):
                raise FloatingPointError(f"loss_bc became {record['loss_bc']} at step {step}.")
        if checkpoint is not None and (step + 1) % checkpoint_every == 0:
            _save(step + 1)
        if val_data is not None and (step + 1) % val_every == 0 and best.validate(step + 1):
            stopped = True
            break
    bar.close()
    done = step + 1 if stopped else max(steps, start)
    if val_data is not None:
        if not best.history or best.history[-1]["step"] != done:
            best.validate(done)
        policy.load_state_dict(best.state)
    policy.eval()
    if checkpoint is not None and steps > start:
        _save(steps)
    return WarmupResult(steps=done, history=history, val_history=best.history,
                        best_step=best.step, stopped_early=stopped)
