"""Unsupervised choice of each task's number of tokens and feature weighting.

``fit_tokens(..., K="auto", features="auto")`` uses these functions: a task nobody tuned
the encoder for gets its own ``K`` and its own weighting of the encoder's feature blocks
(``ee``, ``gripper``, ``objects`` of :class:`~.state_path.StatePathEncoder`), chosen from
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

**Parsimony: a larger k must beat the noise.** A mean silhouette over ``n`` demos has a
standard error ``se(k)``: the standard deviation of the demos' silhouettes over
``sqrt(n)``. In the manner
of Tibshirani's gap-statistic rule ("the smallest ``k`` with
``gap(k) >= gap(k + 1) - s(k + 1)``"), a space uses
the smallest ``k`` whose silhouette the next ``k`` does not beat by more than ``n_se``
standard errors: ``silhouette(k) >= silhouette(k + 1) - n_se * se(k + 1)``
(:func:`parsimonious_k`, ``n_se = 3`` by default; the largest ``k`` if none).

**The rule** (one task; ``ks = 2 .. min(K_max, n - 1)``):

1. *Each space's k*: the candidate spaces (``features="auto"``) are every subset of the
   task's varying feature blocks that contains the first of them (``ee`` for the default
   encoder: the end-effector path is the behaviour itself; the gripper signal is nearly
   binary and untouched objects are all zeros, so on their own they form clusters of
   artefacts), each block weighted as the encoder weights it (``"encoder"``) and, for
   two or more blocks, also with every block scaled to the same total variance
   (``"balanced"``, so that a block of few features such as the gripper counts as much
   as the end-effector). Each candidate ``c`` gets ``k_c``, the parsimonious ``k`` of its
   silhouettes (with an integer ``K``: ``K``).
2. *Features*: the candidate with the largest ``gain(c, k_c)`` wins: every space is
   judged at the ``k`` it would use. Ties go to fewer blocks, then to ``"encoder"``, then
   to the earlier candidate.
3. *K* (``K="auto"``): the chosen candidate's ``k_c``; with ``features=None`` (or a
   single varying block), the parsimonious ``k`` in the encoder's own space.
4. *Splits the chosen space makes* (``K="auto"``, :func:`split_up`): from that ``k``, step
   to ``k + 1`` while ``gain(k + 1) > gain(k) + split_se * se(k + 1)`` (``split_se = 1``),
   ``gain(k + 1) > 3 se(k + 1)`` (clearly above a shapeless cloud), and the ``k + 1``
   clustering is stable: the mean adjusted Rand index between K-means
   on all demos and K-means refits on random 80 % subsamples is at least ``stability``
   (``0.9``; :func:`split_stability`, ``n_boot = 10`` refits).

**Why this rule.** Scoring every space at the ``k`` it would use keeps a space whose
silhouette only creeps up with ``k`` (a nearly constant block, standardised per task,
splitting off clusters of two or three demos) from being credited with its largest-``k``
score; parsimony keeps noise-level silhouette differences from picking a larger ``k``.
Like the gap rule, it stops at the first plateau, so clusters whose silhouette rises
slowly through k = 2, 3, 4 before peaking at 5 (5 blobs on a line) get a small k. The
raw silhouette favours the coarsest split of nested clusters (three modes, two of them
close, score higher at ``k = 2``), so parsimony alone merges such modes; the reference
does not share that bias, and step 4 takes the finer split only where the gain rises
beyond its noise *and* the finer partition is reproducible on subsamples (cutting one
elongated mode in two is not).

A task with fewer than 3 fitted demos (or fewer than 3 distinct embeddings) has no
silhouette to compare: it gets ``k = min(2, n_distinct)`` tokens and a
:class:`~.book.TokenWarning`. Every K-means and every reference cloud is seeded from
``(seed, task)``: same seed, same demos, same choice.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings

import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.metrics import adjusted_rand_score, silhouette_samples, silhouette_score

from ..validation import check_int, check_real
from .book import TokenWarning

__all__ = [
    "AUTO",
    "DEFAULT_K_MAX",
    "DEFAULT_N_REFERENCE",
    "DEFAULT_N_SE",
    "DEFAULT_SPLIT_SE",
    "DEFAULT_STABILITY",
    "DEFAULT_N_BOOT",
    "SPLIT_FLOOR_SE",
    "BOOT_FRACTION",
    "WEIGHTINGS",
    "FeatureCandidate",
    "TaskChoice",
    "feature_candidates",
    "silhouette_gain",
    "parsimonious_k",
    "split_stability",
    "split_up",
    "check_split_arguments",
    "choose_tokens",
]

#: the value of ``K`` / ``features`` that asks :func:`~.book.fit_tokens` to choose
AUTO = "auto"
#: the largest K tried by ``K="auto"`` unless ``K_max`` is given (the default fixed K)
DEFAULT_K_MAX = 6
#: Gaussian reference clouds per silhouette reference
DEFAULT_N_REFERENCE = 10
#: standard errors by which ``k + 1`` must beat ``k``'s silhouette to be chosen instead
DEFAULT_N_SE = 3.0
#: standard errors by which ``k + 1``'s gain must beat ``k``'s for a split step
DEFAULT_SPLIT_SE = 1.0
#: standard errors above the reference (zero gain) a split step's gain must reach
SPLIT_FLOOR_SE = 3.0
#: the mean adjusted Rand index a split step's clustering must keep over subsample refits
DEFAULT_STABILITY = 0.9
#: subsample refits per stability
DEFAULT_N_BOOT = 10
#: the share of the demos each stability refit sees
BOOT_FRACTION = 0.8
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
            (:meth:`~.state_path.StatePathEncoder.feature_groups`).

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


def _silhouette(z: np.ndarray, k: int, seed: int, n_init: int, per_demo: bool = False):
    labels = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(z).labels_
    if np.unique(labels).size < 2:
        return (-1.0, 0.0) if per_demo else -1.0
    if not per_demo:
        return float(silhouette_score(z, labels))
    s = silhouette_samples(z, labels)
    return float(s.mean()), float(s.std(ddof=1) / math.sqrt(s.size))


def _principal(z) -> tuple[np.ndarray, np.ndarray]:
    """``z`` centred and rotated to its principal components, and their standard deviations."""
    z = torch.as_tensor(z, dtype=torch.float64).numpy()
    z = z - z.mean(0)
    u, s, _ = np.linalg.svd(z, full_matrices=False)
    keep = s > 1e-9 * max(float(s[0]) if s.size else 0.0, _EPS)
    return u[:, keep] * s[keep], s[keep] / math.sqrt(z.shape[0])


def _reference(shape, spectrum: np.ndarray, k: int, seed: int, n_init: int, n_reference: int) -> float:
    """Mean silhouette of K-means on Gaussian clouds of the given shape and spectrum."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(k)]))
    refs = [_silhouette(rng.standard_normal(shape) * spectrum, k, seed + b, max(1, n_init // 2))
            for b in range(int(n_reference))]
    return float(np.mean(refs))


def silhouette_gain(z, ks, seed: int, *, n_init: int = 10, n_reference: int = DEFAULT_N_REFERENCE,
                    reference: bool = True) -> dict[int, dict[str, float]]:
    """Silhouette of K-means for each ``k`` in ``ks``, its standard error, and its gain over
    the Gaussian reference.

    Args:
        z: embeddings ``[n, d]`` (any coordinates; they are rotated to their principal
            components first, which keeps every distance).
        ks: the numbers of clusters to score (each in ``[2, n - 1]``).
        seed (int): seeds K-means and the reference clouds.

    Keyword Args:
        n_init (int): K-means restarts on the data.
        n_reference (int): Gaussian reference clouds per ``k``.
        reference (bool): also compute the reference (else only ``"silhouette"`` and
            ``"se"``).

    Returns:
        ``{k: {"silhouette", "se", "reference", "gain"}}`` (the last two with
        ``reference``); ``"se"`` is the standard error of the mean silhouette (the
        standard deviation of the demos' silhouettes over ``sqrt(n)``).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> blobs = torch.cat([torch.randn(10, 3, generator=g) * 0.1 + c for c in (0.0, 3.0)])
        >>> scores = silhouette_gain(blobs, [2, 3], seed=0)
        >>> scores[2]["gain"] > scores[3]["gain"] > 0, scores[2]["se"] < 0.05
        (True, True)
    """
    z, spectrum = _principal(z)
    out = {}
    for k in ks:
        k = int(k)
        if not 2 <= k <= z.shape[0] - 1:
            raise ValueError(f"silhouettes need 2 <= k <= n - 1 = {z.shape[0] - 1}, got k={k}.")
        sil, se = _silhouette(z, k, seed, n_init, per_demo=True)
        entry = {"silhouette": sil, "se": se}
        if reference:
            entry["reference"] = _reference(z.shape, spectrum, k, seed, n_init, n_reference)
            entry["gain"] = entry["silhouette"] - entry["reference"]
        out[k] = entry
    return out


def parsimonious_k(scores: dict, n_se: float = DEFAULT_N_SE) -> int:
    """The smallest ``k`` whose silhouette the next ``k`` does not beat by more than ``n_se``
    standard errors (rule step 1 of :mod:`.auto`; Tibshirani's gap rule, on silhouettes).

    Args:
        scores (dict): ``{k: {"silhouette", "se"}}`` over consecutive ``k``
            (:func:`silhouette_gain`).
        n_se (float): how many standard errors of the next ``k``'s silhouette it must
            gain to be preferred (``0``: the first local maximum).

    Returns:
        the smallest ``k`` with ``silhouette(k) >= silhouette(k + 1) - n_se * se(k + 1)``;
        the largest ``k`` if there is none.

    Example:
        >>> scores = {2: {"silhouette": 0.5, "se": 0.03}, 3: {"silhouette": 0.8, "se": 0.02},
        ...           4: {"silhouette": 0.84, "se": 0.03}}
        >>> parsimonious_k(scores), parsimonious_k(scores, n_se=0.0)
        (3, 4)
    """
    ks = sorted(int(k) for k in scores)
    if not ks:
        raise ValueError("parsimonious_k needs the scores of at least one k.")
    for k, nxt in zip(ks, ks[1:]):
        if scores[k]["silhouette"] >= scores[nxt]["silhouette"] - n_se * scores[nxt]["se"]:
            return k
    return ks[-1]


def split_stability(z, k: int, seed: int, *, n_boot: int = DEFAULT_N_BOOT,
                    n_init: int = 10) -> float:
    """How reproducible K-means with ``k`` clusters is on subsamples of ``z``.

    K-means on all of ``z`` gives the reference labels; each of ``n_boot`` refits sees a
    random :data:`BOOT_FRACTION` of the rows (without replacement) and labels every row by
    its nearest refitted centre. The score is the mean adjusted Rand index between the
    reference labels and each refit's: ``1`` when every subsample finds the same
    partition, near ``0`` when the split is arbitrary (a shapeless cloud cut in two).

    Args:
        z: embeddings ``[n, d]``.
        k (int): the number of clusters, in ``[2, n - 1]``.
        seed (int): seeds the reference K-means, the subsamples and the refits.

    Keyword Args:
        n_boot (int): subsample refits.
        n_init (int): K-means restarts of the reference fit (the refits use a third).

    Returns:
        the mean adjusted Rand index, in ``[-1, 1]``.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> blobs = torch.cat([torch.randn(10, 2, generator=g) * 0.1 + c for c in (0.0, 3.0)])
        >>> split_stability(blobs, 2, seed=0)
        1.0
    """
    z = torch.as_tensor(z, dtype=torch.float64).numpy()
    n = z.shape[0]
    if not 2 <= int(k) <= n - 1:
        raise ValueError(f"split_stability needs 2 <= k <= n - 1 = {n - 1}, got k={k}.")
    k = int(k)
    labels = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(z).labels_
    m = max(k + 1, int(round(BOOT_FRACTION * n)))
    scores = []
    for b in range(int(n_boot)):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), k, b]))
        rows = np.sort(rng.choice(n, m, replace=False))
        refit = KMeans(n_clusters=k, n_init=max(1, n_init // 3), random_state=seed + b).fit(z[rows])
        scores.append(adjusted_rand_score(labels, refit.predict(z)))
    return float(np.mean(scores))


def split_up(z, k: int, k_top: int, seed: int, *, n_init: int = 10,
             n_reference: int = DEFAULT_N_REFERENCE, split_se: float = DEFAULT_SPLIT_SE,
             stability: float = DEFAULT_STABILITY, n_boot: int = DEFAULT_N_BOOT) -> tuple[int, list]:
    """Raises ``k`` while the next split is real: rule step 4 of :mod:`.auto`.

    From ``k``, a step to ``k + 1`` is taken when all hold: the silhouette gain over the
    Gaussian reference (:func:`silhouette_gain`) rises by more than ``split_se`` standard
    errors of ``k + 1``'s silhouette, it exceeds :data:`SPLIT_FLOOR_SE` of them, and the
    ``k + 1`` clustering is stable (:func:`split_stability` at least ``stability``). The
    first step that fails stops.

    Args:
        z: embeddings ``[n, d]`` of the chosen feature space.
        k (int): the starting ``k`` (the parsimonious one).
        k_top (int): the largest ``k`` a step may reach.
        seed (int): seeds the K-means, the references and the subsamples.

    Keyword Args:
        n_init, n_reference: as in :func:`silhouette_gain`.
        split_se (float): standard errors the gain must rise by (``math.inf``: no step).
        stability (float): the smallest mean adjusted Rand index a step's split keeps.
        n_boot (int): subsample refits per stability.

    Returns:
        ``(k, steps)``: the final ``k`` and one JSON-serialisable dict per step tried
        (``k``, ``gain``, ``se``, ``stability`` where the gain rose, ``taken``).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> centres = torch.tensor([[0.0, 0.0], [0.8, 0.0], [0.4, 2.0]])  # two modes close
        >>> x = torch.cat([torch.randn(8, 2, generator=g) * 0.1 + c for c in centres])
        >>> k, steps = split_up(x, 2, 5, seed=0)
        >>> k, [s["taken"] for s in steps]
        (3, [True, False])
    """
    if math.isinf(split_se) or k + 1 > k_top:
        return k, []
    z = torch.as_tensor(z, dtype=torch.float64).numpy()
    gain = silhouette_gain(z, [k], seed, n_init=n_init, n_reference=n_reference)[k]["gain"]
    steps = []
    while k + 1 <= k_top:
        nxt = silhouette_gain(z, [k + 1], seed, n_init=n_init, n_reference=n_reference)[k + 1]
        step = {"k": k + 1, "gain": nxt["gain"], "se": nxt["se"]}
        taken = (nxt["gain"] > gain + split_se * nxt["se"]
                 and nxt["gain"] > SPLIT_FLOOR_SE * nxt["se"])
        if taken:
            step["stability"] = split_stability(z, k + 1, seed, n_boot=n_boot, n_init=n_init)
            taken = step["stability"] >= stability
        step["taken"] = bool(taken)
        steps.append(step)
        if not taken:
            break
        k, gain = k + 1, nxt["gain"]
    return k, steps


def choose_tokens(
    x,
    *,
    K: int | str,
    K_max: int,
    groups: dict | None,
    seed: int,
    n_init: int = 10,
    n_reference: int = DEFAULT_N_REFERENCE,
    n_se: float = DEFAULT_N_SE,
    split_se: float = DEFAULT_SPLIT_SE,
    stability: float = DEFAULT_STABILITY,
    n_boot: int = DEFAULT_N_BOOT,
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
        n_se (float): the standard errors of :func:`parsimonious_k`.
        split_se, stability, n_boot: the split steps of :func:`split_up` (``K="auto"``;
            ``split_se=math.inf``: none).
        what (str): names the task in warnings.

    Returns:
        a :class:`TaskChoice`; its ``record`` holds, per candidate space, the ``k`` it
        would use, its gain there and its silhouettes (``record["features"]["scores"]``),
        the silhouettes behind the parsimonious ``k`` in the chosen space, and the split
        steps tried from there (``record["splits"]``).

    Raises:
        ValueError: for ``split_se < 0`` (or NaN), ``stability`` outside ``(0, 1]`` or
            ``n_boot < 1`` (:func:`check_split_arguments`).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.cat([torch.randn(8, 2, generator=g) * 0.1 + c for c in (0.0, 2.0, 4.0)])
        >>> choose_tokens(x, K="auto", K_max=5, groups=None, seed=0).k
        3
    """
    split_se, stability, n_boot = check_split_arguments(split_se, stability, n_boot)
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

    def silhouettes(scores: dict) -> dict:
        return {str(k): {"silhouette": v["silhouette"], "se": v["se"]} for k, v in scores.items()}

    chosen, scores, chosen_z = None, None, x
    if groups is not None:
        groups = {name: np.asarray(cols, dtype=np.int64) for name, cols in groups.items()}
        candidates = feature_candidates(x, groups)
        # every k of ks has a silhouette; an integer K only up to the distinct demos - 1
        scorable = ks if auto_k else [k for k in ks if 2 <= k <= min(n, n_distinct) - 1]
        if len(candidates) > 1 and scorable:
            table, by_name = {}, {}
            for c in candidates:
                z = _space(x, groups, c.weights)
                # step 1: the k this space would use; step 2: its gain at that k
                by_name[c.name] = silhouette_gain(z, scorable, seed, n_init=n_init,
                                                  reference=False)
                k_c = parsimonious_k(by_name[c.name], n_se) if auto_k else scorable[0]
                at = silhouette_gain(z, [k_c], seed, n_init=n_init, n_reference=n_reference)[k_c]
                table[c.name] = {"k": int(k_c), "gain": at["gain"], "reference": at["reference"],
                                 "silhouette": silhouettes(by_name[c.name])}
            # ties: fewer blocks, then the encoder's weighting, then the candidate order
            order = {c.name: i for i, c in enumerate(candidates)}
            chosen = max(candidates, key=lambda c: (table[c.name]["gain"], -len(c.blocks),
                                                    c.weighting == "encoder", -order[c.name]))
            scores = by_name[chosen.name]
            chosen_z = _space(x, groups, chosen.weights)
            record["features"] = {"chosen": chosen.name, "weights": dict(chosen.weights),
                                  "scores": table}
            if chosen.is_identity:
                chosen = None
        else:
            # one candidate (a single varying block) or no k to score: the encoder's own
            record["features"] = {"chosen": "encoder", "weights": None, "scores": {}}
    if not auto_k:
        record["k"] = int(K)
        return TaskChoice(int(K), chosen, record)
    if scores is None:
        scores = silhouette_gain(x, ks, seed, n_init=n_init, reference=False)
    k0 = parsimonious_k(scores, n_se)
    # step 4: a merge of modes the chosen space separates shows as a gain that rises
    k, steps = split_up(chosen_z, k0, ks[-1], seed, n_init=n_init, n_reference=n_reference,
                        split_se=split_se, stability=stability, n_boot=n_boot)
    record.update(k=int(k), rule="parsimonious silhouette, then stable gain splits",
                  n_se=float(n_se), parsimonious_k=int(k0), silhouette=silhouettes(scores),
                  splits=steps, split_se=float(split_se), stability=float(stability),
                  n_boot=int(n_boot))
    return TaskChoice(int(k), chosen, record)


def check_split_arguments(split_se, stability, n_boot) -> tuple[float, float, int]:
    """The split-step arguments of :func:`split_up`, checked.

    Args:
        split_se: a number ``>= 0``, or ``math.inf`` (no split steps: the parsimonious
            ``k`` alone).
        stability: a mean adjusted Rand index in ``(0, 1]``.
        n_boot: an integer ``>= 1``.

    Returns:
        ``(split_se, stability, n_boot)`` as ``float, float, int``.

    Example:
        >>> check_split_arguments(1, 0.9, 10)
        (1.0, 0.9, 10)
        >>> check_split_arguments(-1.0, 0.9, 10)
        Traceback (most recent call last):
        ...
        ValueError: split_se must be >= 0 (or math.inf: no split steps), got -1.0.
    """
    if not (isinstance(split_se, float) and split_se == math.inf):
        if (isinstance(split_se, bool) or not isinstance(split_se, (int, float))
                or not split_se >= 0 or not math.isfinite(split_se)):
            raise ValueError(f"split_se must be >= 0 (or math.inf: no split steps), got {split_se!r}.")
    return (float(split_se), check_real("stability", stability, 0.0, 1.0, low_open=True),
            check_int("n_boot", n_boot, strict=True))
