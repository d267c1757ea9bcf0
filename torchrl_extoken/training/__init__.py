"""Training loops: the token-conditioned warm-up SFT (:func:`warmup` on :func:`chunk_dataset`)
and GRPO fine-tuning (:func:`train_grpo` with a :class:`GRPOConfig`).

The evaluation functions now live in :mod:`torchrl_extoken.evaluation`; they are
re-exported here so that existing ``from torchrl_extoken.training import evaluate`` code
keeps working.
"""

from ..evaluation import (
    SUCCESS_METRIC,
    Distinctness,
    EvalResult,
    TokenSweep,
    evaluate,
    evaluate_tokens,
    path_distance,
    token_distinctness,
    uniform_tokens,
)
from .grpo import GRPOConfig, GRPOResult, train_grpo
from .warmup import WarmupResult, chunk_dataset, warmup

__all__ = [
    "GRPOConfig",
    "GRPOResult",
    "train_grpo",
    "WarmupResult",
    "chunk_dataset",
    "warmup",
    "EvalResult",
    "TokenSweep",
    "Distinctness",
    "evaluate",
    "evaluate_tokens",
    "token_distinctness",
    "path_distance",
    "uniform_tokens",
    "SUCCESS_METRIC",
]
