"""Diversity of a group of rollouts: embedding similarity, mode entropy, diverse subsets.

GRPO samples a group of rollouts per init state; ExToken's claim is that tokens make the
group *behave* differently. Two measures, both within groups (one group per init state,
so the layout's own variety does not count as diversity):

* :func:`mean_pairwise_similarity`: mean cosine similarity of trajectory embeddings
  (e.g. a fitted :class:`~torchrl_extoken.tokens.StatePathEncoder` applied to
  :meth:`~torchrl_extoken.evaluation.EvalResult.trajectories`); lower is more diverse;
* :func:`mode_entropy`: entropy of the executed modes (token assignments or expert modes).

:func:`farthest_point_subset` picks a diverse subset of a larger group (the "diverse-B
out of 2B" baseline) and :func:`random_subset` the matching random one.
"""

from __future__ import annotations

import numpy as np
import torch

from ..validation import check_int, check_one_of
from ._inputs import as_labels, as_matrix

__all__ = ["mean_pairwise_similarity", "mode_entropy", "farthest_point_subset", "random_subset"]


def _unit_rows(x: np.ndarray, what: str) -> np.ndarray:
    norms = np.linalg.norm(x, axis=1)
    if (norms == 0).any():
        raise ValueError(f"{what}: cosine similarity is undefined for zero vectors (rows "
                         f"{np.flatnonzero(norms == 0)[:10].tolist()}).")
    return x / norms[:, None]


def _groups_of(groups, n: int) -> np.ndarray:
    return np.zeros(n, dtype=np.int64) if groups is None else as_labels(groups, "groups", n)


def mean_pairwise_similarity(embeddings, groups=None) -> float:
    """Mean cosine similarity over the pairs of rows within each group, averaged over groups.

    For each group, the mean of ``cos(e_i, e_j)`` over its unordered pairs ``i < j``;
    then the unweighted mean over groups, so every init state counts alike whatever its
    group size. Groups with a single row have no pair and are left out. 1 means every
    rollout of a group is the same (up to scale), lower is more diverse.

    Args:
        embeddings: ``[N, D]`` trajectory embeddings (no zero rows).
        groups: ``[N]`` (or ``[N, 1]``) integer group ids, e.g. the init state of each
            rollout; default: one group.

    Returns:
        the mean similarity, in ``[-1, 1]``.

    Raises:
        ValueError: if no group has two rows.

    Example:
        >>> e = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        >>> mean_pairwise_similarity(e, groups=[0, 0, 1, 1])  # (1 + 0) / 2
        0.5
    """
    x = _unit_rows(as_matrix(embeddings, "embeddings"), "mean_pairwise_similarity()")
    g = _groups_of(groups, x.shape[0])
    per_group = []
    for label in np.unique(g):
        rows = x[g == label]
        m = rows.shape[0]
        if m < 2:
            continue
        sim = rows @ rows.T
        # the sum over i != j counts each unordered pair twice
        per_group.append((sim.sum() - np.trace(sim)) / (m * (m - 1)))
    if not per_group:
        raise ValueError("mean_pairwise_similarity() needs a group with at least two rows.")
    return float(np.clip(np.mean(per_group), -1.0, 1.0))


def mode_entropy(modes, groups=None, *, unit: str = "nats") -> float:
    """Shannon entropy of the executed modes within each group, averaged over groups.

    For each group (init state), ``H = -sum_m p_m log p_m`` over the empirical frequency
    ``p_m`` of each mode among its rollouts; then the unweighted mean over groups. 0 means
    every rollout of an init state ran the same mode; the maximum is ``log(M)`` for ``M``
    modes seen equally often (``log2(M)`` in bits). This is the plug-in estimate: with few
    rollouts per group it is biased low.

    Args:
        modes: ``[N]`` integer mode of each rollout (e.g. the token a
            :class:`~torchrl_extoken.tokens.TokenBook` assigns to its path, or the
            expert's mode).
        groups: ``[N]`` integer group ids; default: one group.

    Keyword Args:
        unit (str): ``"nats"`` (natural log, the default) or ``"bits"`` (log base 2).

    Example:
        >>> mode_entropy([0, 1, 0, 0], groups=[0, 0, 1, 1], unit="bits")  # (1 + 0) / 2
        0.5
    """
    check_one_of("unit", unit, ("nats", "bits"))
    m = as_labels(modes, "modes")
    if m.size == 0:
        raise ValueError("mode_entropy() needs at least one mode.")
    g = _groups_of(groups, m.size)
    log = np.log2 if unit == "bits" else np.log
    per_group = []
    for label in np.unique(g):
        _, counts = np.unique(m[g == label], return_counts=True)
        p = counts / counts.sum()
        per_group.append(float(-(p * log(p)).sum()))
    return float(np.mean(per_group)) + 0.0  # + 0.0: no "-0.0" for a single mode


