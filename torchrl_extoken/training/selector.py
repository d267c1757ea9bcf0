"""Training the token selector during RL: records from rollouts, an update every N steps.

The selector learns slower than the policy and from far fewer samples (one record per
GRPO group), so it is updated on its own schedule: :class:`SelectorTrainer` collects the
records of every RL step (:meth:`~SelectorTrainer.add_records`, built from a collected
batch by :func:`token_records`) and, every ``update_every`` RL steps, runs
:class:`~torchrl_extoken.objectives.TokenReinforceLoss` on the records gathered since the
last update, with its own optimiser and learning rate.
"""

from __future__ import annotations

import copy
import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from ..checkpoint import state_on_cpu
from ..objectives.reinforce import TokenReinforceLoss
from ..validation import check_index, check_int, num_tokens_of, require_entry
from .device import resolve_device
from .selector_config import SelectorConfig

__all__ = ["SelectorTrainer", "token_records"]


def _need(td: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
    return require_entry(td, key, what, owner="token_records", source="the batch")


def token_records(
    batch: TensorDictBase,
    *,
    in_keys=(("observation", "state"), "task_id"),
    token_key: NestedKey = "exploration_token",
    group_key: NestedKey = "group_id",
    success_key: NestedKey = ("next", "success"),
    traj_key: NestedKey = ("collector", "traj_ids"),
    reward_key: NestedKey = "reward",
) -> TensorDict:
    """Selector records from a collected batch: one per (GRPO group, token).

    Trajectories are told apart by ``traj_key``; a trajectory's success is the largest
    value of ``success_key`` over its steps, and its initial observation is its first
    step. Rollouts with the same ``group_key`` and token (a whole group with
    ``assignment="per_group"``) form one record whose reward is their mean success.

    Args:
        batch (TensorDictBase): a collected batch of steps (any batch shape, flattened),
            e.g. the ``traj_format="cat"`` batches of the GRPO collector.

    Keyword Args:
        in_keys (sequence of NestedKey): entries copied from each group's first
            trajectory's initial step: what the selector reads (and the task id for the
            baseline). Defaults to ``(("observation", "state"), "task_id")``.
        token_key, group_key, success_key, traj_key (NestedKey): the batch's entries.
        reward_key (NestedKey): where the records hold the reward. Defaults to
            ``"reward"``.

    Returns:
        a TensorDict, batch ``[R]``: ``in_keys``, ``token_key`` ``[R, 1]``,
        ``group_key`` ``[R, 1]``, ``reward_key`` ``[R, 1]`` (mean success) and
        ``"group_size"`` ``[R, 1]`` (rollouts averaged).

    Example:
        >>> batch = TensorDict({
        ...     ("observation", "state"): torch.arange(6.).reshape(6, 1),
        ...     "task_id": torch.zeros(6, 1, dtype=torch.long),
        ...     "exploration_token": torch.tensor([[2], [2], [2], [2], [0], [0]]),
        ...     "group_id": torch.tensor([[7], [7], [7], [7], [8], [8]]),
        ...     ("next", "success"): torch.tensor([[False], [True], [False], [False],
        ...                                        [False], [False]]),
        ...     ("collector", "traj_ids"): torch.tensor([0, 0, 1, 1, 2, 2]),
        ... }, [6])
        >>> rec = token_records(batch)
        >>> rec["exploration_token"].flatten().tolist(), rec["reward"].flatten().tolist()
        ([2, 0], [0.5, 0.0])
        >>> rec["observation", "state"].flatten().tolist()
        [0.0, 4.0]
    """
    flat = batch.reshape(-1)
    n = flat.batch_size[0]
    if n == 0:
        raise ValueError("token_records got an empty batch (expected collected steps).")
    traj = _need(flat, traj_key, "the trajectory ids").reshape(n).long()
    success = _need(flat, success_key, "the success flag").reshape(n).float()
    token = _need(flat, token_key, "the exploration token").reshape(n).long()
    group = _need(flat, group_key, "the GRPO group id").reshape(n).long()
    ids, inverse = traj.unique(return_inverse=True)
    m = ids.numel()
    pos = torch.arange(n)
    first = torch.full((m,), n, dtype=torch.long).scatter_reduce(0, inverse, pos, "amin")
    traj_success = torch.zeros(m).scatter_reduce(0, inverse, success, "amax", include_self=False)
    # a token must be constant within a trajectory (ExplorationTokenTransform holds it)
    if not bool((token == token[first][inverse]).all()):
        raise ValueError(f"The token at {token_key!r} changes within a trajectory; expected one "
                         "token per episode (ExplorationTokenTransform holds it fixed).")
    pairs = torch.stack([group[first], token[first]], 1)
    _, pair_of_traj = pairs.unique(dim=0, return_inverse=True)
    r = int(pair_of_traj.max()) + 1
    size = torch.zeros(r).index_add_(0, pair_of_traj, torch.ones(m))
    mean = torch.zeros(r).index_add_(0, pair_of_traj, traj_success) / size
    # each record's observation: its pair's earliest trajectory
    first_traj = torch.full((r,), n, dtype=torch.long).scatter_reduce(
        0, pair_of_traj, first, "amin")
    order = first_traj.argsort()  # records in collection order
    rows = first_traj[order]
    out = TensorDict({}, batch_size=[r])
    for key in in_keys:
        out.set(key, _need(flat, key, "a selector input")[rows])
    out.set(token_key, token[rows].reshape(r, 1))
    out.set(group_key, group[rows].reshape(r, 1))
    out.set(reward_key, mean[order].reshape(r, 1))
    out.set("group_size", size[order].reshape(r, 1).long())
    return out


class SelectorTrainer:
    """Updates a token selector by REINFORCE every ``update_every`` RL steps.

    Records are added after each RL step (:meth:`add_records`, validated on entry so
    that a bad record never waits in the queue); :meth:`step` runs the update when it is
    due, on every record gathered since the previous update, and clears them. The
    update takes ``epochs`` gradient steps of :class:`TokenReinforceLoss` (the baseline
    moves once, on the first), with its own Adam optimiser, learning rate and gradient
    clipping.

    Args:
        selector (TokenSelector): the selector to train.

    Keyword Args:
        update_every (int): RL steps between updates. Defaults to ``5``.
        lr (float): the selector's learning rate. Defaults to ``1e-3``.
        epochs (int): gradient steps per update. Defaults to ``1``.
        num_tasks (int, optional): the per-task baseline table (see
            :class:`TokenReinforceLoss`); ``None`` shares one baseline.
        baseline_decay (float): see :class:`TokenReinforceLoss`. Defaults to ``0.9``.
        entropy_coef (float): see :class:`TokenReinforceLoss`. Defaults to ``0.0``.
        baseline (str): ``"task"`` or ``"state"``, see :class:`TokenReinforceLoss`.
            Defaults to ``"task"``.
        max_grad_norm (float, optional): gradient clipping. Defaults to ``1.0``.
        best_tokens (torch.Tensor, optional): int64 ``[num_tasks]``, the best token per
            task when known (e.g. from :func:`~torchrl_extoken.recipes.argmax_mode_tokens`):
            the metrics then include ``accuracy_to_best``, the fraction of records on
            which the selector's argmax is their task's best token.
        num_tokens (int or TokenBook, optional): the records' ``K``, checked against the
            selector's.
        device (str or torch.device): where the update runs (``"cpu"``, ``"cuda"``,
            ``"cuda:N"``, ``"auto"``). Off the CPU a copy of the selector learns there
            (:attr:`learner`), and ``selector``, which draws the tokens in this process,
            gets its weights after each update. Defaults to ``"cpu"``.

    Examples:
        >>> from torchrl_extoken.modules import TokenSelector
        >>> selector = TokenSelector(num_tokens=2, instruction="task_id", num_tasks=1, seed=0)
        >>> trainer = SelectorTrainer(selector, update_every=2, num_tasks=1, lr=0.1)
        >>> records = TensorDict({
        ...     ("observation", "state"): torch.zeros(2, 31),
        ...     "task_id": torch.zeros(2, 1, dtype=torch.long),
        ...     "exploration_token": torch.tensor([[0], [1]]),
        ...     "reward": torch.tensor([[1.0], [0.0]]),
        ... }, [2])
        >>> trainer.add_records(records)
        >>> trainer.step(0) is None  # not due yet
        True
        >>> sorted(trainer.step(1))
        ['baseline', 'entropy', 'loss', 'mean_advantage', 'mean_reward', 'num_records', 'rl_step']
    """

    def __init__(
        self,
        selector,
        *,
        update_every: int = 5,
        lr: float = 1e-3,
        epochs: int = 1,
        num_tasks: int | None = None,
        baseline_decay: float = 0.9,
        entropy_coef: float = 0.0,
        baseline: str = "task",
        max_grad_norm: float | None = 1.0,
        best_tokens: torch.Tensor | None = None,
        num_tokens=None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.selector = selector
        self.device = resolve_device(device)
        # the selector draws in this process, on the CPU; off it, a copy learns on device
        self.learner = selector if self.device.type == "cpu" else \
            copy.deepcopy(selector).to(self.device)
        self.update_every = check_int("update_every", update_every)
        self.epochs = check_int("epochs", epochs)
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}.")
        self.lr = float(lr)
        self.max_grad_norm = None if max_grad_norm is None else float(max_grad_norm)
        self.loss = TokenReinforceLoss(self.learner, num_tasks=num_tasks,
                                       baseline_decay=baseline_decay,
                                       entropy_coef=entropy_coef, num_tokens=num_tokens,
                                       baseline=baseline)
        if self.learner is not selector:
            self.loss.to(self.device)
        self.best_tokens = None
        if best_tokens is not None:
            self.best_tokens = check_index(torch.as_tensor(best_tokens).reshape(-1),
                                           num_tokens_of(selector), what="best_tokens")
        self.optimizer = torch.optim.Adam(
            [p for p in self.loss.parameters() if p.requires_grad], lr=self.lr)
        self._pending: list[TensorDict] = []
        self.history: list[dict] = []

    @classmethod
    def from_config(cls, selector, config: SelectorConfig, *, num_tasks: int | None = None,
                    num_tokens=None, **kwargs) -> SelectorTrainer:
        """The trainer of a run's selector section, the selector set to its sampling.

        Sets the selector's temperature and epsilon from ``config``, then builds the
        trainer with the section's schedule, rate, epochs and baseline.

        Args:
            selector (TokenSelector): the selector to train.
            config (SelectorConfig): the run's selector section (``GRPOConfig.selector``).

        Keyword Args:
            num_tasks (int, optional), num_tokens (int or TokenBook, optional): as in the
                constructor.
            **kwargs: the constructor's other arguments (``max_grad_norm``, ``best_tokens``,
                ``device``).

        Example:
            >>> from torchrl_extoken.modules import TokenSelector
            >>> from torchrl_extoken.training.selector_config import SelectorConfig
            >>> selector = TokenSelector(num_tokens=2, instruction="task_id", num_tasks=1)
            >>> trainer = SelectorTrainer.from_config(selector, SelectorConfig(every=2),
            ...                                       num_tasks=1)
            >>> trainer.update_every, trainer.lr
            (2, 0.003)
        """
        selector.set_temperature(config.temperature)
        selector.set_epsilon(config.epsilon)
        return cls(selector, update_every=config.every, lr=config.lr, epochs=config.epochs,
                   num_tasks=num_tasks, baseline_decay=config.baseline_decay,
                   entropy_coef=config.entropy_coef, baseline=config.baseline,
                   num_tokens=num_tokens, **kwargs)

    @property
    def num_pending(self) -> int:
        """Records waiting for the next update."""
        return sum(int(r.batch_size[0]) for r in self._pending)

    def add_records(self, records: TensorDictBase) -> None:
        """Queues a record set (validated now: see :meth:`TokenReinforceLoss.check_records`)."""
        records = records.reshape(-1)
        self.loss.check_records(records)
        # the rollouts per record weigh it in the loss, whichever baseline is used
        wanted = [*self.loss.in_keys, self.loss.tensor_keys.group_size]
        keys = list(dict.fromkeys(k for k in wanted if k in records.keys(True)))
        self._pending.append(records.select(*keys).detach().cpu().clone())

    def due(self, rl_step: int) -> bool:
        """Whether :meth:`step` updates at this RL step (steps ``N-1, 2N-1, ...``)."""
        return (int(rl_step) + 1) % self.update_every == 0

    def step(self, rl_step: int) -> dict | None:
        """Runs the update when due and records are waiting; returns its metrics, else None."""
        if not self.due(rl_step) or not self._pending:
            return None
        return self.update(rl_step)

    def update(self, rl_step: int | None = None) -> dict:
        """Runs the update now on every waiting record, then clears them.

        Returns:
            ``{"rl_step", "num_records", "loss", "mean_reward", "baseline",
            "mean_advantage", "entropy"}`` (+ ``"accuracy_to_best"`` with
            ``best_tokens``), the values of the first epoch except ``loss`` (the last).
        """
        records = torch.cat(self._pending) if len(self._pending) > 1 else self._pending[0]
        records = records.to(self.loss.baseline.device)
        self.loss.check_records(records)
        metrics: dict = {"rl_step": rl_step, "num_records": int(records.batch_size[0])}
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        for epoch in range(self.epochs):
            self.loss.update_baseline = epoch == 0
            out = self.loss(records)
            total = out["loss_reinforce"] + out["loss_entropy"]
            if not torch.isfinite(total):
                raise FloatingPointError(f"The selector loss is {float(total)} at RL step "
                                         f"{rl_step}; the update is skipped.")
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if self.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            self.optimizer.step()
            if epoch == 0:
                for key in ("mean_reward", "baseline", "mean_advantage", "entropy"):
                    metrics[key] = float(out[key])
            metrics["loss"] = float(total.detach())
        self.loss.update_baseline = True
        if self.learner is not self.selector:
            TensorDict.from_module(self.selector).data.update_(
                TensorDict.from_module(self.learner).data.to("cpu"))
        if self.best_tokens is not None:
            metrics["accuracy_to_best"] = self.accuracy_to_best(records)
        self._pending = []
        self.history.append(metrics)
        return metrics

    def accuracy_to_best(self, records: TensorDictBase) -> float:
        """Fraction of ``records`` whose argmax token is their task's best token."""
        if self.best_tokens is None:
            return math.nan
        task = check_index(records.get(self.loss.tensor_keys.task_id).reshape(-1),
                           self.best_tokens.numel(), what="the records' task ids")
        with torch.no_grad():
            logits = self.learner.net(records.copy()).get(self.learner.logits_key)
        return float((logits.argmax(-1).cpu() == self.best_tokens[task.cpu()]).float().mean())

    # ------------------------------------------------------------------ checkpoint
    def state_dict(self) -> dict:
        """A snapshot (copies, not views) of the selector, optimiser, baseline, waiting
        records and history; plain tensors, lists and dicts (``torch.load(...,
        weights_only=True)`` reads it)."""
        return state_on_cpu(copy.deepcopy({
            "selector": self.learner.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "baseline": self.loss.baseline.clone(),
            "baseline_initialised": self.loss.baseline_initialised.clone(),
            "pending": [r.to_dict() for r in self._pending],
            "pending_sizes": [int(r.batch_size[0]) for r in self._pending],
            "history": list(self.history),
        }))

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`: the next update is the one the saved run would run."""
        self.learner.load_state_dict(state["selector"])
        if self.learner is not self.selector:
            self.selector.load_state_dict(state["selector"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.loss.baseline.copy_(state["baseline"])
        self.loss.baseline_initialised.copy_(state["baseline_initialised"])
        self._pending = [TensorDict(d, batch_size=[n])
                         for d, n in zip(state["pending"], state["pending_sizes"])]
        self.history = list(state["history"])
