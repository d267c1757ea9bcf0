"""Fitting exploration tokens: per-task K-means over trajectory embeddings, into a TokenBook.

:func:`fit_tokens` embeds the demos with a trajectory encoder (fitting its per-task
normalisation first) and clusters each task's embeddings with sklearn's ``KMeans``; the
result is a :class:`~.book.TokenBook`.

Fallbacks (each warns with :class:`~.book.TokenWarning`):

* a task with fewer demos than ``K`` gets ``K' = n`` clusters (adaptive K);
* a task with fewer *distinct* embeddings than ``K'`` (duplicates, or all equal) gets
  one cluster per distinct embedding, since more would be empty;
* a cluster left empty after K-means is dropped and the others are renumbered.

Errors: NaN or infinite embeddings, embeddings constant over the whole dataset (a broken
encoder, not a task with one behaviour), unknown task ids, a task without demos to fit on.

Token ids are ordered by cluster size (token 0 is the largest cluster of its task),
ties broken by the lowest demo index, and every task's K-means is seeded from
``(seed, task)``, so a book is a deterministic function of the demos, the encoder and
the seed.

``K="auto"`` chooses each task's number of tokens, ``features="auto"`` each task's
weighting of the encoder's feature blocks (the rule is in
:mod:`~torchrl_extoken.tokens.auto`); the book then has ``num_tokens(task)`` tokens per
task, ``token_mask()`` says which, and ``selection`` records the scores behind the choice.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from sklearn.cluster import KMeans
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ..arguments import check_arguments, count, flag, optional, task_list
from ..validation import check_int
from .auto import (
    AUTO,
    DEFAULT_K_MAX,
    DEFAULT_N_BOOT,
    DEFAULT_N_REFERENCE,
    DEFAULT_SPLIT_SE,
    DEFAULT_STABILITY,
    check_split_arguments,
    choose_tokens,
)
from .book import TokenBook, TokenWarning, canonical_config
from .encoders import TrajectoryEncoder, check_encoder_type, trajectory_entry
from .normalize import ALL_TASKS
from .state_path import StatePathEncoder

__all__ = ["fit_tokens", "task_seed"]


def task_seed(seed: int, task: int) -> int:
    """The K-means seed of one task of a fit seeded with ``seed``.

    Each task gets an independent, reproducible stream, so one task's clusters do not
    shift when another task is added to the dataset.

    Args:
        seed (int): the fit's seed.
        task (int): the task id (``-1`` for a fit shared by every task).

    Example:
        >>> task_seed(0, 1) == task_seed(0, 1) != task_seed(0, 2)
        True
    """
    return int(np.random.SeedSequence([int(seed), int(task) + 1]).generate_state(1)[0])


def _cluster(x: torch.Tensor, k: int, seed: int, n_init: int, what: str) -> torch.Tensor:
    """K-means of ``x [n, D]`` into at most ``k`` non-empty clusters, canonically ordered."""
    n = x.shape[0]
    if n < k:
        warnings.warn(
            f"{what}: K={k} is larger than its {n} demos; using K={n} (adaptive K = min(K, n)).",
            TokenWarning, stacklevel=3,
        )
        k = n
    n_distinct = torch.unique(x, dim=0).shape[0]
    if n_distinct < k:
        warnings.warn(
            f"{what}: only {n_distinct} distinct embeddings among {n} demos; using "
            f"K={n_distinct}, since more clusters would be empty.",
            TokenWarning, stacklevel=3,
        )
        k = n_distinct
    km = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(x.numpy())
    centers = torch.as_tensor(km.cluster_centers_, dtype=torch.float64)
    return _compact(centers, x, what)


def _compact(centers: torch.Tensor, x: torch.Tensor, what: str = "clusters") -> torch.Tensor:
    """Drops empty clusters and orders the rest by size, then by their first member."""
    labels = torch.cdist(x, centers).argmin(1)
    counts = torch.bincount(labels, minlength=centers.shape[0])
    empty = torch.nonzero(counts == 0).flatten().tolist()
    if empty:
        warnings.warn(
            f"{what}: clusters {empty} are empty after K-means; dropping them and "
            f"renumbering the remaining {centers.shape[0] - len(empty)}.",
            TokenWarning, stacklevel=3,
        )
    first = torch.full((centers.shape[0],), x.shape[0], dtype=torch.int64)
    for c in range(centers.shape[0]):
        members = torch.nonzero(labels == c).flatten()
        if members.numel():
            first[c] = members[0]
    order = sorted((c for c in range(centers.shape[0]) if counts[c] > 0),
                   key=lambda c: (-int(counts[c]), int(first[c])))
    return centers[order]


def _demo_data(dataset) -> tuple[TensorDictBase, dict]:
    """The demo TensorDict ``[D]`` and the meta dict of a dataset (or of a TensorDict)."""
    if isinstance(dataset, TensorDictBase):
        td, meta = dataset, {}
    elif hasattr(dataset, "td"):
        td, meta = dataset.td, dict(getattr(dataset, "meta", None) or {})
    else:
        raise TypeError(
            f"dataset must be a DemoDataset (with .td) or a TensorDict, got {type(dataset).__name__}."
        )
    if len(td.batch_size) != 1 or td.batch_size[0] == 0:
        raise ValueError(f"Expected a non-empty demo TensorDict with batch [D], got {td.batch_size}.")
    return td, meta


#: the rules of :func:`fit_tokens`'s scalar arguments (``K`` and ``K_max``: below)
FIT_ARGUMENTS = {"per_task": flag(), "seed": count(None), "success_only": flag(),
                 "n_init": count(1), "tasks": optional(task_list())}


def _check_token_counts(K, K_max, n_reference) -> tuple[int | str, int | None, int]:
    """``K``, ``K_max`` and ``n_reference`` checked (``K_max`` defaulted for ``K="auto"``)."""
    if isinstance(K, str):
        if K != AUTO:
            raise ValueError(f"K must be an integer >= 1 or {AUTO!r}, got {K!r}.")
        K_max = check_int("K_max", DEFAULT_K_MAX if K_max is None else K_max, low=2)
    else:
        K = check_int("K", K)
        if K_max is not None:
            raise ValueError(f"K_max={K_max!r} is only used with K={AUTO!r}; got K={K}.")
    return K, K_max, check_int("n_reference", n_reference)


def _check_features(features, encoder, per_task: bool) -> None:
    """Raises unless ``encoder`` can embed with the ``features`` choice."""
    if features is not None and not (isinstance(features, str) and features == AUTO):
        raise ValueError(f"features must be None (the encoder's own) or {AUTO!r}, got {features!r}.")
    check_encoder_type(encoder)
    if features != AUTO:
        return
    missing = [m for m in ("feature_groups", "set_task_feature_weights") if not hasattr(encoder, m)]
    if missing:
        raise ValueError(
            f"features={AUTO!r} weights the encoder's feature blocks per task, but "
            f"{type(encoder).__name__} has no {missing}: use StatePathEncoder (or features=None)."
        )
    if not per_task or not getattr(encoder, "per_task", True):
        raise ValueError(f"features={AUTO!r} chooses feature weights per task: it needs "
                         "per_task=True (for fit_tokens and for the encoder).")
    if getattr(encoder, "pca_dim", None) is not None:
        raise ValueError(f"features={AUTO!r} needs an encoder without PCA (got pca_dim="
                         f"{encoder.pca_dim}): principal components mix the feature blocks.")


def _fit_rows(td: TensorDictBase, tasks, task_key: NestedKey, success_key: NestedKey,
              success_only: bool):
    """The fitted tasks, their demos' rows and task ids, and which rows K-means fits on."""
    all_tasks = trajectory_entry(td, task_key, "task id", owner="fit_tokens").reshape(-1).long()
    present = sorted(set(all_tasks.tolist()))
    if tasks is None:
        tasks = present
    else:
        tasks = sorted({int(t) for t in tasks})
        unknown = [t for t in tasks if t not in present]
        if unknown:
            raise ValueError(f"Unknown task id(s) {unknown}: the dataset has tasks {present}.")
    rows = torch.nonzero(torch.isin(all_tasks, torch.tensor(tasks))).flatten()
    task_ids = all_tasks[rows]
    if success_only and success_key in td.keys(True):
        success = trajectory_entry(td, success_key, "success", owner="fit_tokens")
        fitted = success.reshape(-1).bool()[rows]
    else:
        fitted = torch.ones(rows.numel(), dtype=torch.bool)
    for t in tasks:
        if not fitted[task_ids == t].any():
            raise ValueError(
                f"Task {t} has no successful demos to fit tokens on; expected at least one "
                "(or pass success_only=False)."
            )
    return tasks, rows, task_ids, fitted


