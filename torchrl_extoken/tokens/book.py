"""Per-task K-means over trajectory embeddings, and the TokenBook that keeps the result.

A token is a cluster of one task's demos: token ``k`` of task ``t`` means "behave like
the demos of cluster ``k`` of task ``t``". Clustering uses sklearn's ``KMeans``.

Fallbacks (each warns with :class:`TokenWarning`):

* a task with fewer demos than ``K`` gets ``K' = n`` clusters (adaptive K);
* a task with fewer *distinct* embeddings than ``K'`` (duplicates, or all equal) gets
  one cluster per distinct embedding, since more would be empty;
* a cluster left empty after K-means is dropped and the others are renumbered.

So a task may have fewer than ``K`` tokens: :meth:`TokenBook.num_tokens` says how many,
and token ids of a task are always ``0 .. num_tokens - 1``. Errors: NaN or infinite
embeddings, embeddings constant over the whole dataset (a broken encoder, not a
task with one behaviour), unknown task ids, a task without demos to fit on.

Token ids are ordered by cluster size (token 0 is the largest cluster of its task),
ties broken by the lowest demo index, so a book is a deterministic function of the
demos, the encoder and the seed.

``K="auto"`` chooses each task's number of tokens, ``features="auto"`` each task's
weighting of the encoder's feature blocks, by silhouette (the rule is in
:mod:`~torchrl_extoken.tokens.auto`); the book then has ``num_tokens(task)`` tokens per
task, ``token_mask()`` says which, and ``selection`` records the scores behind the choice.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.cluster import KMeans
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ..utils import atomic_write, load_torch_file
from ..validation import check_int
from .auto import AUTO, DEFAULT_K_MAX, DEFAULT_N_REFERENCE, choose_tokens
from .encoders import StatePathEncoder, TrajectoryEncoder, _get, check_encoder_type
from .normalize import ALL_TASKS

__all__ = ["TokenBook", "TokenWarning", "fit_tokens", "FORMAT_VERSION"]

#: version of the file format written by :meth:`TokenBook.save`
FORMAT_VERSION = 1
_KIND = "torchrl_extoken.TokenBook"


class TokenWarning(UserWarning):
    """A documented fallback in token fitting (adaptive K, duplicates, empty clusters)."""


def _json_normal(config: dict) -> dict:
    try:
        return json.loads(json.dumps(config, sort_keys=True))
    except TypeError as err:
        raise TypeError(f"An encoder config must be JSON-serialisable: {err}") from None


def _config_diff(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k, '<missing>')!r} (book) vs {b.get(k, '<missing>')!r} (encoder)"
            for k in keys if a.get(k, "<missing>") != b.get(k, "<missing>")]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)
                and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@dataclasses.dataclass(eq=False)
class TokenBook:
    """Exploration tokens of a demo set: per-task centroids and every demo's token.

    Built by :func:`fit_tokens`; rarely constructed by hand.

    Args:
        K: the requested number of tokens per task (a task may have fewer, see
            :meth:`num_tokens`); for a book fitted with ``K="auto"``, the largest
            number chosen for a task (the width of :meth:`token_mask`).
        centroids: task id to float64 centroids ``[k_t, D]``. When ``per_task`` is
            False a single entry, keyed ``-1``, is shared by every task.
        labels: int64 ``[M]``, the token of each demo (its nearest centroid).
        task_ids: int64 ``[M]``, each demo's task.
        demo_index: int64 ``[M]``, each demo's row in the dataset it was fitted on.
        embeddings: float32 ``[M, D]``, each demo's embedding.
        fitted: bool ``[M]``, the demos K-means was fitted on (by default the
            successful ones; the others are labelled by nearest centroid).
        encoder_config: the encoder's ``config``.
        encoder_state: the encoder's ``fit_state()`` (its normalisation), or None.
        seed: the K-means seed.
        per_task: whether clusters are per task.
        suite: the demo suite's name, if known.
        task_names: task names indexed by task id, if known.
        selection: how ``K="auto"`` / ``features="auto"`` chose each task's tokens
            (``{"K", "K_max", "features", "tasks": {task id: record}}``, JSON data), or
            ``None`` for a book fitted with a fixed ``K`` and the encoder's own features.

    Example:
        >>> from torchrl_extoken.envs.demos import generate_demos
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0, 1], progress=False)
        >>> book = fit_tokens(ds, K=3, seed=0)
        >>> book.tasks, book.num_tokens(0), book.labels.shape
        ([0, 1], 3, torch.Size([12]))
    """

    K: int
    centroids: dict[int, torch.Tensor]
    labels: torch.Tensor
    task_ids: torch.Tensor
    demo_index: torch.Tensor
    embeddings: torch.Tensor
    fitted: torch.Tensor
    encoder_config: dict
    encoder_state: dict | None
    seed: int
    per_task: bool = True
    suite: str | None = None
    task_names: list[str] | None = None
    selection: dict | None = None
    format_version: int = FORMAT_VERSION

    # -- queries --------------------------------------------------------------------
    @property
    def tasks(self) -> list[int]:
        """Task ids covered by the book."""
        return sorted(set(self.task_ids.tolist()))

    @property
    def embedding_dim(self) -> int:
        """``D``."""
        return int(self.embeddings.shape[1])

    def task_centroids(self, task: int) -> torch.Tensor:
        """Float64 centroids ``[num_tokens(task), D]`` of task ``task`` (row ``k`` is token ``k``).

        Raises:
            ValueError: for a task id the book does not have (per-task books).
        """
        if not self.per_task:
            return self.centroids[ALL_TASKS]
        task = int(task)
        if task not in self.centroids:
            raise ValueError(f"Unknown task id {task}: this TokenBook has tasks {sorted(self.centroids)}.")
        return self.centroids[task]

    def num_tokens(self, task: int) -> int:
        """How many tokens task ``task`` has (``K``, or fewer after a fallback)."""
        return int(self.task_centroids(task).shape[0])

    def token_mask(self, num_tokens: int | None = None) -> torch.Tensor:
        """bool ``[n_tasks_max, num_tokens]``: which tokens exist, per task id.

        A selector over ``K`` tokens can mask the logits of the missing ones with it.

        Args:
            num_tokens: width of the mask (default ``K``).

        Example:
            >>> from torchrl_extoken.envs.demos import generate_demos
            >>> book = fit_tokens(generate_demos("spatial", 4, tasks=[0], progress=False), K=3)
            >>> book.token_mask().tolist()
            [[True, True, True]]
        """
        width = self.K if num_tokens is None else int(num_tokens)
        mask = torch.zeros(max(self.tasks) + 1, width, dtype=torch.bool)
        for t in self.tasks:
            mask[t, : self.num_tokens(t)] = True
        return mask

    def distances(self, embeddings: torch.Tensor, task: int | torch.Tensor) -> list[torch.Tensor]:
        """Euclidean distances to the centroids of each row's task.

        Returns:
            one float64 ``[num_tokens(task_i)]`` tensor per row.
        """
        emb, tasks = self._check_query(embeddings, task)
        return [torch.cdist(e[None], self.task_centroids(t))[0] for e, t in zip(emb, tasks.tolist())]

    def _check_query(self, embeddings, task) -> tuple[torch.Tensor, torch.Tensor]:
        emb = torch.as_tensor(embeddings).to(torch.float64)
        if emb.ndim == 1:
            emb = emb[None]
        if emb.ndim != 2 or emb.shape[1] != self.embedding_dim:
            raise ValueError(
                f"Expected embeddings of shape [N, {self.embedding_dim}] (the book's dimension), "
                f"got {tuple(torch.as_tensor(embeddings).shape)}."
            )
        if not torch.isfinite(emb).all():
            bad = torch.nonzero(~torch.isfinite(emb).all(1)).flatten()
            raise ValueError(f"Embedding rows {bad[:10].tolist()} hold NaN or infinite values.")
        tasks = torch.as_tensor(task, dtype=torch.int64).reshape(-1)
        if tasks.numel() == 1:
            tasks = tasks.expand(emb.shape[0])
        if tasks.numel() != emb.shape[0]:
            raise ValueError(f"Got {tasks.numel()} task ids for {emb.shape[0]} embeddings.")
        if self.per_task:
            unknown = sorted(set(tasks.tolist()) - set(self.centroids))
            if unknown:
                raise ValueError(
                    f"Unknown task id(s) {unknown}: this TokenBook has tasks {sorted(self.centroids)}."
                )
        return emb, tasks

    def assign(self, embeddings: torch.Tensor, task: int | torch.Tensor) -> torch.Tensor:
        """The token of each embedding: the nearest centroid of its task.

        Args:
            embeddings: ``[N, D]`` (or one ``[D]``), in the book's embedding space
                (embed with the encoder restored by :meth:`load`).
            task: one task id for all rows, or ``[N]`` task ids.

        Returns:
            int64 ``[N]``.

        Raises:
            ValueError: for an unknown task id, a wrong dimension, or NaN values.

        Example:
            >>> from torchrl_extoken.envs.demos import generate_demos
            >>> book = fit_tokens(generate_demos("spatial", 6, tasks=[0], progress=False), K=2)
            >>> bool((book.assign(book.embeddings, book.task_ids) == book.labels).all())
            True
        """
        emb, tasks = self._check_query(embeddings, task)
        out = torch.empty(emb.shape[0], dtype=torch.int64)
        for t in tasks.unique().tolist():
            rows = tasks == t
            out[rows] = torch.cdist(emb[rows], self.task_centroids(t)).argmin(1)
        return out

    # -- persistence ----------------------------------------------------------------
    def state_dict(self) -> dict:
        """The book as plain Python and tensors (what :meth:`save` writes).

        ``"selection"`` is present only for books fitted with ``K="auto"`` or
        ``features="auto"``, so a fixed-K book's state is what it always was.
        """
        state = {
            "kind": _KIND,
            "format_version": self.format_version,
            "K": int(self.K),
            "centroid_tasks": [int(t) for t in self.centroids],
            "centroid_values": [c for c in self.centroids.values()],
            "labels": self.labels,
            "task_ids": self.task_ids,
            "demo_index": self.demo_index,
            "embeddings": self.embeddings,
            "fitted": self.fitted,
            "encoder_config": json.dumps(self.encoder_config, sort_keys=True),
            "encoder_state": self.encoder_state,
            "seed": int(self.seed),
            "per_task": bool(self.per_task),
            "suite": self.suite,
            "task_names": self.task_names,
        }
        if self.selection is not None:
            state["selection"] = json.dumps(self.selection, sort_keys=True)
        return state

    def save(self, path: str | os.PathLike) -> Path:
        """Writes the book to ``path`` with :func:`~torchrl_extoken.utils.atomic_write`.

        A crash mid-write leaves any previous file at ``path`` intact.

        Returns:
            the path written.

        Example:
            >>> import tempfile
            >>> from torchrl_extoken.envs.demos import generate_demos
            >>> book = fit_tokens(generate_demos("spatial", 4, tasks=[0], progress=False), K=2)
            >>> p = book.save(tempfile.mkdtemp() + "/book.pt")
            >>> TokenBook.load(p) == book
            True
        """
        state = self.state_dict()
        return atomic_write(path, lambda tmp: torch.save(state, tmp))

    @classmethod
    def load(cls, path: str | os.PathLike, encoder: TrajectoryEncoder | None = None) -> TokenBook:
        """Reads a book written by :meth:`save`, optionally checking it against an encoder.

        With ``encoder``, the book is refused unless the encoder's ``config`` equals the
        one the book was fitted with; the encoder then gets the book's fitted
        normalisation (``load_fit_state``), so ``book.assign(encoder(td), task)``
        embeds and assigns new trajectories consistently, and its dimension is
        checked against the book's.

        Args:
            path: the file.
            encoder: the encoder to check and restore (modified in place).

        Raises:
            FileNotFoundError: if ``path`` does not exist.
            ValueError: for a corrupt or foreign file, another format version, or an
                encoder that does not match.

        Example:
            >>> import tempfile
            >>> from torchrl_extoken.envs.demos import generate_demos
            >>> ds = generate_demos("spatial", 4, tasks=[0], progress=False)
            >>> p = fit_tokens(ds, StatePathEncoder(), K=2).save(tempfile.mkdtemp() + "/b.pt")
            >>> enc = StatePathEncoder()
            >>> book = TokenBook.load(p, encoder=enc)
            >>> bool((book.assign(enc(ds.td), ds.td["task_id"]) == book.labels).all())
            True
        """
        state = load_torch_file(path, "TokenBook")
        book = cls.from_state_dict(state, source=str(path))
        if encoder is not None:
            book.check_encoder(encoder, restore=True)
        return book

    @classmethod
    def from_state_dict(cls, state: dict, source: str = "<state>") -> TokenBook:
        """Rebuilds a book from :meth:`state_dict`, validating it.

        Raises:
            ValueError: for a foreign or inconsistent state, or another format version.
        """
        if not isinstance(state, dict) or state.get("kind") != _KIND:
            raise ValueError(f"{source} is not a TokenBook (expected kind {_KIND!r}).")
        version = state.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(
                f"{source} has TokenBook format version {version!r}; this library reads "
                f"version {FORMAT_VERSION}. Refit the tokens."
            )
        required = ("K", "centroid_tasks", "centroid_values", "labels", "task_ids", "demo_index",
                    "embeddings", "fitted", "encoder_config", "encoder_state", "seed", "per_task")
        missing = [k for k in required if k not in state]
        if missing:
            raise ValueError(f"{source} is an incomplete TokenBook: missing {missing}.")
        book = cls(
            K=int(state["K"]),
            centroids={int(t): c for t, c in zip(state["centroid_tasks"], state["centroid_values"])},
            labels=state["labels"],
            task_ids=state["task_ids"],
            demo_index=state["demo_index"],
            embeddings=state["embeddings"],
            fitted=state["fitted"],
            encoder_config=json.loads(state["encoder_config"]),
            encoder_state=state["encoder_state"],
            seed=int(state["seed"]),
            per_task=bool(state["per_task"]),
            suite=state.get("suite"),
            task_names=state.get("task_names"),
            selection=json.loads(state["selection"]) if state.get("selection") is not None else None,
        )
        book._validate(source)
        return book

    def _validate(self, source: str) -> None:
        m = self.labels.shape[0]
        for name in ("task_ids", "demo_index", "fitted"):
            if getattr(self, name).shape != (m,):
                raise ValueError(f"{source}: {name} has shape {tuple(getattr(self, name).shape)}; expected ({m},).")
        if self.embeddings.ndim != 2 or self.embeddings.shape[0] != m:
            raise ValueError(f"{source}: embeddings have shape {tuple(self.embeddings.shape)}; expected ({m}, D).")
        for t, c in self.centroids.items():
            if c.ndim != 2 or c.shape[1] != self.embedding_dim or c.shape[0] < 1:
                raise ValueError(
                    f"{source}: centroids of task {t} have shape {tuple(c.shape)}; "
                    f"expected (k, {self.embedding_dim})."
                )
            if c.shape[0] > self.K:
                raise ValueError(f"{source}: task {t} has {c.shape[0]} tokens, more than K={self.K}.")

    def check_encoder(self, encoder: TrajectoryEncoder, restore: bool = False) -> None:
        """Raises ``ValueError`` unless ``encoder`` makes this book's embedding space.

        Args:
            encoder: the encoder to check.
            restore: first load the book's fitted normalisation into the encoder.
        """
        ours, theirs = self.encoder_config, _json_normal(encoder.config)
        if ours != theirs:
            diff = "; ".join(_config_diff(ours, theirs))
            raise ValueError(
                f"This TokenBook was fitted with another encoder configuration ({diff}). "
                "Use the encoder it was fitted with, or refit the tokens."
            )
        if restore and self.encoder_state is not None and hasattr(encoder, "load_fit_state"):
            encoder.load_fit_state(self.encoder_state)
        dim = encoder.embedding_dim
        if dim != self.embedding_dim:
            raise ValueError(
                f"The encoder makes {dim}-dimensional embeddings; this TokenBook has "
                f"{self.embedding_dim}-dimensional centroids."
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TokenBook):
            return NotImplemented
        return _same(self.state_dict(), other.state_dict())

    __hash__ = None  # mutable, like a dict

    def __repr__(self) -> str:
        return (
            f"TokenBook(K={self.K}, tasks={self.tasks}, tokens="
            f"{[self.num_tokens(t) for t in self.tasks]}, D={self.embedding_dim}, "
            f"demos={self.labels.shape[0]}, seed={self.seed}, encoder={self.encoder_config.get('name')})"
        )


def _task_seed(seed: int, task: int) -> int:
    # independent, reproducible streams per task: one task's clusters do not shift when
    # another task is added to the dataset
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
) -> TokenBook:
    """Fits exploration tokens: embeds the demos, then K-means per task (sklearn).

    The encoder is fitted on the demos first (its per-task normalisation); the book
    keeps its config and fitted state, so the same embedding space can be rebuilt
    from the file alone (:meth:`TokenBook.load`).

    **Per-task K and features.** ``K="auto"`` chooses each task's number of tokens in
    ``2 .. K_max`` by silhouette; ``features="auto"`` chooses each task's weighting of the
    encoder's feature blocks (drop a block, or balance the blocks' variances) by
    silhouette gain over a Gaussian reference. The rule and its tie-breaking are in
    :mod:`~torchrl_extoken.tokens.auto`; true modes are never read. The book's ``K`` is
    then the largest task's count, :meth:`TokenBook.num_tokens` each task's,
    :meth:`TokenBook.token_mask` the mask to hand to every token draw
    (:class:`~torchrl_extoken.transforms.ExplorationTokenTransform`,
    :class:`~torchrl_extoken.training.StepPlanner`,
    :class:`~torchrl_extoken.modules.TokenSelector`), and ``selection`` the scores. The
    chosen feature weights are fitted state of the encoder
    (:meth:`~.encoders.StatePathEncoder.set_task_feature_weights`), saved with the book,
    so ``book.assign(encoder(td), task)`` embeds new trajectories the same way. An integer
    ``K`` with ``features=None`` (the defaults) fits exactly as before.

    Args:
        dataset: a :class:`~torchrl_extoken.envs.demos.DemoDataset` (or any object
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
        n_reference: Gaussian reference clouds per silhouette reference
            (``features="auto"``).

    Returns:
        the :class:`TokenBook`.

    Raises:
        ValueError: for ``K < 1`` or a string other than ``"auto"``, ``K_max < 2`` (or
            ``K_max`` with an integer ``K``), ``features`` other than ``None``/``"auto"``,
            ``features="auto"`` with an encoder without feature blocks or with
            ``per_task=False``, unknown task ids, a task without demos to fit on, NaN or
            infinite embeddings, or embeddings constant over all demos.

    Example:
        >>> from torchrl_extoken.envs.demos import generate_demos
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
        >>> book = fit_tokens(ds, StatePathEncoder(frame="task"), K=3, seed=0)
        >>> book == fit_tokens(ds, StatePathEncoder(frame="task"), K=3, seed=0)
        True
        >>> auto = fit_tokens(ds, K="auto", features="auto", K_max=4, seed=0)
        >>> 2 <= auto.num_tokens(0) <= 4, auto.selection["tasks"]["0"]["k"] == auto.num_tokens(0)
        (True, True)
    """
    if isinstance(dataset, TensorDictBase):
        td, meta = dataset, {}
    elif hasattr(dataset, "td"):
        td, meta = dataset.td, dict(getattr(dataset, "meta", None) or {})
    else:
        raise TypeError(
            f"dataset must be a DemoDataset (with .td) or a TensorDict, got {type(dataset).__name__}."
        )
    auto_k = isinstance(K, str)
    if auto_k and K != AUTO:
        raise ValueError(f"K must be an integer >= 1 or {AUTO!r}, got {K!r}.")
    if not auto_k:
        K = check_int("K", K)
        if K_max is not None:
            raise ValueError(f"K_max={K_max!r} is only used with K={AUTO!r}; got K={K}.")
    else:
        K_max = check_int("K_max", DEFAULT_K_MAX if K_max is None else K_max, low=2)
    if features not in (None, AUTO):
        raise ValueError(f"features must be None (the encoder's own) or {AUTO!r}, got {features!r}.")
    n_reference = check_int("n_reference", n_reference)
    encoder = StatePathEncoder() if encoder is None else encoder
    check_encoder_type(encoder)
    if features == AUTO:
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
    if len(td.batch_size) != 1 or td.batch_size[0] == 0:
        raise ValueError(f"Expected a non-empty demo TensorDict with batch [D], got {td.batch_size}.")
    all_tasks = _get(td, task_key, "task id").reshape(-1).long()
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
        fitted = _get(td, success_key, "success").reshape(-1).bool()[rows]
    else:
        fitted = torch.ones(rows.numel(), dtype=torch.bool)
    for t in tasks:
        if not fitted[task_ids == t].any():
            raise ValueError(
                f"Task {t} has no successful demos to fit tokens on; expected at least one "
                "(or pass success_only=False)."
            )

    sub = td[rows]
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

    k_of = {g: K for g in groups}
    selection = None
    if auto_k or features == AUTO:
        feature_groups = encoder.feature_groups() if features == AUTO else None
        choices = {g: choose_tokens(x[fit_rows[g]], K=K, K_max=K_max or 0, groups=feature_groups,
                                    seed=_task_seed(seed, g), n_init=n_init,
                                    n_reference=n_reference, what=what(g))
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
            "tasks": {str(int(g)): c.record for g, c in choices.items()},
        }
    centroids = {}
    for g in groups:
        centroids[int(g)] = _cluster(x[fit_rows[g]], k_of[g], _task_seed(seed, g), n_init, what(g))

    book = TokenBook(
        K=max(k_of.values()) if auto_k else K,
        centroids=centroids,
        labels=torch.zeros(rows.numel(), dtype=torch.int64),
        task_ids=task_ids.clone(),
        demo_index=rows.clone(),
        embeddings=emb,
        fitted=fitted.clone(),
        encoder_config=_json_normal(encoder.config),
        encoder_state=encoder.fit_state() if hasattr(encoder, "fit_state") else None,
        seed=int(seed),
        per_task=bool(per_task),
        suite=meta.get("suite"),
        task_names=list(names) if names else None,
        selection=selection,
    )
    book.labels = book.assign(emb, task_ids)
    return book


def book_encoder(book: TokenBook, encoder: TrajectoryEncoder | None = None) -> TrajectoryEncoder:
    """The fitted encoder of a book's embedding space, so ``book.assign(encoder(td), task)``
    is meaningful.

    Without ``encoder``, a :class:`StatePathEncoder` is rebuilt from the book's own
    ``encoder_config`` (:meth:`StatePathEncoder.from_config`: a book fitted before the
    ``resample`` option keeps its time resampling). Either way the encoder is checked
    against the book and gets the book's fitted normalisation.

    Args:
        book (TokenBook): the fitted book.
        encoder (TrajectoryEncoder, optional): the encoder the book was fitted with;
            required for books of any other encoder class.

    Raises:
        ValueError: for a book of another encoder class without ``encoder``, or an
            encoder whose configuration differs from the book's.

    Example:
        >>> from torchrl_extoken.envs.demos import generate_demos
        >>> ds = generate_demos("spatial", demos_per_task=4, tasks=[0], progress=False)
        >>> book = fit_tokens(ds, K=2)
        >>> bool((book.assign(book_encoder(book)(ds.td), 0) == book.labels).all())
        True
    """
    if encoder is None:
        name = book.encoder_config.get("name")
        if name != StatePathEncoder.__name__:
            raise ValueError(f"This TokenBook was fitted with encoder {name!r}; only "
                             "StatePathEncoder is rebuilt from a book's config: pass the fitted "
                             "encoder as encoder=.")
        encoder = StatePathEncoder.from_config(book.encoder_config)
    book.check_encoder(encoder, restore=True)
    return encoder
