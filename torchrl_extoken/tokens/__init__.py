"""Exploration tokens: trajectory encoders, per-task K-means, the TokenBook, warm-up subsets.

The pipeline (the data flow is in docs/ARCHITECTURE.md)::

    demos --TrajectoryEncoder--> embeddings --KMeans per task--> TokenBook
    TokenBook --warmup_subset--> a few demos per token, labelled, for token-conditioned SFT

``fit_tokens(..., K="auto", features="auto")`` chooses each task's number of tokens and
feature weighting from its demos (:mod:`~torchrl_extoken.tokens.auto`).

Example:
    >>> from torchrl_extoken.envs import generate_demos
    >>> from torchrl_extoken.tokens import StatePathEncoder, fit_tokens, warmup_subset
    >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
    >>> book = fit_tokens(ds, StatePathEncoder(frame="task"), K=3, seed=0)
    >>> warmup_subset(book, 1).batch_size
    torch.Size([3])
"""

from . import paths
from .auto import (
    AUTO,
    DEFAULT_K_MAX,
    DEFAULT_N_SE,
    choose_tokens,
    feature_candidates,
    parsimonious_k,
    silhouette_gain,
    split_stability,
    split_up,
)
from .book import FORMAT_VERSION, TokenBook, TokenWarning, book_encoder
from .encoders import NotFittedError, PrecomputedEncoder, TrajectoryEncoder, check_encoder_type
from .fitting import fit_tokens
from .normalize import ALL_TASKS, TaskNormalizer
from .paths import *  # noqa: F403 (the whole path geometry: paths.__all__)
from .quality import (
    cluster_modes,
    cluster_quality,
    format_quality_table,
    nmi_against_modes,
    plot_embeddings,
    purity_score,
)
from .state_path import FRAMES, RESAMPLINGS, STATE_FEATURES, StatePathEncoder
from .subset import (
    DEFAULT_WARMUP_PER_CLUSTER,
    default_warmup_per_cluster,
    fallback_relabels,
    warmup_subset,
)
from .video import POOLINGS, VideoEncoder, module_fingerprint

__all__ = [
    "TrajectoryEncoder",
    "StatePathEncoder",
    "VideoEncoder",
    "PrecomputedEncoder",
    "TaskNormalizer",
    "TokenBook",
    "TokenWarning",
    "NotFittedError",
    "check_encoder_type",
    "fit_tokens",
    "book_encoder",
    "AUTO",
    "DEFAULT_K_MAX",
    "choose_tokens",
    "feature_candidates",
    "silhouette_gain",
    "parsimonious_k",
    "split_stability",
    "split_up",
    "DEFAULT_N_SE",
    "warmup_subset",
    "fallback_relabels",
    "default_warmup_per_cluster",
    "cluster_quality",
    "cluster_modes",
    "nmi_against_modes",
    "purity_score",
    "format_quality_table",
    "plot_embeddings",
    "module_fingerprint",
    *paths.__all__,
    "FRAMES",
    "RESAMPLINGS",
    "STATE_FEATURES",
    "POOLINGS",
    "ALL_TASKS",
    "FORMAT_VERSION",
    "DEFAULT_WARMUP_PER_CLUSTER",
]