def _embed(encoder, sub: TensorDictBase, rows: torch.Tensor, fitted: torch.Tensor) -> torch.Tensor:
    """Fits ``encoder`` on the ``fitted`` demos of ``sub``, then embeds every demo ``[M, D]``."""
    fit_td = sub[fitted]
    if hasattr(encoder, "fit_transform"):
        fit_emb = encoder.fit_transform(fit_td)
    else:
        fit_emb = encoder.fit(fit_td)(fit_td)
    fit_emb = torch.as_tensor(fit_emb).float()
    if fit_emb.ndim != 2 or fit_emb.shape[0] != int(fitted.sum()):
        raise ValueError(
            f"The encoder returned embeddings of shape {tuple(fit_emb.shape)}; expected "
            f"[{int(fitted.sum())}, D]."
        )
    emb = torch.empty(rows.numel(), fit_emb.shape[1])
    emb[fitted] = fit_emb
    if (~fitted).any():
        emb[~fitted] = torch.as_tensor(encoder(sub[~fitted])).float()
    bad = ~torch.isfinite(emb).all(1)
    if bad.any():
        raise ValueError(
            f"The encoder produced NaN or infinite embeddings for demos "
            f"{rows[bad][:10].tolist()} (of {int(bad.sum())}); expected finite values."
        )
    return emb


