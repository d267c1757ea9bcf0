"""Unsupervised choice of each task's number of tokens and feature weighting.

``fit_tokens(..., K="auto", features="auto")`` uses these functions: a task nobody tuned
the encoder for gets its own ``K`` and its own weighting of the encoder's feature blocks
(``ee``, ``gripper``, ``objects`` of :class:`~.encoders.StatePathEncoder`), chosen from
its demos alone. True modes are never read.

**The criterion: silhouette.** A clustering of ``n`` embeddings into ``k`` clusters
(K-means, as for the tokens) scores its mean silhouette (sklearn's
``silhouette_score``, Euclidean, in ``[-1, 1]``): how much closer each demo is to its
own cluster than to the next one.

**Comparable across feature spaces: minus a reference.** Silhouettes of different
feature spaces are not comparable: a space with few effective dimensions or one long
axis scores high without any cluster structure (a 1-D uniform spread split in two
scores about 0.6). So a candidate space ``c`` is scored by its *silhouette gain* at
``k``, ``gain(c, k) = silhouette(c, k) - reference(c, k)``, where ``reference(c, k)`` is
the mean silhouette of K-means with ``k`` clusters on ``n_reference`` Gaussian clouds of
the same size and the same principal-component variances as the task's embeddings in
``c``: what any cloud of that shape scores, clusters or not.

**The rule** (one task; ``ks = 2 .. min(K_max, n - 1)``):

1. *Features* (``features="auto"``): the candidates are every subset of the task's
   varying feature blocks that contains the first of them (``ee`` for the default
   encoder: the end-effector path is the behaviour itself; the gripper signal is nearly
   binary and untouched objects are all zeros, so on their own they form clusters of
   artefacts), each block weighted as the encoder weights it (``"encoder"``) and, for
   two or more blocks, also with every block scaled to the same total variance
   (``"balanced"``, so that a block of few features such as the gripper counts as much
   as the end-effector). The candidate with the largest ``max_k gain(c, k)`` wins (with
   an integer ``K``: the largest ``gain(c, K)``). Ties go to fewer blocks, then to
   ``"encoder"``, then to the earlier candidate.
2. *K* (``K="auto"``): in the chosen space (the encoder's own with ``features=None``), the
   ``k`` of the largest silhouette (one space: no reference needed). Ties go to the
   smaller ``k``.

A task with fewer than 3 fitted demos (or fewer than 3 distinct embeddings) has no
silhouette to compare: it gets ``k = min(2, n_distinct)`` tokens and a
:class:`~.book.TokenWarning`. Every K-means and every reference cloud is seeded from
``(seed, task)``: same seed, same demos, same choice.

Measured on the embedded suite (``benchmarks/auto_tokens.py``,
``results/auto_tokens.md``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings

import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.metrics import silhouette_score

__all__ = [
    "AUTO",
    "DEFAULT_K_MAX",
    "DEFAULT_N_REFERENCE",
    "WEIGHTINGS",
    "FeatureCandidate",
    "TaskChoice",
    "feature_candidates",
    "silhouette_gain",
    "choose_tokens",
]

#: the value of ``K`` / ``features`` that asks :func:`~.book.fit_tokens` to choose
AUTO = "auto"
#: the largest K tried by ``K="auto"`` unless ``K_max`` is given (the default fixed K)
DEFAULT_K_MAX = 6
#: Gaussian reference clouds per silhouette reference
DEFAULT_N_REFERENCE = 10
#: how a multi-block candidate weights its blocks
WEIGHTINGS = ("encoder", "balanced")
_EPS = 1e-12


@dataclasses.dataclass(frozen=True)
class FeatureCandidate:
    """One candidate feature space of a task: which blocks, weighted how.

    Attributes:
        blocks (tuple of str): the feature blocks kept (in the encoder's order).
        weighting (str): ``"encoder"`` or ``"balanced"`` (see :mod:`.auto`).
        weights (dict): block name to its multiplier on the encoder's embedding (0 for a
            dropped block); all ones for the encoder's own space.

    Example:
        >>> c = FeatureCandidate(("ee",), "encoder", {"ee": 1.0, "gripper": 0.0})
        >>> c.name, c.is_identity
        ('ee/encoder', False)
    """

    blocks: tuple[str, ...]
    weighting: str
    weights: dict

    @property
    def name(self) -> str:
        """``"ee+gripper/balanced"``-style label."""
        return "+".join(self.blocks) + "/" + self.weighting

    @property
    def is_identity(self) -> bool:
        """Whether this is the encoder's own embedding (every weight 1)."""
        return all(w == 1.0 for w in self.weights.values())


