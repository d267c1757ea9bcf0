"""How the episodes of an evaluation get their exploration tokens.

:func:`plan_tokens` turns :func:`~torchrl_extoken.evaluation.evaluate`'s ``tokens``
argument into a :class:`TokenPlan`: a table of one token per (task row, init state),
uniform draws (:func:`uniform_tokens`), a selector, or none. :class:`TokenTable` feeds
a table to :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..validation import PolicyInterface, check_int, check_token_mask, num_tokens_of
from .results import token_table

__all__ = ["uniform_tokens", "TokenTable", "TokenPlan", "plan_tokens"]


def uniform_tokens(K: int, n_tasks: int, n_init_states: int, seed: int = 0, *,
                   allowed: torch.Tensor | None = None) -> torch.Tensor:
    """The uniform random tokens :func:`evaluate` uses for ``tokens="uniform"``.

    One draw per (task row, init state), from a generator seeded with ``seed``, so the
    tokens do not depend on how episodes are batched. Pass the result to
    :meth:`~torchrl_extoken.evaluation.TokenSweep.select` to read the uniform-token episodes from a sweep.

    Args:
        K (int): number of tokens.
        n_tasks (int): task rows.
        n_init_states (int): init states per task.
        seed (int): the evaluation seed. Defaults to ``0``.

    Keyword Args:
        allowed (torch.Tensor, optional): bool ``[n_tasks, K]``, the tokens of each task
            row (a per-task token mask's rows): a row draws among its own tokens only.

    Returns:
        int64 ``[n_tasks, n_init_states]`` in ``[0, K)``.

    Example:
        >>> uniform_tokens(6, 2, 3, seed=0).shape
        torch.Size([2, 3])
        >>> allowed = torch.tensor([[True, False, False], [True, True, True]])
        >>> uniform_tokens(3, 2, 4, allowed=allowed)[0].tolist()
        [0, 0, 0, 0]
    """
    K = check_int("K", num_tokens_of(K))
    n_tasks, n_init = check_int("n_tasks", n_tasks), check_int("n_init_states", n_init_states)
    gen = torch.Generator().manual_seed(int(seed))
    if allowed is None:
        return torch.randint(K, (n_tasks, n_init), generator=gen)
    allowed = check_token_mask(allowed, K, what="allowed")
    if allowed.shape[0] != n_tasks or not bool(allowed.any(-1).all()):
        raise ValueError(f"allowed must hold one row per task ({n_tasks}) with at least one "
                         f"token each, got {allowed.int().tolist()}.")
    return torch.multinomial(allowed.float(), n_init, replacement=True, generator=gen)


class TokenTable(TensorDictModuleBase):
    """A token selector that looks an episode's token up by ``(task_id, init_id)``.

    It plugs a precomputed token table into
    :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`'s selector interface,
    so evaluation assigns tokens through the same transform RL uses.

    Args:
        table (torch.Tensor): int64 ``[n_suite_tasks, n_init]``, ``-1`` where a task is
            not evaluated.
        log_prob (float): the log-probability written with every token.
        token_key, log_prob_key (NestedKey): where the token and its log-prob go.

    Example:
        >>> from tensordict import TensorDict
        >>> table = TokenTable(torch.tensor([[0, 1], [2, 0]]), 0.0, "tok", "lp")
        >>> td = TensorDict({"task_id": torch.tensor([[1]]), "init_id": torch.tensor([[0]])}, [1])
        >>> table(td)["tok"].tolist()
        [[2]]
    """

    def __init__(self, table: torch.Tensor, log_prob: float, token_key, log_prob_key):
        super().__init__()
        self.in_keys = ["task_id", "init_id"]
        self.out_keys = [token_key, log_prob_key]
        self.table = table  # [n_suite_tasks, n_init], -1 where a task is not evaluated
        self.log_prob = float(log_prob)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        task = td.get("task_id").reshape(-1)
        init = td.get("init_id").reshape(-1)
        tok = self.table[task, init]
        td.set(self.out_keys[0], tok.reshape(-1, 1))
        td.set(self.out_keys[1], torch.full((tok.numel(), 1), self.log_prob))
        return td


@dataclass
class TokenPlan:
    """How the episodes of an evaluation get their tokens: a table per (task row, init),
    a selector, or none.

    Attributes:
        table: int64 ``[n_tasks, n_init]``; ``None`` for a policy without tokens or a
            selector.
        source: the result's ``EvalResult.token_source``.
        log_prob: the log-probability of a table's tokens.
        selector: chooses the token from the reset observation, or ``None``.

    Example:
        >>> TokenPlan(None, "none", 0.0).selector is None
        True
    """

    table: torch.Tensor | None  # int64 [n_tasks, n_init]; None for a policy without tokens
    source: str  # EvalResult.token_source
    log_prob: float
    selector: TensorDictModuleBase | None = None  # chooses the token from the reset obs


def plan_tokens(tokens, policy: PolicyInterface, n_tasks: int, n_init: int, seed: int,
                allowed: torch.Tensor | None = None) -> TokenPlan:
    """The :class:`TokenPlan` of :func:`~torchrl_extoken.evaluation.evaluate`'s ``tokens``,
    checked against the policy (and the tasks' token-mask rows), before any env is built.

    Args:
        tokens: ``evaluate``'s ``tokens`` argument (``None``, ``"uniform"``, an int, a
            token tensor or a selector).
        policy (PolicyInterface): the evaluated policy's interface.
        n_tasks (int): evaluated task rows.
        n_init (int): init states per task.
        seed (int): the evaluation seed (uniform tokens).
        allowed (torch.Tensor, optional): bool ``[n_tasks, K]``, each row's tokens.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> from torchrl_extoken.validation import policy_interface
        >>> policy = policy_interface(ExTokenActor(num_tokens=3, instruction="none", seed=0))
        >>> plan_tokens(2, policy, n_tasks=2, n_init=3, seed=0).table.tolist()
        [[2, 2, 2], [2, 2, 2]]
    """
    k = policy.num_tokens
    if tokens is None:
        if policy.use_token:
            raise ValueError(
                f"The policy is token-conditioned (K={k}) but tokens=None: pass tokens="
                "'uniform', a token id, or a token tensor (tokens=None is for the "
                "use_token=False baseline)."
            )
        return TokenPlan(None, "none", 0.0)
    if not policy.use_token:
        raise ValueError(
            f"The policy takes no exploration token (use_token=False) but tokens={tokens!r} "
            "was given: pass tokens=None for the baseline."
        )
    if isinstance(tokens, TensorDictModuleBase):
        # a token selector: called on each reset observation, under evaluate()'s
        # exploration type (DETERMINISTIC: its argmax token)
        return TokenPlan(None, "selector", 0.0, selector=tokens)
    if isinstance(tokens, str):
        if tokens != "uniform":
            raise ValueError(f"Unknown tokens {tokens!r}; expected None, 'uniform', an int or "
                             "a LongTensor.")
        if allowed is not None:
            # a uniform draw among each task's own tokens: its log-prob varies per task,
            # and the plan's single log-prob is the mean (evaluation reads none of it)
            table = uniform_tokens(k, n_tasks, n_init, seed, allowed=allowed)
            return TokenPlan(table, "uniform", float(-allowed.sum(-1).float().log().mean()))
        return TokenPlan(uniform_tokens(k, n_tasks, n_init, seed), "uniform", -math.log(k))
    table = token_table(tokens, k, n_tasks, n_init)
    if allowed is not None:
        bad = ~allowed.gather(1, table)
        if bool(bad.any()):
            r, i = (int(v) for v in torch.nonzero(bad)[0])
            raise ValueError(f"Token {int(table[r, i])} of task row {r} (init state {i}) is "
                             f"masked: that task has tokens "
                             f"{torch.nonzero(allowed[r]).flatten().tolist()} only.")
    source = {0: "fixed", 1: "per_task"}.get(torch.as_tensor(tokens).ndim, "per_episode")
    return TokenPlan(table, source, 0.0)
