"""The warm-up subset: a few demos per token, each labelled with its token.

Token-conditioned SFT on this subset (:func:`torchrl_extoken.training.warmup`) teaches the policy what each token means, and the
selector's cross-entropy warm-up learns (initial observation -> token) from it.
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey

from ..validation import check_int
from .book import TokenBook, TokenWarning
from .quality import cluster_modes

__all__ = ["warmup_subset", "default_warmup_per_cluster", "fallback_relabels",
           "DEFAULT_WARMUP_PER_CLUSTER"]

#: the paper's demos per token, for suites that do not say otherwise
DEFAULT_WARMUP_PER_CLUSTER = 2


def default_warmup_per_cluster(suite: str | None) -> int:
    """Demos per token for a suite: its ``warmup_per_cluster`` (2, and 6 for ``long``).

    Example:
        >>> default_warmup_per_cluster("long"), default_warmup_per_cluster("spatial")
        (6, 2)
    """
    if suite is None:
        return DEFAULT_WARMUP_PER_CLUSTER
    from ..envs.suite.suites import SUITES, get_suite

    if suite not in SUITES:
        return DEFAULT_WARMUP_PER_CLUSTER
    return int(get_suite(suite).warmup_per_cluster)


def warmup_subset(
    book: TokenBook,
    n_per_cluster: int | None = None,
    *,
    dataset=None,
    token_key: NestedKey = "exploration_token",
    steps_key: NestedKey = "steps",
) -> TensorDict:
    """Picks ``n_per_cluster`` demos from every cluster of every task, labelled with their token.

    The demos picked are the ones *closest to their cluster's centroid* (Euclidean, in
    the book's embedding space): the most typical examples of each behaviour, not
    outliers. Only demos the clusters were fitted on (``book.fitted``, by default the
    successful ones) are eligible. Ties are broken by the lower demo index, so the
    choice is deterministic. A cluster with fewer eligible demos gives all it has
    (with a :class:`~.book.TokenWarning`).

    Args:
        book: the fitted :class:`~.book.TokenBook`.
        n_per_cluster: demos per token; default: the book's suite's
            ``warmup_per_cluster`` (2, and 6 for ``long``, as in the paper), else 2.

    Keyword Args:
        dataset: the demo dataset the book was fitted on. If given, the selected demos
            themselves are returned (a materialised copy of ``dataset.td[index]``) with
            the token written at ``token_key`` (``[M]``) and, per step, at
            ``(steps_key, token_key)`` (``[M, T, 1]``, as the env's token entry).
        token_key: where the token goes.
        steps_key: the per-step sub-TensorDict of the demos.

    Returns:
        a TensorDict with batch ``[M]``, ordered by task, token, then distance, holding
        ``"demo_index"`` (row in the dataset), ``"task_id"``, ``token_key`` and
        ``"distance"`` (to the centroid), plus the demos' own entries if ``dataset``
        is given.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=8, tasks=[0], progress=False)
        >>> sub = warmup_subset(fit_tokens(ds, K=2, seed=0), dataset=ds)
        >>> sub.batch_size, sub["exploration_token"].tolist()
        (torch.Size([4]), [0, 0, 1, 1])
    """
    if n_per_cluster is None:
        n_per_cluster = default_warmup_per_cluster(book.suite)
    n_per_cluster = check_int("n_per_cluster", n_per_cluster)
    emb = book.embeddings.double()
    picked, short = [], []
    for task in book.tasks:
        centroids = book.task_centroids(task)
        for token in range(centroids.shape[0]):
            members = torch.nonzero(
                (book.task_ids == task) & (book.labels == token) & book.fitted
            ).flatten()
            if members.numel() < n_per_cluster:
                short.append((task, token, members.numel()))
            dist = torch.linalg.vector_norm(emb[members] - centroids[token], dim=1)
            # stable sort on distance: equal distances keep the lower book row first,
            # and book rows follow dataset order
            order = torch.sort(dist, stable=True).indices[:n_per_cluster]
            for i in order.tolist():
                picked.append((members[i].item(), task, token, dist[i].item()))
    if short:
        warnings.warn(
            f"Clusters (task, token, demos) {short[:10]} have fewer than {n_per_cluster} "
            "eligible demos; all of theirs are used.",
            TokenWarning, stacklevel=2,
        )
    rows = torch.tensor([p[0] for p in picked], dtype=torch.int64)
    out = TensorDict(
        {
            "demo_index": book.demo_index[rows],
            "task_id": torch.tensor([p[1] for p in picked], dtype=torch.int64),
            token_key: torch.tensor([p[2] for p in picked], dtype=torch.int64),
            "distance": torch.tensor([p[3] for p in picked], dtype=torch.float64),
        },
        batch_size=[len(picked)],
    )
    if dataset is None:
        return out
    td = dataset.td if hasattr(dataset, "td") else dataset
    n = int(td.batch_size[0])
    if int(book.demo_index.max()) >= n:
        raise ValueError(
            f"The book indexes demo {int(book.demo_index.max())} but the dataset has {n} demos; "
            "pass the dataset the book was fitted on."
        )
    demos = td[out["demo_index"]].clone()
    if "task_id" in demos.keys() and not torch.equal(
        demos.get("task_id").reshape(-1).long(), out["task_id"]
    ):
        raise ValueError("The dataset's task ids do not match the book's: pass the dataset it was fitted on.")
    demos.set(token_key, out[token_key])
    demos.set("demo_index", out["demo_index"])
    demos.set("distance", out["distance"])
    if steps_key in demos.keys():
        steps = demos.get(steps_key)
        tok = out[token_key].view(-1, *([1] * (len(steps.batch_size) - 1)), 1)
        steps.set(token_key, tok.expand(*steps.batch_size, 1).clone())
    return demos


def fallback_relabels(
    book: TokenBook,
    dataset,
    *,
    mode_key: NestedKey = "mode",
    init_key: NestedKey = "init_id",
    token_key: NestedKey = "exploration_token",
) -> TensorDict:
    """Extra (demo, token) pairs that teach each token a fallback where its mode was not shown.

    A token stands for a mode (its cluster's majority expert mode,
    :func:`~.quality.cluster_modes`). From an init state where that mode was never
    demonstrated, token-conditioned SFT has no sample with that token, so a token drawn
    there (uniform exploration draws one often: a route task's wall blocks one or two of
    its three modes) asks for a behaviour the policy never saw. These pairs label every
    successful demo from such an init state with each such token as well: "where your
    mode is not shown, do what the demos from here do".

    The demos must show every feasible mode of each init state they start from
    (``generate_demos(modes="all")``): with one sampled mode per state, a feasible mode
    that happened not to be drawn would be read as blocked.

    Args:
        book (TokenBook): the tokens.
        dataset: the :class:`~torchrl_extoken.envs.dataset.DemoDataset` the book was fitted
            on, generated with ``modes="all"``.

    Keyword Args:
        mode_key, init_key: the demos' mode and init-state entries.
        token_key: where the relabelled token goes.

    Returns:
        a TensorDict ``[R]``: ``"demo_index"`` (dataset row), ``"task_id"`` and
        ``token_key``, ordered by task, init state, demo, token.

    Raises:
        ValueError: for a dataset not generated with ``modes="all"``.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=12, tasks=[0], modes="all",
        ...                     progress=False)
        >>> extra = fallback_relabels(fit_tokens(ds, K=3, seed=0), ds)
        >>> bool((extra["task_id"] == 0).all()), extra.batch_size[0] > 0
        (True, True)
    """
    modes_used = getattr(dataset, "meta", {}).get("modes")
    if modes_used != "all":
        raise ValueError(
            f"fallback_relabels() reads the modes demonstrated from each init state as its "
            f"feasible modes, which needs demos generated with modes='all'; got demos with "
            f"modes={modes_used!r}."
        )
    td = dataset.td
    meaning = cluster_modes(book, dataset, mode_key=mode_key)
    modes = td.get(mode_key).reshape(-1).long()
    inits = td.get(init_key).reshape(-1).long()
    tasks = td.get("task_id").reshape(-1).long()
    ok = td.get("success").reshape(-1).bool()
    rows, task_of, token_of = [], [], []
    for t in book.tasks:
        token_modes = meaning[int(t)]
        for init in torch.unique(inits[(tasks == t) & ok]).tolist():
            here = torch.nonzero((tasks == t) & (inits == init) & ok).flatten()
            shown = set(modes[here].tolist())
            missing = [k for k, m in enumerate(token_modes.tolist()) if m >= 0 and m not in shown]
            for d in here.tolist():
                for k in missing:
                    rows.append(d)
                    task_of.append(int(t))
                    token_of.append(k)
    return TensorDict(
        {"demo_index": torch.tensor(rows, dtype=torch.int64),
         "task_id": torch.tensor(task_of, dtype=torch.int64),
         token_key: torch.tensor(token_of, dtype=torch.int64)},
        batch_size=[len(rows)],
    )