def _check_k(k, g: np.ndarray) -> int:
    k = check_int("k", k)
    labels, counts = np.unique(g, return_counts=True)
    small = labels[counts < k]
    if small.size:
        raise ValueError(f"k={k} is more than the rows of group(s) {small[:10].tolist()} "
                         f"(smallest has {counts.min()}).")
    return k


def farthest_point_subset(embeddings, k: int, groups=None, seed: int = 0) -> torch.Tensor:
    """Greedy farthest-point selection of ``k`` rows within each group (cosine distance).

    Per group: the first row is drawn uniformly at random (``numpy.random.default_rng(seed)``,
    one draw per group in ascending group id); each next row is the one whose smallest
    cosine distance ``1 - cos`` to the rows already chosen is the largest (ties: the lowest
    index). The same inputs and seed give the same subset. It is the standard 2-approximation
    of the max-min-distance subset, and uses the distance :func:`mean_pairwise_similarity`
    measures.

    Args:
        embeddings: ``[N, D]`` embeddings (no zero rows).
        k (int): rows to keep per group (every group needs at least ``k``).
        groups: ``[N]`` integer group ids; default: one group.
        seed (int): seeds the first row of each group. Defaults to ``0``.

    Returns:
        int64 ``[n_groups * k]`` row indices, group by group in ascending group id, each
        group's in selection order.

    Example:
        >>> e = torch.tensor([[1.0, 0.0], [0.99, 0.1], [0.0, 1.0], [0.1, 0.99]])
        >>> sorted(farthest_point_subset(e, 2).tolist()) in ([0, 2], [0, 3], [1, 2], [1, 3])
        True
    """
    x = _unit_rows(as_matrix(embeddings, "embeddings"), "farthest_point_subset()")
    g = _groups_of(groups, x.shape[0])
    k = _check_k(k, g)
    rng = np.random.default_rng(check_int("seed", seed, low=0))
    chosen = []
    for label in np.unique(g):
        rows = np.flatnonzero(g == label)
        dist = 1.0 - x[rows] @ x[rows].T  # [m, m] cosine distances within the group
        picked = [int(rng.integers(rows.size))]
        nearest = dist[picked[0]].copy()  # each row's distance to the chosen set
        for _ in range(k - 1):
            nearest[picked] = -np.inf  # never pick a row twice (duplicates have distance 0)
            nxt = int(np.argmax(nearest))
            picked.append(nxt)
            nearest = np.minimum(nearest, dist[nxt])
        chosen.extend(rows[picked].tolist())
    return torch.tensor(chosen, dtype=torch.int64)


def random_subset(items, k: int, groups=None, seed: int = 0) -> torch.Tensor:
    """``k`` rows per group drawn uniformly without replacement: the baseline for :func:`farthest_point_subset`.

    Args:
        items: the rows (``[N, ...]``, only ``N`` is read) or ``N`` as an int, so it takes
            the same first argument as :func:`farthest_point_subset`.
        k (int): rows to keep per group (every group needs at least ``k``).
        groups: ``[N]`` integer group ids; default: one group.
        seed (int): ``numpy.random.default_rng`` seed. Defaults to ``0``.

    Returns:
        int64 ``[n_groups * k]`` row indices, group by group in ascending group id.

    Example:
        >>> random_subset(6, 2, groups=[0, 0, 0, 1, 1, 1]).shape
        torch.Size([4])
    """
    if isinstance(items, int) and not isinstance(items, bool):
        n = check_int("items", items)
    else:
        n = len(items)
    g = _groups_of(groups, n)
    k = _check_k(k, g)
    rng = np.random.default_rng(check_int("seed", seed, low=0))
    chosen = []
    for label in np.unique(g):
        rows = np.flatnonzero(g == label)
        chosen.extend(rng.choice(rows, size=k, replace=False).tolist())
    return torch.tensor(chosen, dtype=torch.int64)
