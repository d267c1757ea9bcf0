"""Evaluation on the fixed init states of a suite, with or without exploration tokens.

One concept per module:

* :mod:`~torchrl_extoken.evaluation.rollout`: :func:`evaluate` (every (task, init state)
  pair of a split once, in batched envs) and :func:`evaluate_tokens` (every fixed token);
  a periodic evaluation during RL needs only this;
* :mod:`~torchrl_extoken.evaluation.token_plan`: which token each episode gets
  (:func:`uniform_tokens`, a fixed table, a selector);
* :mod:`~torchrl_extoken.evaluation.results`: :class:`EvalResult` and :class:`TokenSweep`
  (the argmax-mode token per task, the best-of-K oracle), and :data:`SUCCESS_METRIC`;
* :mod:`~torchrl_extoken.evaluation.behaviour`: :func:`token_distinctness`, whether tokens
  change end-effector paths more than sampling noise does, and :func:`token_following`,
  whether episodes execute the mode their token stands for (and :func:`feasible_tokens`,
  which tokens' modes an init state allows).

Example:
    >>> from torchrl_extoken.modules import ExTokenActor
    >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
    >>> evaluate(actor, "spatial", tasks=[0], n_init_states=2, max_steps=8,
    ...          progress=False).success.shape
    torch.Size([1, 2])
"""

from .behaviour import (
    Distinctness,
    Following,
    executed_modes,
    feasible_modes,
    feasible_tokens,
    path_distance,
    token_distinctness,
    token_following,
)
from .results import NO_TOKEN, SUCCESS_METRIC, EvalResult, TokenSweep, token_table
from .rollout import evaluate, evaluate_tokens
from .token_plan import uniform_tokens

__all__ = [
    "EvalResult",
    "TokenSweep",
    "Distinctness",
    "Following",
    "evaluate",
    "evaluate_tokens",
    "token_distinctness",
    "token_following",
    "executed_modes",
    "feasible_modes",
    "feasible_tokens",
    "path_distance",
    "uniform_tokens",
    "token_table",
    "SUCCESS_METRIC",
    "NO_TOKEN",
]