@dataclasses.dataclass
class TaskChoice:
    """What :func:`choose_tokens` chose for one task.

    Attributes:
        k (int): the task's number of tokens.
        candidate (FeatureCandidate or None): the feature space (``None``: the encoder's
            own, ``features=None``).
        record (dict): JSON-serialisable scores behind the choice (kept in the TokenBook).

    Example:
        >>> TaskChoice(3, None, {"k": 3}).k
        3
    """

    k: int
    candidate: FeatureCandidate | None
    record: dict


def _block_variances(x: np.ndarray, groups: dict[str, np.ndarray]) -> dict[str, float]:
    centred = x - x.mean(0)
    return {name: float((centred[:, cols] ** 2).sum()) for name, cols in groups.items()}


def feature_candidates(x, groups: dict) -> list[FeatureCandidate]:
    """The candidate feature spaces of one task's embeddings (rule step 1 of :mod:`.auto`).

    Args:
        x: the task's embeddings ``[n, D]`` (the encoder's output).
        groups (dict): block name to its column indices in ``x``, in the encoder's order
            (:meth:`~.encoders.StatePathEncoder.feature_groups`).

    Returns:
        the candidates; the one of every varying block with the encoder's weights is the
        encoder's own space (a block that does not vary within the task is all zeros and
        keeps weight 1, whatever the candidate).

    Example:
        >>> x = torch.randn(8, 4, generator=torch.Generator().manual_seed(0))
        >>> groups = {"ee": torch.tensor([0, 1]), "gripper": torch.tensor([2]),
        ...           "objects": torch.tensor([3])}
        >>> [c.name for c in feature_candidates(x, groups)][:3]
        ['ee/encoder', 'ee+gripper/encoder', 'ee+gripper/balanced']
    """
    x = torch.as_tensor(x, dtype=torch.float64).numpy()
    groups = {name: np.asarray(cols, dtype=np.int64) for name, cols in groups.items()}
    var = _block_variances(x, groups)
    varying = [name for name in groups if groups[name].size and var[name] > _EPS]
    if not varying:
        return []
    anchor, rest = varying[0], varying[1:]
    # a block that does not vary is all zeros after the encoder's centring: its weight
    # changes nothing, so it keeps 1 (and the all-varying-blocks candidate is the identity)
    constant = {name: 1.0 for name in groups if name not in varying}
    out = []
    for r in range(len(rest) + 1):
        for extra in itertools.combinations(rest, r):
            blocks = (anchor, *extra)
            base = {name: constant.get(name, 1.0 if name in blocks else 0.0) for name in groups}
            out.append(FeatureCandidate(blocks, "encoder", base))
            if len(blocks) > 1:
                # every kept block gets the same share of the kept total variance
                total = sum(var[b] for b in blocks)
                bal = {name: constant.get(name, 0.0) for name in groups}
                for b in blocks:
                    bal[b] = math.sqrt(total / (len(blocks) * var[b]))
                out.append(FeatureCandidate(blocks, "balanced", bal))
    return out


def _space(x: np.ndarray, groups: dict[str, np.ndarray], weights: dict) -> np.ndarray:
    """The candidate's embeddings in principal-component coordinates (exact distances)."""
    cols = [x[:, groups[name]] * w for name, w in weights.items() if w > 0]
    z = np.concatenate(cols, axis=1)
    z = z - z.mean(0)
    u, s, _ = np.linalg.svd(z, full_matrices=False)
    keep = s > 1e-9 * max(float(s[0]) if s.size else 0.0, _EPS)
    return u[:, keep] * s[keep]


def _silhouette(z: np.ndarray, k: int, seed: int, n_init: int) -> float:
    labels = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(z).labels_
    if np.unique(labels).size < 2:
        return -1.0
    return float(silhouette_score(z, labels))


