"""Thin training helpers shared by examples/ and benchmarks/."""

from .evaluate import (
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
from .warmup import WarmupResult, chunk_dataset, load_checkpoint, save_checkpoint, warmup

__all__ = [
    "WarmupResult",
    "chunk_dataset",
    "load_checkpoint",
    "save_checkpoint",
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
