"""REINFORCE for the token selector, with a running per-task baseline.

A selector record is one GRPO group seen from the selector's side: the group's initial
observation ``s0``, its task, the token the group was conditioned on and that token's
reward, the group's mean success. :class:`TokenReinforceLoss` raises the log-probability
of the tokens whose groups did better than their task's running baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey

from ..validation import check_finite, check_fraction, check_index, num_tokens_of, require_entry
from .keyed_loss import KeyedLoss

__all__ = ["TokenReinforceLoss", "BASELINES"]

#: the selector's REINFORCE baselines: the running per-task mean, or the same-state mean
BASELINES = ("task", "state")


class TokenReinforceLoss(KeyedLoss):
    """REINFORCE on selector records: ``-(reward - baseline[task]) * log pi(token | s0)``.

    **Records.** A TensorDict with batch ``[R]``, one row per (GRPO group, token):

    - the selector's inputs at the group's initial observation (``("observation",
      "state")``, ``"task_id"`` and/or ``"language_instruction"``, as the selector reads);
    - ``"exploration_token"`` ``int64 [R, 1]`` in ``[0, K)``;
    - ``"reward"`` ``[R, 1]`` (or ``[R]``): the mean success of the rollouts of that group
      that ran with that token (:func:`~torchrl_extoken.training.token_records` builds
      them from a collected batch);
    - ``"task_id"`` ``int64 [R, 1]``: which baseline a record is compared to (also read
      when the selector reads instructions as strings).

    **Baseline.** A running mean per task, kept in the buffers ``baseline`` ``[T]`` and
    ``baseline_initialised`` ``[T]`` (so it is saved with ``state_dict``). For each task
    present in a batch, with ``m`` the mean reward of its records in that batch:

    - first time: ``baseline[t] = m``, and that value is this batch's baseline (the
      advantage is the reward minus the batch's own task mean);
    - afterwards: the advantage uses the stored ``baseline[t]``, *then* the baseline is
      updated, ``baseline[t] = decay * baseline[t] + (1 - decay) * m`` (an exponential
      moving average, ``baseline_decay=0.9``).

    Set ``update_baseline=False`` (or call with the attribute off) to evaluate the loss
    without moving the baseline, e.g. for a second gradient step on the same records.

    **State baseline** (``baseline="state"``). With one token per *rollout*
    (``token_assignment="per_rollout"``) a GRPO group holds records of several tokens
    from the same initial state, and the fairest baseline is that state's own mean: a
    record's advantage is ``G / (G - 1) * (reward - mean of its group)``, the group
    mean weighted by rollouts (``"group_size"``), ``G`` the group's rollouts. Summed
    over the rollouts, that is REINFORCE with a leave-one-out baseline, which is
    unbiased. A per-task baseline instead scores a hard layout's every token as bad.
    The records need ``group_key`` and ``"group_size"``; a group of one record (one
    token per group) has advantage 0, so ``"state"`` learns nothing with
    ``token_assignment="per_group"``.

    **Weights.** The mean over records is weighted by ``"group_size"`` when present
    (the rollouts a record averages), so per-rollout records count as many rollouts as
    they hold: with one token per group every weight is ``G`` and this is the plain mean.

    **Temperature.** ``log pi`` comes from ``selector.get_dist``, the tempered
    distribution the tokens were sampled from.

    Outputs: ``loss_reinforce`` (the mean over records), ``loss_entropy``
    (``-entropy_coef * entropy``; zero when ``entropy_coef=0``) and detached diagnostics
    ``entropy``, ``mean_reward``, ``mean_advantage``, ``baseline`` (the mean baseline
    used, over records).

    **Validation**, before anything is computed: an empty record set, a missing entry
    (:class:`~torchrl_extoken.validation.MissingKeyError` naming the present keys), tokens
    outside ``[0, K)``, task ids outside the baseline table, NaN or infinite rewards (the
    rows are named) all raise ``ValueError``.

    Args:
        selector (ProbabilisticTensorDictSequential): the token selector (a
            :class:`~torchrl_extoken.modules.TokenSelector`, or any probabilistic actor
            with ``get_dist`` and an integer ``num_tokens``).

    Keyword Args:
        num_tasks (int, optional): size of the per-task baseline table. ``None`` (default)
            keeps one baseline shared by every record (the task id is then not read for
            the baseline).
        baseline_decay (float): the moving average's decay, in ``[0, 1)``. Defaults to
            ``0.9``.
        entropy_coef (float): weight of the entropy bonus. Defaults to ``0.0``.
        num_tokens (int or TokenBook, optional): the ``K`` the records come from; checked
            against the selector's.
        update_baseline (bool): update the baseline in ``forward``. Defaults to ``True``.
        baseline (str): ``"task"`` (default: the running per-task mean above) or
            ``"state"`` (the same-state group mean, see above).

    Examples:
        >>> from torchrl_extoken.modules import TokenSelector
        >>> selector = TokenSelector(num_tokens=3, instruction="task_id", num_tasks=2, seed=0)
        >>> loss = TokenReinforceLoss(selector, num_tasks=2)
        >>> records = TensorDict({
        ...     ("observation", "state"): torch.zeros(4, 31),
        ...     "task_id": torch.tensor([[0], [0], [1], [1]]),
        ...     "exploration_token": torch.tensor([[0], [1], [2], [2]]),
        ...     "reward": torch.tensor([[1.0], [0.0], [0.5], [0.25]]),
        ... }, [4])
        >>> out = loss(records)
        >>> (out["loss_reinforce"] + out["loss_entropy"]).backward()
        >>> loss.baseline.tolist()
        [0.5, 0.375]
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys of :class:`TokenReinforceLoss`.

        Attributes:
            token (NestedKey): the token of each record. Defaults to ``"exploration_token"``.
            reward (NestedKey): each record's reward. Defaults to ``"reward"``.
            task_id (NestedKey): the baseline's task id. Defaults to ``"task_id"``.
            group (NestedKey): the GRPO group of each record (``baseline="state"``).
                Defaults to ``"group_id"``.
            group_size (NestedKey): rollouts per record, the weights. Defaults to
                ``"group_size"``.
        """

        token: NestedKey = "exploration_token"
        reward: NestedKey = "reward"
        task_id: NestedKey = "task_id"
        group: NestedKey = "group_id"
        group_size: NestedKey = "group_size"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_reinforce", "loss_entropy", "entropy", "mean_reward", "mean_advantage",
                "baseline"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        selector: ProbabilisticTensorDictSequential,
        *,
        num_tasks: int | None = None,
        baseline_decay: float = 0.9,
        entropy_coef: float = 0.0,
        num_tokens=None,
        update_baseline: bool = True,
        baseline: str = "task",
    ) -> None:
        super().__init__()
        if baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {list(BASELINES)}, got {baseline!r}.")
        self.baseline_kind = baseline
        if not hasattr(selector, "get_dist"):
            raise TypeError(f"TokenReinforceLoss needs a probabilistic selector with get_dist(), "
                            f"got {type(selector).__name__}.")
        k = num_tokens_of(selector)
        if num_tokens is not None and num_tokens_of(num_tokens) != k:
            raise ValueError(
                f"The records come from K={num_tokens_of(num_tokens)} exploration tokens but "
                f"the selector picks among K={k}."
            )
        check_fraction("baseline_decay", baseline_decay)
        if float(entropy_coef) < 0:
            raise ValueError(f"entropy_coef must be >= 0, got {entropy_coef}.")
        if num_tasks is not None and (int(num_tasks) != num_tasks or num_tasks < 1):
            raise ValueError(f"num_tasks must be an integer >= 1 or None, got {num_tasks!r}.")
        self.num_tokens = int(k)
        self.num_tasks = None if num_tasks is None else int(num_tasks)
        self.baseline_decay = float(baseline_decay)
        self.entropy_coef = float(entropy_coef)
        self.update_baseline = bool(update_baseline)
        size = 1 if self.num_tasks is None else self.num_tasks
        self.register_buffer("baseline", torch.zeros(size))
        self.register_buffer("baseline_initialised", torch.zeros(size, dtype=torch.bool))
        self.convert_to_functional(selector, "actor_network")

    def _in_key_list(self) -> list[NestedKey]:
        keys = [self.tensor_keys.token, self.tensor_keys.reward, *self.actor_network.in_keys]
        if self.num_tasks is not None:
            keys.append(self.tensor_keys.task_id)
        if self.baseline_kind == "state":
            keys += [self.tensor_keys.group, self.tensor_keys.group_size]
        return keys

    # ------------------------------------------------------------------ validation
    def _entry(self, td: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
        return require_entry(td, key, what, owner="TokenReinforceLoss", source="the records")

    def check_records(self, records: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor,
                                                             torch.Tensor]:
        """Validates a record set; returns ``(tokens [R], rewards [R], baseline rows [R])``.

        Raises:
            ValueError: an empty record set, tokens outside ``[0, K)``, task ids outside
                the baseline table, NaN or infinite rewards.
            MissingKeyError: an absent token, reward or task-id entry.

        Example:
            >>> from torchrl_extoken.modules import TokenSelector
            >>> loss = TokenReinforceLoss(TokenSelector(num_tokens=2, instruction="none", seed=0))
            >>> loss.check_records(TensorDict({}, [0]))
            Traceback (most recent call last):
            ...
            ValueError: The selector record set is empty: there is nothing to update on (expected at least one record).
        """
        if records.batch_dims != 1:
            records = records.reshape(-1)
        n = records.batch_size[0]
        if n == 0:
            raise ValueError("The selector record set is empty: there is nothing to update on "
                             "(expected at least one record).")
        k = self.tensor_keys
        reward = self._entry(records, k.reward, "the reward of each record")
        if reward.numel() != n:
            raise ValueError(f"The reward at key {k.reward!r} must hold one value per record "
                             f"([R, 1] = [{n}, 1]), got shape {list(reward.shape)}.")
        reward = check_finite(reward.reshape(n, 1).float(),
                              f"The reward at key {k.reward!r}").reshape(n)
        token = self._entry(records, k.token, "the exploration token of each record")
        if token.numel() != n:
            raise ValueError(f"The token at key {k.token!r} must hold one id per record "
                             f"([R, 1] = [{n}, 1]), got shape {list(token.shape)}.")
        token = check_index(token.reshape(n), self.num_tokens,
                            what=f"The exploration tokens at key {k.token!r}",
                            hint=" (the selector's K)")
        if self.num_tasks is None:
            rows = torch.zeros(n, dtype=torch.long)
        else:
            task = self._entry(records, k.task_id, "the task id of each record")
            rows = check_index(task.reshape(n), self.num_tasks,
                               what=f"The task ids at key {k.task_id!r}",
                               hint=" (the baseline table's num_tasks)")
        return token, reward, rows.to(self.baseline.device)

    # ------------------------------------------------------------------ loss
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the REINFORCE loss on a record set, then updates the baseline."""
        if tensordict.batch_dims != 1:
            tensordict = tensordict.reshape(-1)
        token, reward, rows = self.check_records(tensordict)
        reward = reward.to(self.baseline.device)
        size = self.baseline.shape[0]
        count = torch.zeros(size, device=reward.device).index_add_(0, rows, torch.ones_like(reward))
        total = torch.zeros(size, device=reward.device).index_add_(0, rows, reward)
        present = count > 0
        batch_mean = total / count.clamp_min(1.0)
        # tasks seen before are compared to the stored mean; new ones to this batch's mean
        table = torch.where(self.baseline_initialised, self.baseline, batch_mean)
        size = tensordict.get(self.tensor_keys.group_size, None)
        weight = (torch.ones_like(reward) if size is None
                  else size.reshape(-1).to(reward.device, reward.dtype))
        if self.baseline_kind == "state":
            baseline, scale = self._state_baseline(tensordict, reward, weight)
            advantage = (reward - baseline) * scale
        else:
            baseline = table[rows]
            advantage = reward - baseline

        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(tensordict.copy())
        log_prob = dist.log_prob(token.to(reward.device).reshape(-1, 1)).reshape(-1)
        loss = -(weight * advantage.detach() * log_prob).sum() / weight.sum()
        entropy = dist.entropy().reshape(-1).mean()
        loss_entropy = -self.entropy_coef * entropy

        if self.update_baseline:
            with torch.no_grad():
                moved = self.baseline_decay * self.baseline + (1 - self.baseline_decay) * batch_mean
                new = torch.where(self.baseline_initialised, moved, batch_mean)
                self.baseline.copy_(torch.where(present, new, self.baseline))
                self.baseline_initialised |= present
        return TensorDict(
            {
                "loss_reinforce": loss,
                "loss_entropy": loss_entropy,
                "entropy": entropy.detach(),
                "mean_reward": reward.mean().detach(),
                "mean_advantage": advantage.mean().detach(),
                "baseline": baseline.mean().detach(),
            }
        )

    def _state_baseline(self, records, reward, weight):
        """Each record's group mean (weighted by rollouts) and the leave-one-out factor."""
        group = self._entry(records, self.tensor_keys.group, "the GRPO group of each record")
        if records.get(self.tensor_keys.group_size, None) is None:
            raise ValueError(f"baseline='state' weights records by their rollouts: the records "
                             f"need {self.tensor_keys.group_size!r} (token_records writes it).")
        _, inverse = group.reshape(-1).unique(return_inverse=True)
        inverse = inverse.to(reward.device)
        m = int(inverse.max()) + 1
        total = torch.zeros(m, device=reward.device).index_add_(0, inverse, weight * reward)
        count = torch.zeros(m, device=reward.device).index_add_(0, inverse, weight)
        g = count[inverse]
        scale = torch.where(g > 1, g / (g - 1).clamp_min(1.0), torch.zeros_like(g))
        return (total / count)[inverse], scale