def silhouette_gain(z, ks, seed: int, *, n_init: int = 10, n_reference: int = DEFAULT_N_REFERENCE,
                    reference: bool = True) -> dict[int, dict[str, float]]:
    """Silhouette of K-means for each ``k`` in ``ks``, and its gain over the Gaussian reference.

    Args:
        z: embeddings ``[n, d]`` (any coordinates; they are rotated to their principal
            components first, which keeps every distance).
        ks: the numbers of clusters to score (each in ``[2, n - 1]``).
        seed (int): seeds K-means and the reference clouds.

    Keyword Args:
        n_init (int): K-means restarts on the data.
        n_reference (int): Gaussian reference clouds per ``k``.
        reference (bool): also compute the reference (else only ``"silhouette"``).

    Returns:
        ``{k: {"silhouette", "reference", "gain"}}`` (the last two with ``reference``).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> blobs = torch.cat([torch.randn(10, 3, generator=g) * 0.1 + c for c in (0.0, 3.0)])
        >>> scores = silhouette_gain(blobs, [2, 3], seed=0)
        >>> scores[2]["gain"] > scores[3]["gain"] > 0
        True
    """
    z = torch.as_tensor(z, dtype=torch.float64).numpy()
    z = z - z.mean(0)
    u, s, _ = np.linalg.svd(z, full_matrices=False)
    keep = s > 1e-9 * max(float(s[0]) if s.size else 0.0, _EPS)
    z = u[:, keep] * s[keep]
    spectrum = s[keep] / math.sqrt(z.shape[0])
    out = {}
    for k in ks:
        k = int(k)
        if not 2 <= k <= z.shape[0] - 1:
            raise ValueError(f"silhouettes need 2 <= k <= n - 1 = {z.shape[0] - 1}, got k={k}.")
        entry = {"silhouette": _silhouette(z, k, seed, n_init)}
        if reference:
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), k]))
            refs = []
            for b in range(int(n_reference)):
                cloud = rng.standard_normal(z.shape) * spectrum
                refs.append(_silhouette(cloud, k, seed + b, max(1, n_init // 2)))
            entry["reference"] = float(np.mean(refs))
            entry["gain"] = entry["silhouette"] - entry["reference"]
        out[k] = entry
    return out


def choose_tokens(
    x,
    *,
    K: int | str,
    K_max: int,
    groups: dict | None,
    seed: int,
    n_init: int = 10,
    n_reference: int = DEFAULT_N_REFERENCE,
    what: str = "task",
) -> TaskChoice:
    """Chooses one task's number of tokens and feature space (the rule of :mod:`.auto`).

    Args:
        x: the task's fitted embeddings ``[n, D]`` (the encoder's own output).

    Keyword Args:
        K (int or str): an integer (kept), or ``"auto"`` (chosen in ``2 .. K_max``).
        K_max (int): the largest ``k`` tried with ``K="auto"`` (``>= 2``).
        groups (dict or None): block name to columns of ``x`` for ``features="auto"``;
            ``None`` keeps the encoder's own space.
        seed (int): the task's seed.
        n_init (int): K-means restarts.
        n_reference (int): Gaussian reference clouds per silhouette reference.
        what (str): names the task in warnings.

    Returns:
        a :class:`TaskChoice`.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.cat([torch.randn(8, 2, generator=g) * 0.1 + c for c in (0.0, 2.0, 4.0)])
        >>> choose_tokens(x, K="auto", K_max=5, groups=None, seed=0).k
        3
    """
    from .book import TokenWarning  # the book imports this module

    x = torch.as_tensor(x, dtype=torch.float64).numpy()
    n = x.shape[0]
    n_distinct = np.unique(x, axis=0).shape[0]
    auto_k = K == AUTO
    record: dict = {"n": int(n)}
    if auto_k and min(n, n_distinct) < 3:
        k = int(min(2, n_distinct))
        warnings.warn(
            f"{what}: K='auto' needs at least 3 demos with distinct embeddings to compare "
            f"silhouettes, got {n} demos ({n_distinct} distinct); using K={k}.",
            TokenWarning, stacklevel=3,
        )
        record.update(k=k, rule="too few demos")
        return TaskChoice(k, None, record)
    ks = list(range(2, min(int(K_max), n - 1, n_distinct) + 1)) if auto_k else [int(K)]

    chosen = None
    if groups is not None:
        groups = {name: np.asarray(cols, dtype=np.int64) for name, cols in groups.items()}
        candidates = feature_candidates(x, groups)
        scorable = [k for k in ks if 2 <= k <= min(n, n_distinct) - 1]
        if len(candidates) > 1 and scorable:
            table = {}
            for c in candidates:
                z = _space(x, groups, c.weights)
                table[c.name] = silhouette_gain(z, scorable, seed, n_init=n_init,
                                                n_reference=n_reference)
            best = {c.name: max(v["gain"] for v in table[c.name].values()) for c in candidates}
            # ties: fewer blocks, then the encoder's weighting, then the candidate order
            order = {c.name: i for i, c in enumerate(candidates)}
            chosen = max(candidates, key=lambda c: (best[c.name], -len(c.blocks),
                                                    c.weighting == "encoder", -order[c.name]))
            record["features"] = {
                "chosen": chosen.name,
                "weights": dict(chosen.weights),
                "scores": {name: {str(k): v for k, v in t.items()} for name, t in table.items()},
            }
            if chosen.is_identity:
                chosen = None
        else:
            # one candidate (a single varying block) or no k to score: the encoder's own
            record["features"] = {"chosen": "encoder", "weights": None, "scores": {}}
    if not auto_k:
        record["k"] = int(K)
        return TaskChoice(int(K), chosen, record)
    z = _space(x, groups, chosen.weights) if chosen is not None else x
    scores = silhouette_gain(z, ks, seed, n_init=n_init, reference=False)
    # ties: the smaller k
    k = max(ks, key=lambda k: (scores[k]["silhouette"], -k))
    record.update(k=int(k), silhouette={str(kk): v["silhouette"] for kk, v in scores.items()})
    return TaskChoice(int(k), chosen, record)
