"""The success value of RECAP: a TorchRL ``ValueOperator`` over the policy's inputs.

RECAP (:func:`~torchrl_extoken.training.train_recap`) labels each step of its dataset by
whether its advantage beats a threshold. The advantage needs a value: here
``V(s, task, token)``, the expected *discounted success-to-go* of a step,
``E[gamma ** (env steps to the end) * success]`` (:func:`~torchrl_extoken.training.recap_data.success_to_go`).

Why this value and not RECAP's distributional time-to-success head: the suites' reward
is one binary success at the end of an episode, and the discounted success-to-go holds
both things RECAP's value tells apart, *whether* the task is completed and *how soon*,
in one number in ``[0, 1]``. It is fitted by Monte-Carlo regression (binary cross-entropy
against the observed success-to-go), which is unbiased for the data-collecting policies
and needs no bootstrapping, the right trade on a few thousand short episodes.
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla.schema import STATE_KEY
from torchrl.modules import ValueOperator

from ..validation import check_index

__all__ = ["SuccessValueNet", "make_success_value"]


class SuccessValueNet(nn.Module):
    """An MLP from (state, task id, exploration token) to a success probability.

    The task and the token enter through their own embeddings, concatenated to the
    state's features; a token of ``-1`` (a step without one) has its own row. The output
    is ``sigmoid(logit)``, in ``[0, 1]`` like the discounted success-to-go it regresses.

    Args:
        state_dim (int): size of the state vector.
        num_tasks (int): rows of the task table.
        num_tokens (int): ``K``; ``0`` for a value of the untokenised policy (no token
            input).

    Keyword Args:
        hidden (int): hidden width. Defaults to ``128``.
        num_layers (int): hidden layers. Defaults to ``2``.
        seed (int, optional): seeds the initialisation without touching the global RNG.

    Example:
        >>> net = SuccessValueNet(31, num_tasks=10, num_tokens=3, seed=0)
        >>> v = net(torch.zeros(4, 31), torch.zeros(4, 1, dtype=torch.long),
        ...         torch.tensor([[0], [1], [2], [-1]]))
        >>> v.shape, bool(((v > 0) & (v < 1)).all())
        (torch.Size([4, 1]), True)
    """

    def __init__(self, state_dim: int, num_tasks: int, num_tokens: int = 0, *,
                 hidden: int = 128, num_layers: int = 2, seed: int | None = None) -> None:
        super().__init__()
        for name, value in (("state_dim", state_dim), ("num_tasks", num_tasks),
                            ("hidden", hidden), ("num_layers", num_layers)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if int(num_tokens) < 0:
            raise ValueError(f"num_tokens must be >= 0, got {num_tokens}.")
        self.state_dim, self.num_tasks = int(state_dim), int(num_tasks)
        self.num_tokens = int(num_tokens)
        gen = torch.random.fork_rng(devices=[])
        with gen:
            if seed is not None:
                torch.manual_seed(seed)
            emb = 16
            self.task_embedding = nn.Embedding(self.num_tasks, emb)
            # row 0: no token (-1); rows 1..K: tokens 0..K-1
            self.token_embedding = (nn.Embedding(self.num_tokens + 1, emb)
                                    if self.num_tokens else None)
            width = self.state_dim + emb * (1 + (self.token_embedding is not None))
            layers: list[nn.Module] = []
            for _ in range(int(num_layers)):
                layers += [nn.Linear(width, hidden), nn.GELU()]
                width = hidden
            layers.append(nn.Linear(width, 1))
            self.mlp = nn.Sequential(*layers)

    def forward(self, state: torch.Tensor, task_id: torch.Tensor,
                token: torch.Tensor | None = None) -> torch.Tensor:
        """``[*batch, 1]`` success values of ``state [*batch, S]``, ``task_id [*batch, 1]``
        and, with tokens, ``token [*batch, 1]`` (``-1``: none)."""
        if state.shape[-1] != self.state_dim:
            raise ValueError(f"The state must have shape [*batch, {self.state_dim}], got "
                             f"{list(state.shape)}.")
        task = check_index(task_id.reshape(state.shape[:-1]), self.num_tasks, what="task ids")
        feats = [state.float(), self.task_embedding(task)]
        if self.token_embedding is not None:
            if token is None:
                raise ValueError(f"This value reads the exploration token (num_tokens="
                                 f"{self.num_tokens}), but none was given.")
            token = token.reshape(state.shape[:-1]).long()
            if ((token < -1) | (token >= self.num_tokens)).any():
                raise ValueError(f"tokens must lie in [-1, {self.num_tokens}) (-1: none), got "
                                 f"{sorted(set(token.unique().tolist()))}.")
            feats.append(self.token_embedding(token + 1))
        return torch.sigmoid(self.mlp(torch.cat(feats, -1)))


def make_success_value(
    state_dim: int,
    num_tasks: int,
    num_tokens: int = 0,
    *,
    state_key: NestedKey = STATE_KEY,
    task_id_key: NestedKey = "task_id",
    token_key: NestedKey = "exploration_token",
    out_key: NestedKey = "state_value",
    **net_kwargs,
) -> ValueOperator:
    """A TorchRL :class:`~torchrl.modules.ValueOperator` around :class:`SuccessValueNet`.

    Args:
        state_dim (int): size of the state vector.
        num_tasks (int): rows of the task table.
        num_tokens (int): ``K``, or ``0`` for no token input.

    Keyword Args:
        state_key, task_id_key, token_key (NestedKey): the inputs (the policy's keys).
        out_key (NestedKey): where the value is written. Defaults to ``"state_value"``.
        **net_kwargs: forwarded to :class:`SuccessValueNet` (``hidden``, ``num_layers``,
            ``seed``).

    Example:
        >>> from tensordict import TensorDict
        >>> value = make_success_value(31, 10, 3, seed=0)
        >>> td = TensorDict({("observation", "state"): torch.zeros(2, 31),
        ...                  "task_id": torch.zeros(2, 1, dtype=torch.long),
        ...                  "exploration_token": torch.zeros(2, 1, dtype=torch.long)}, [2])
        >>> value(td)["state_value"].shape
        torch.Size([2, 1])
    """
    net = SuccessValueNet(state_dim, num_tasks, num_tokens, **net_kwargs)
    in_keys = [state_key, task_id_key] + ([token_key] if num_tokens else [])
    return ValueOperator(net, in_keys=in_keys, out_keys=[out_key])
