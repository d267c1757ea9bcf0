"""The TokenBook: per-task centroids of the demos' embeddings, and every demo's token.

A token is a cluster of one task's demos: token ``k`` of task ``t`` means "behave like
the demos of cluster ``k`` of task ``t``". The book is built by
:func:`~torchrl_extoken.tokens.fitting.fit_tokens` (per-task K-means; its fallbacks and
``K="auto"`` / ``features="auto"`` are documented there).

A task may have fewer than ``K`` tokens: :meth:`TokenBook.num_tokens` says how many,
token ids of a task are always ``0 .. num_tokens - 1``, ordered by cluster size (token
0 is the largest cluster of its task), and :meth:`TokenBook.token_mask` says which
exist. ``selection`` records how a ``K="auto"`` / ``features="auto"`` book chose them.
:func:`book_encoder` rebuilds the fitted encoder of a book's embedding space.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import torch

from ..utils import atomic_write, load_torch_file
from .encoders import TrajectoryEncoder
from .normalize import ALL_TASKS
from .state_path import StatePathEncoder

__all__ = ["TokenBook", "TokenWarning", "book_encoder", "canonical_config", "FORMAT_VERSION"]

#: version of the file format written by :meth:`TokenBook.save`
FORMAT_VERSION = 1
_KIND = "torchrl_extoken.TokenBook"


class TokenWarning(UserWarning):
    """A documented fallback in token fitting (adaptive K, duplicates, empty clusters)."""


def canonical_config(config: dict) -> dict:
    """An encoder's ``config`` as the JSON data a :class:`TokenBook` stores and compares.

    Keys are sorted and tuples become lists, so a config compares equal to itself after
    a save and a load.

    Raises:
        TypeError: for a config that is not JSON-serialisable.

    Example:
        >>> canonical_config({"b": (1, 2), "a": "x"})
        {'a': 'x', 'b': [1, 2]}
    """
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
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens.fitting import fit_tokens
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
            >>> from torchrl_extoken.envs import generate_demos
            >>> from torchrl_extoken.tokens.fitting import fit_tokens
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
            >>> from torchrl_extoken.envs import generate_demos
            >>> from torchrl_extoken.tokens.fitting import fit_tokens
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
        ``features="auto"``; a fixed-K book's state has no such entry.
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
            >>> from torchrl_extoken.envs import generate_demos
            >>> from torchrl_extoken.tokens.fitting import fit_tokens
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
            >>> from torchrl_extoken.envs import generate_demos
            >>> from torchrl_extoken.tokens.fitting import fit_tokens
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
        ours, theirs = self.encoder_config, canonical_config(encoder.config)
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


def book_encoder(book: TokenBook, encoder: TrajectoryEncoder | None = None) -> TrajectoryEncoder:
    """The fitted encoder of a book's embedding space, so ``book.assign(encoder(td), task)``
    is meaningful.

    Without ``encoder``, a :class:`StatePathEncoder` is rebuilt from the book's own
    ``encoder_config`` (:meth:`StatePathEncoder.from_config`: a config without ``resample`` is
    time resampling). Either way the encoder is checked
    against the book and gets the book's fitted normalisation.

    Args:
        book (TokenBook): the fitted book.
        encoder (TrajectoryEncoder, optional): the encoder the book was fitted with;
            required for books of any other encoder class.

    Raises:
        ValueError: for a book of another encoder class without ``encoder``, or an
            encoder whose configuration differs from the book's.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens.fitting import fit_tokens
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
