"""Training loops: the token-conditioned warm-up SFT (:func:`warmup` on :func:`chunk_dataset`),
GRPO fine-tuning (:func:`train_grpo` with a :class:`GRPOConfig`), RECAP's advantage-
conditioned improvement (:func:`train_recap` with a :class:`RecapConfig`, its dataset
:class:`RecapDataset`), and the token selector's
warm-up (:func:`warmup_selector`) and REINFORCE schedule (:class:`SelectorTrainer`).

Evaluation lives in :mod:`torchrl_extoken.evaluation`.
"""

from .grpo import train_grpo
from .grpo_collection import make_grpo_collector
from .grpo_config import GRPOConfig, GRPOResult, config_record, format_config
from .grpo_envs import grpo_env_factories
from .recap import (
    RecapConfig,
    RecapResult,
    advantage_labels,
    fit_value,
    recap_config,
    recap_samples,
    train_recap,
)
from .recap_data import RecapDataset, demo_rows, rollout_rows, success_to_go
from .run_common import evaluate_run
from .selector import SelectorTrainer, token_records
from .selector_config import SelectorConfig
from .selector_warmup import SelectorWarmupResult, selector_samples, warmup_selector
from .step_plan import StepDraw, StepPlanner
from .warmup import LR_SCHEDULES, WarmupResult, chunk_dataset, lr_at, warmup

__all__ = [
    "grpo_env_factories",
    "make_grpo_collector",
    "GRPOConfig",
    "GRPOResult",
    "config_record",
    "format_config",
    "SelectorConfig",
    "train_grpo",
    "RecapConfig",
    "RecapResult",
    "recap_config",
    "train_recap",
    "fit_value",
    "advantage_labels",
    "recap_samples",
    "RecapDataset",
    "demo_rows",
    "rollout_rows",
    "success_to_go",
    "evaluate_run",
    "StepPlanner",
    "StepDraw",
    "WarmupResult",
    "chunk_dataset",
    "warmup",
    "lr_at",
    "LR_SCHEDULES",
    "SelectorTrainer",
    "token_records",
    "SelectorWarmupResult",
    "selector_samples",
    "warmup_selector",
]
