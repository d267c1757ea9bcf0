"""Selector warm-up: cross-entropy from each demo's initial observation to its token.

Before REINFORCE, the token selector is fitted to the demos: demo ``i`` started from
``s0_i`` and behaved like cluster ``k_i`` of its task, so the selector learns ``s0 -> k``
(the demos' own choice of behaviour). :func:`selector_samples` builds the pairs from a
:class:`~torchrl_extoken.envs.dataset.DemoDataset` and its
:class:`~torchrl_extoken.tokens.TokenBook`; :func:`warmup_selector` fits them and
reports the label accuracy on the training demos and on held-out demos, against chance
(``1/K``) and against always answering the task's most frequent token.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.vla.schema import INSTRUCTION_KEY, STATE_KEY

from ..validation import MissingKeyError, check_fraction, check_int, num_tokens_of

__all__ = ["SelectorWarmupResult", "selector_samples", "warmup_selector"]


def selector_samples(
    demos,
    book,
    *,
    state_key: NestedKey = STATE_KEY,
    task_key: NestedKey = "task_id",
    token_key: NestedKey = "exploration_token",
    instruction_key: NestedKey | None = INSTRUCTION_KEY,
    instructions: Sequence[str] | None = None,
) -> TensorDict:
    """One (initial observation, token) sample per demo the book labels.

    Args:
        demos: a :class:`~torchrl_extoken.envs.dataset.DemoDataset` (or its TensorDict,
            batch ``[D]``, with ``("steps", "observation", "state")`` and ``"task_id"``).
        book: the :class:`~torchrl_extoken.tokens.TokenBook` fitted on ``demos`` (its
            ``demo_index`` rows and ``labels``).

    Keyword Args:
        state_key, task_key, token_key (NestedKey): where the samples hold the initial
            state ``[M, S]``, the task id ``[M, 1]`` and the token ``[M, 1]``.
        instruction_key (NestedKey, optional): where the instruction strings go;
            ``None`` writes none.
        instructions (sequence of str, optional): instruction per task id; read from
            ``demos.meta["instructions"]`` by default.

    Returns:
        a TensorDict, batch ``[M]`` (``M = len(book.labels)``), plus ``"demo_index"``
        ``[M]``.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=4, tasks=[0], progress=False)
        >>> data = selector_samples(ds, fit_tokens(ds, K=2, seed=0))
        >>> data["observation", "state"].shape, data["exploration_token"].shape
        (torch.Size([4, 31]), torch.Size([4, 1]))
    """
    td = getattr(demos, "td", demos)
    if not isinstance(td, TensorDictBase) or td.batch_dims != 1:
        raise TypeError(f"selector_samples expects a DemoDataset or a demo TensorDict with "
                        f"batch [D], got {type(demos).__name__}.")
    for key in (("steps", "observation", "state"), "task_id"):
        if td.get(key, None) is None:
            raise MissingKeyError(
                f"The demo TensorDict has no {key!r} entry (see docs/CONTRACTS.md); present "
                f"keys: {sorted(str(k) for k in td.keys(True, True))}."
            )
    rows = torch.as_tensor(book.demo_index).long()
    if rows.numel() and int(rows.max()) >= td.batch_size[0]:
        raise ValueError(f"The book labels demo rows up to {int(rows.max())} but the demos "
                         f"hold {td.batch_size[0]}: was it fitted on these demos?")
    task = td["task_id"][rows].long().reshape(-1, 1)
    out = TensorDict(
        {
            state_key: td["steps", "observation", "state"][rows, 0].float(),
            task_key: task,
            token_key: torch.as_tensor(book.labels).long().reshape(-1, 1),
            "demo_index": rows.clone(),
        },
        batch_size=[rows.numel()],
    )
    if instructions is None and hasattr(demos, "meta"):
        instructions = demos.meta.get("instructions")
    if instruction_key is not None and instructions is not None:
        out.set(instruction_key, NonTensorStack(*[instructions[int(t)] for t in task.flatten()]))
    return out


@dataclass
class SelectorWarmupResult:
    """What :func:`warmup_selector` measured.

    Attributes:
        history (list of dict): ``{"step", "loss", "accuracy"}`` per step (batch values).
        train_accuracy (float): argmax-token accuracy on the training demos.
        held_out_accuracy (float or None): the same on the held-out demos (``None``
            when none were held out).
        chance (float): the accuracy of a uniform guess, ``1/K`` averaged over the
            tasks' token counts.
        majority (float or None): the held-out accuracy of always answering each task's
            most frequent training token (``None`` without held-out demos).
        num_train (int), num_held_out (int): demos in each part.
        held_out_index (torch.Tensor): the demo rows held out.

    Example:
        >>> SelectorWarmupResult([], 1.0, None, 0.5, None, 4, 0).chance
        0.5
    """

    history: list[dict]
    train_accuracy: float
    held_out_accuracy: float | None
    chance: float
    majority: float | None
    num_train: int
    num_held_out: int
    held_out_index: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))

    def summary(self) -> str:
        """One line: accuracies against chance."""
        held = "n/a" if self.held_out_accuracy is None else f"{self.held_out_accuracy:.2f}"
        maj = "n/a" if self.majority is None else f"{self.majority:.2f}"
        return (f"selector warm-up: train acc {self.train_accuracy:.2f} ({self.num_train} demos), "
                f"held-out acc {held} ({self.num_held_out} demos), majority {maj}, "
                f"chance {self.chance:.2f}")


def _accuracy(selector, data: TensorDictBase, token_key: NestedKey) -> float:
    with torch.no_grad():
        logits = selector.net(data.copy()).get(selector.logits_key)
    return float((logits.argmax(-1) == data[token_key].reshape(-1)).float().mean())


def _split(task: torch.Tensor, held_out: float, gen: torch.Generator) -> tuple[torch.Tensor,
                                                                              torch.Tensor]:
    """Per-task random split, so every task keeps training demos."""
    train, test = [], []
    for t in task.unique().tolist():
        rows = torch.nonzero(task == t).flatten()
        rows = rows[torch.randperm(rows.numel(), generator=gen)]
        n_test = min(int(round(held_out * rows.numel())), rows.numel() - 1)
        test.append(rows[:n_test])
        train.append(rows[n_test:])
    return torch.cat(train).sort().values, torch.cat(test).sort().values


def _mean_log_prob(logits: torch.Tensor) -> torch.Tensor:
    """Mean over rows of the mean log-probability of the tokens each row has.

    A selector with a ``token_mask`` gives the tokens a task lacks a log-probability of
    ``-inf``; label smoothing spreads its mass over the tokens that exist only.
    """
    allowed = torch.isfinite(logits)
    if bool(allowed.all()):
        return logits.mean()
    per_row = logits.masked_fill(~allowed, 0.0).sum(-1) / allowed.sum(-1)
    return per_row.mean()


def warmup_selector(
    selector,
    demos,
    book,
    *,
    steps: int = 300,
    lr: float = 3e-3,
    batch_size: int = 64,
    seed: int = 0,
    held_out: float = 0.25,
    weight_decay: float = 0.0,
    label_smoothing: float = 0.0,
    token_key: NestedKey = "exploration_token",
) -> SelectorWarmupResult:
    """Fits the token selector to the demos' tokens by cross-entropy.

    The loss is the NLL of each demo's token under the selector's (tempered)
    distribution, ``-log pi(k_i | s0_i)``, i.e. the cross-entropy of
    ``logits / temperature``. A seeded, per-task fraction ``held_out`` of the demos is
    kept out of training to measure how well the choice generalises to new initial
    states.

    Args:
        selector (TokenSelector): the selector; its inputs must be in the samples
            (state, ``"task_id"`` and/or the instruction, see :func:`selector_samples`).
        demos: the :class:`~torchrl_extoken.envs.dataset.DemoDataset`.
        book: its :class:`~torchrl_extoken.tokens.TokenBook`; ``book.K`` must equal the
            selector's ``K``.

    Keyword Args:
        steps (int): optimiser steps. Defaults to ``300``.
        lr (float): Adam learning rate. Defaults to ``3e-3``.
        batch_size (int): demos per step (with replacement). Defaults to ``64``.
        seed (int): seeds the split and the batches. Defaults to ``0``.
        held_out (float): fraction of each task's demos held out, in ``[0, 1)``.
            Defaults to ``0.25``.
        weight_decay (float): AdamW weight decay. Defaults to ``0.0``.
        label_smoothing (float): in ``[0, 1)``: the target puts ``1 - eps`` on the demo's
            token and spreads ``eps`` evenly over all ``K`` (over the tokens of the demo's
            task, for a selector built with a ``token_mask``). One-hot targets make a
            selector too sure of itself for REINFORCE to try other tokens; smoothing keeps
            it exploring.
            Defaults to ``0.0``.
        token_key (NestedKey): the selector's token key. Defaults to
            ``"exploration_token"``.

    Returns:
        a :class:`SelectorWarmupResult`.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.modules import TokenSelector
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
        >>> book = fit_tokens(ds, K=2, seed=0)
        >>> sel = TokenSelector(num_tokens=2, instruction="task_id", num_tasks=1, seed=0)
        >>> res = warmup_selector(sel, ds, book, steps=20, held_out=0.0)
        >>> res.num_train, res.held_out_accuracy
        (6, None)
    """
    steps = check_int("steps", steps, low=0)
    batch_size = check_int("batch_size", batch_size)
    check_fraction("held_out", held_out)
    k_book, k_sel = num_tokens_of(book), num_tokens_of(selector)
    if k_book != k_sel:
        raise ValueError(f"The book has K={k_book} tokens per task but the selector picks among "
                         f"K={k_sel}; build the selector with num_tokens=book.")
    eps = check_fraction("label_smoothing", label_smoothing)
    data = selector_samples(demos, book, token_key=token_key)
    gen = torch.Generator().manual_seed(int(seed))
    task = data["task_id"].reshape(-1)
    train_rows, test_rows = _split(task, float(held_out), gen)
    train, test = data[train_rows], data[test_rows]

    params = [p for p in selector.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    history = []
    selector.train()
    for step in range(steps):
        idx = torch.randint(train.batch_size[0], (batch_size,), generator=gen)
        batch = train[idx]
        dist = selector.get_dist(batch.copy())
        target = batch[token_key].reshape(-1, 1)
        loss = -dist.log_prob(target).mean()
        if eps > 0:
            # smoothed cross-entropy: (1 - eps) * NLL(label) + eps * mean_k NLL(k)
            # (dist.logits are the tempered, normalised log-probabilities)
            loss = (1 - eps) * loss - eps * _mean_log_prob(dist.logits)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        with torch.no_grad():
            acc = (dist.mode.reshape(-1) == target.reshape(-1)).float().mean()
        history.append({"step": step, "loss": loss.item(), "accuracy": acc.item()})
    selector.eval()

    counts = {t: book.num_tokens(t) for t in book.tasks}
    chance = float(sum(1.0 / counts[int(t)] for t in task.tolist()) / max(task.numel(), 1))
    held_acc = majority = None
    if test.batch_size[0]:
        held_acc = _accuracy(selector, test, token_key)
        hits = 0
        for t in test["task_id"].reshape(-1).unique().tolist():
            train_t = train[token_key][train["task_id"].reshape(-1) == t].reshape(-1)
            test_t = test[token_key][test["task_id"].reshape(-1) == t].reshape(-1)
            hits += int((test_t == train_t.mode().values).sum())
        majority = hits / test.batch_size[0]
    return SelectorWarmupResult(
        history=history,
        train_accuracy=_accuracy(selector, train, token_key),
        held_out_accuracy=held_acc,
        chance=chance,
        majority=majority,
        num_train=int(train.batch_size[0]),
        num_held_out=int(test.batch_size[0]),
        held_out_index=data["demo_index"][test_rows],
    )