def fit_tokens(
    dataset,
    encoder: TrajectoryEncoder | None = None,
    K: int | str = 6,
    per_task: bool = True,
    seed: int = 0,
    *,
    tasks: list[int] | None = None,
    success_only: bool = True,
    n_init: int = 10,
    task_key: NestedKey = "task_id",
    success_key: NestedKey = "success",
    features: str | None = None,
    K_max: int | None = None,
    n_reference: int = DEFAULT_N_REFERENCE,
    split_se: float = DEFAULT_SPLIT_SE,
) -> TokenBook:
    """Fits exploration tokens: embeds the demos, then K-means per task (sklearn).

    The encoder is fitted on the demos first (its per-task normalisation); the book
    keeps its config and fitted state, so the same embedding space can be rebuilt
    from the file alone (:meth:`TokenBook.load`).

    **Per-task K and features.** ``K="auto"`` chooses each task's number of tokens in
    ``2 .. K_max``: the smallest ``k`` whose silhouette the next ``k`` does not beat by
    more than 3 standard errors, then one more while the next split is real (its
    silhouette gain over a Gaussian reference rises beyond one standard error and it
    survives subsample refits: mean adjusted Rand index >= 0.9), so that modes the
    features separate are not merged; ``features="auto"`` chooses each task's weighting of the
    encoder's feature blocks (drop a block, or balance the blocks' variances) by
    silhouette gain over a Gaussian reference, each weighting judged at the ``k`` it
    would use. The rule, why, and its tie-breaking are in
    :mod:`~torchrl_extoken.tokens.auto`; true modes are never read. The book's ``K`` is
    then the largest task's count, :meth:`TokenBook.num_tokens` each task's,
    :meth:`TokenBook.token_mask` the mask to hand to every token draw
    (:class:`~torchrl_extoken.transforms.ExplorationTokenTransform`,
    :class:`~torchrl_extoken.training.StepPlanner`,
    :class:`~torchrl_extoken.modules.TokenSelector`), and ``selection`` the scores. The
    chosen feature weights are fitted state of the encoder
    (:meth:`~.state_path.StatePathEncoder.set_task_feature_weights`), saved with the book,
    so ``book.assign(encoder(td), task)`` embeds new trajectories the same way. An integer
    ``K`` with ``features=None`` (the defaults) clusters the encoder's own embedding.

    Args:
        dataset: a :class:`~torchrl_extoken.envs.dataset.DemoDataset` (or any object
            with a ``td`` TensorDict and an optional ``meta`` dict), or the demo
            TensorDict itself, batch ``[D]``.
        encoder: a :class:`TrajectoryEncoder` (default :class:`StatePathEncoder`).
        K: tokens per task, or ``"auto"`` (chosen per task, see above).
        per_task: cluster each task separately (ExToken's setting); otherwise one
            shared K-means over every task's demos.
        seed: K-means seed (``random_state``, derived per task). Same seed, same demos
            and same encoder give an identical book.

    Keyword Args:
        tasks: task ids to fit (default: every task in the dataset).
        success_only: fit K-means on successful demos only (when the dataset has
            ``success_key``); the others still get the nearest centroid's label.
        n_init: K-means restarts.
        task_key, success_key: entries of the demo TensorDict.
        features: ``None`` (default: the encoder's own embedding) or ``"auto"`` (a
            weighting of its feature blocks per task; needs an encoder with
            ``feature_groups`` and ``set_task_feature_weights``, such as
            :class:`StatePathEncoder` without ``pca_dim``, and ``per_task=True``).
        K_max: the largest K ``K="auto"`` tries (default 6, at least 2); only with
            ``K="auto"``.
        n_reference: Gaussian reference clouds per silhouette reference.
        split_se: with ``K="auto"``, the standard errors by which the silhouette gain
            must rise for a split step beyond the parsimonious ``k`` (default 1;
            ``math.inf``: no split steps). See :func:`~.auto.split_up`.

    Returns:
        the :class:`TokenBook`.

    Raises:
        ValueError: for ``K < 1`` or a string other than ``"auto"``, ``K_max < 2`` (or
            ``K_max`` with an integer ``K``), ``split_se`` negative or NaN, ``features`` other than ``None``/``"auto"``,
            ``features="auto"`` with an encoder without feature blocks or with
            ``per_task=False``, unknown task ids, a task without demos to fit on, NaN or
            infinite embeddings, or embeddings constant over all demos.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
        >>> book = fit_tokens(ds, StatePathEncoder(frame="task"), K=3, seed=0)
        >>> book == fit_tokens(ds, StatePathEncoder(frame="task"), K=3, seed=0)
        True
        >>> auto = fit_tokens(ds, K="auto", features="auto", K_max=4, seed=0)
        >>> 2 <= auto.num_tokens(0) <= 4, auto.selection["tasks"]["0"]["k"] == auto.num_tokens(0)
        (True, True)
        >>> rec = auto.selection["tasks"]["0"]  # the parsimonious k, then the split steps
        >>> rec["parsimonious_k"] + sum(step["taken"] for step in rec["splits"]) == rec["k"]
        True
    """
    check_arguments(FIT_ARGUMENTS, per_task=per_task, seed=seed, success_only=success_only,
                    n_init=n_init, tasks=tasks)
    td, meta = _demo_data(dataset)
    K, K_max, n_reference = _check_token_counts(K, K_max, n_reference)
    split_se = check_split_arguments(split_se, DEFAULT_STABILITY, DEFAULT_N_BOOT)[0]
    encoder = StatePathEncoder() if encoder is None else encoder
    _check_features(features, encoder, per_task)
    tasks, rows, task_ids, fitted = _fit_rows(td, tasks, task_key, success_key, success_only)
    sub = td[rows]
    emb = _embed(encoder, sub, rows, fitted)

    x = emb.double()
    groups = tasks if per_task else [ALL_TASKS]
    fit_rows = {g: torch.nonzero(fitted & ((task_ids == g) if g != ALL_TASKS else True)).flatten()
                for g in groups}
    n_distinct = {g: torch.unique(x[r], dim=0).shape[0] for g, r in fit_rows.items()}
    if all(v == 1 for v in n_distinct.values()) and int(fitted.sum()) > len(groups):
        raise ValueError(
            "The encoder produced the same embedding for every demo of every task: it sees "
            "nothing that varies (check its keys and input data)."
        )
    names = meta.get("task_names")

    def what(g):
        return "all tasks" if g == ALL_TASKS else (
            f"task {g}" + (f" ({names[g]})" if names and g < len(names) else ""))

    auto_k = K == AUTO
    k_of = {g: K for g in groups}
    selection = None
    if auto_k or features == AUTO:
        feature_groups = encoder.feature_groups() if features == AUTO else None
        choices = {g: choose_tokens(x[fit_rows[g]], K=K, K_max=K_max or 0, groups=feature_groups,
                                    seed=task_seed(seed, g), n_init=n_init,
                                    n_reference=n_reference, split_se=split_se, what=what(g))
                   for g in groups}
        k_of = {g: c.k for g, c in choices.items()}
        reweighted = [g for g, c in choices.items() if c.candidate is not None]
        for g in reweighted:
            encoder.set_task_feature_weights(g, choices[g].candidate.weights)
        if reweighted:
            # the chosen weights are the encoder's fitted state: embed every demo with them
            emb = torch.as_tensor(encoder(sub)).float()
            x = emb.double()
        selection = {
            "K": K, "K_max": K_max, "features": features, "n_reference": n_reference,
            "split_se": split_se,
            "tasks": {str(int(g)): c.record for g, c in choices.items()},
        }
    centroids = {}
    for g in groups:
        centroids[int(g)] = _cluster(x[fit_rows[g]], k_of[g], task_seed(seed, g), n_init, what(g))

    book = TokenBook(
        K=max(k_of.values()) if auto_k else K,
        centroids=centroids,
        labels=torch.zeros(rows.numel(), dtype=torch.int64),
        task_ids=task_ids.clone(),
        demo_index=rows.clone(),
        embeddings=emb,
        fitted=fitted.clone(),
        encoder_config=canonical_config(encoder.config),
        encoder_state=encoder.fit_state() if hasattr(encoder, "fit_state") else None,
        seed=int(seed),
        per_task=bool(per_task),
        suite=meta.get("suite"),
        task_names=list(names) if names else None,
        selection=selection,
    )
    book.labels = book.assign(emb, task_ids)
    return book
