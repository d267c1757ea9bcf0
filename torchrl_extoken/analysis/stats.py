"""Statistics over seeds: confidence intervals, learning-curve bands, interactions to a threshold.

Every benchmark reports a number per seed; these helpers turn those into what a results
table prints: a mean with a Student-t interval (:func:`mean_ci`), a band over seeds'
learning curves on a common x grid (:func:`curve_bands`), the interactions a run needs to
reach a success threshold (:func:`interactions_to_threshold`) and how many times fewer
one method needs than another (:func:`interactions_ratio`); paired differences over
(seed, init state) with a two-level bootstrap (:func:`paired_bootstrap`), and any
statistic of seed groups with a bootstrap over seeds (:func:`bootstrap_seeds`), and the
seeds a paired comparison needs for a given power, from a pilot (:func:`seeds_for_power`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy import stats as _scipy_stats

from ..validation import check_int
from ._inputs import as_vector

__all__ = ["MeanCI", "CurveBand", "mean_ci", "success_ci", "curve_bands", "interactions_to_threshold",
           "interactions_ratio", "paired_bootstrap", "bootstrap_seeds", "PowerEstimate",
           "seeds_for_power"]


class MeanCI(NamedTuple):
    """A mean and its confidence interval: ``(mean, lo, hi, n)``.

    Example:
        >>> MeanCI(0.5, 0.4, 0.6, 3).hi
        0.6
    """

    mean: float
    lo: float
    hi: float
    n: int


class CurveBand(NamedTuple):
    """Seeds' curves on a common grid: ``x`` and, per point, ``mean``, ``lo``, ``hi`` (``[P]`` each).

    ``n`` is the number of curves.
    """

    x: np.ndarray
    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    n: int


def _check_confidence(confidence) -> float:
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0 < confidence < 1:
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}.")
    return float(confidence)


def _t_half_width(std: np.ndarray, n: int, confidence: float) -> np.ndarray:
    # n = 1: no spread can be estimated from one value; the interval is the point itself
    if n < 2:
        return np.zeros_like(std)
    return _scipy_stats.t.ppf(0.5 + confidence / 2, df=n - 1) * std / math.sqrt(n)


def mean_ci(values, confidence: float = 0.95) -> MeanCI:
    """The mean of ``values`` with a two-sided Student-t confidence interval.

    ``mean +- t_{(1 + confidence) / 2, n - 1} * s / sqrt(n)``, ``s`` the sample standard
    deviation (``ddof=1``). The t quantile, not the normal one, because benchmarks run a
    handful of seeds. With a single value (``n = 1``) nothing estimates the spread: the
    interval is degenerate, ``lo == hi == mean``; read it as "one seed", not as certainty.

    Args:
        values: one number per seed (a 1-D tensor, array or list, finite, non-empty).
        confidence (float): the coverage in ``(0, 1)``. Defaults to ``0.95``.

    Returns:
        a :class:`MeanCI` ``(mean, lo, hi, n)``.

    Example:
        >>> m = mean_ci([0.6, 0.7, 0.8])
        >>> round(m.mean, 3), round(m.lo, 3), round(m.hi, 3), m.n
        (0.7, 0.452, 0.948, 3)
        >>> mean_ci([0.5])
        MeanCI(mean=0.5, lo=0.5, hi=0.5, n=1)
    """
    confidence = _check_confidence(confidence)
    x = as_vector(values, "mean_ci() values")
    n = x.size
    mean = float(x.mean())
    half = float(_t_half_width(np.asarray(x.std(ddof=1) if n > 1 else 0.0), n, confidence))
    return MeanCI(mean, mean - half, mean + half, n)


def success_ci(successes, confidence: float = 0.95) -> MeanCI:
    """The success rate of binary episodes with its Wilson score interval.

    Episodes, not seeds: a t-interval on 0/1 outcomes leaves ``[0, 1]`` near the ends and
    collapses to a point at 0 or 1 successes; Wilson's interval does neither.

    Args:
        successes: one 0/1 (or bool) outcome per episode, non-empty.
        confidence (float): the coverage in ``(0, 1)``. Defaults to ``0.95``.

    Returns:
        a :class:`MeanCI` ``(rate, lo, hi, n)``.

    Example:
        >>> m = success_ci([1] * 8 + [0] * 2)
        >>> round(m.mean, 2), round(m.lo, 3), round(m.hi, 3), m.n
        (0.8, 0.49, 0.943, 10)
    """
    confidence = _check_confidence(confidence)
    x = as_vector(successes, "success_ci() successes")
    if not np.isin(x, (0.0, 1.0)).all():
        raise ValueError(f"success_ci() takes 0/1 outcomes, got values such as "
                         f"{np.unique(x[~np.isin(x, (0.0, 1.0))])[:3].tolist()}.")
    n, p = x.size, float(x.mean())
    z = float(_scipy_stats.norm.ppf(0.5 + confidence / 2))
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return MeanCI(p, max(0.0, centre - half), min(1.0, centre + half), n)


def curve_bands(
    curves_x: Sequence,
    curves_y: Sequence,
    *,
    num_points: int | None = None,
    confidence: float = 0.95,
) -> CurveBand:
    """Interpolates several seeds' curves on one x grid; per point the mean and its t interval.

    The grid covers only the x range *every* curve spans (from the largest first x to the
    smallest last x): no curve is extrapolated. Its points are every x value of every
    curve inside that range (the seeds' own evaluation points: with a shared evaluation
    schedule nothing is interpolated at all), or ``num_points`` evenly spaced ones. Each
    curve is linearly interpolated on the grid, and each point gets :func:`mean_ci` over
    the curves (``lo == hi == mean`` for a single curve).

    Args:
        curves_x: one x sequence per curve (e.g. interactions), strictly increasing.
        curves_y: the matching y sequences (e.g. eval success), same lengths.

    Keyword Args:
        num_points (int, optional): an evenly spaced grid of this many points instead.
        confidence (float): the interval's coverage. Defaults to ``0.95``.

    Returns:
        a :class:`CurveBand`.

    Example:
        >>> band = curve_bands([[0, 10, 20], [0, 20]], [[0.0, 0.5, 1.0], [0.0, 0.6]])
        >>> band.x.tolist(), band.mean.tolist()
        ([0.0, 10.0, 20.0], [0.0, 0.4, 0.8])
    """
    confidence = _check_confidence(confidence)
    if len(curves_x) != len(curves_y) or len(curves_x) == 0:
        raise ValueError(f"curve_bands() needs as many x as y curves, at least one; got "
                         f"{len(curves_x)} x and {len(curves_y)} y curves.")
    xs, ys = [], []
    for i, (cx, cy) in enumerate(zip(curves_x, curves_y)):
        x = as_vector(cx, f"curves_x[{i}]")
        y = as_vector(cy, f"curves_y[{i}]")
        if x.size != y.size:
            raise ValueError(f"curve {i} has {x.size} x values and {y.size} y values.")
        if (np.diff(x) <= 0).any():
            raise ValueError(f"curves_x[{i}] must be strictly increasing.")
        xs.append(x)
        ys.append(y)
    start, stop = max(x[0] for x in xs), min(x[-1] for x in xs)
    if start > stop:
        raise ValueError(f"The curves share no x range (the latest start {start} is after "
                         f"the earliest end {stop}).")
    if num_points is not None:
        grid = np.linspace(start, stop, check_int("num_points", num_points))
    else:
        grid = np.unique(np.concatenate(xs))
        grid = grid[(grid >= start) & (grid <= stop)]
    on_grid = np.stack([np.interp(grid, x, y) for x, y in zip(xs, ys)])  # [curves, P]
    n = on_grid.shape[0]
    mean = on_grid.mean(0)
    std = on_grid.std(0, ddof=1) if n > 1 else np.zeros_like(mean)
    half = _t_half_width(std, n, confidence)
    return CurveBand(grid, mean, mean - half, mean + half, n)


def interactions_to_threshold(x, y, threshold: float, *, window: int = 1) -> float | None:
    """The first ``x`` at which the curve, smoothed, reaches ``threshold``; ``None`` if it never does.

    Smoothing is a *trailing* mean over the last ``window`` points (fewer at the start):
    the value at point ``i`` uses points ``i - window + 1 .. i`` only, so a run counts as
    having reached the threshold only from data it had by then, and one lucky evaluation
    does not count with ``window > 1``. ``window=1`` reads the raw curve. The answer is an
    evaluated ``x`` (no interpolation between evaluations: nothing is known in between).

    Args:
        x: the interactions (env steps or episodes) at each evaluation, strictly increasing.
        y: the metric there (e.g. eval success rate).
        threshold (float): the level to reach (``>=``).

    Keyword Args:
        window (int): points in the trailing mean. Defaults to ``1``.

    Returns:
        the first such ``x`` as a float, or ``None``.

    Example:
        >>> interactions_to_threshold([0, 100, 200, 300], [0.1, 0.6, 0.4, 0.7], 0.55)
        100.0
        >>> # trailing means: 0.1, 0.35, 0.5, 0.55
        >>> interactions_to_threshold([0, 100, 200, 300], [0.1, 0.6, 0.4, 0.7], 0.55, window=2)
        300.0
        >>> interactions_to_threshold([0, 1], [0.0, 0.1], 0.5) is None
        True
    """
    xv, yv = as_vector(x, "x"), as_vector(y, "y")
    if xv.size != yv.size:
        raise ValueError(f"x and y must have the same length, got {xv.size} and {yv.size}.")
    if (np.diff(xv) <= 0).any():
        raise ValueError("x must be strictly increasing.")
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not math.isfinite(threshold):
        raise ValueError(f"threshold must be a finite number, got {threshold!r}.")
    window = check_int("window", window)
    csum = np.concatenate([[0.0], np.cumsum(yv)])
    idx = np.arange(yv.size)
    lo = np.maximum(idx + 1 - window, 0)
    smoothed = (csum[idx + 1] - csum[lo]) / (idx + 1 - lo)
    hit = np.flatnonzero(smoothed >= threshold)
    return float(xv[hit[0]]) if hit.size else None


def interactions_ratio(reference: float | None, candidate: float | None) -> float | None:
    """How many times fewer interactions ``candidate`` needs than ``reference``: ``reference / candidate``.

    Above 1: the candidate reaches the threshold sooner. ``None`` when either run never
    reached it (:func:`interactions_to_threshold` gave ``None``): a ratio against a run
    that did not get there is not a number, and the table says "not reached" instead.

    Args:
        reference (float or None): interactions of the reference method (e.g. plain GRPO).
        candidate (float or None): interactions of the compared method.

    Example:
        >>> interactions_ratio(3000.0, 1000.0)
        3.0
        >>> interactions_ratio(None, 1000.0) is None
        True
    """
    if reference is None or candidate is None:
        return None
    for name, v in (("reference", reference), ("candidate", candidate)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be a finite number >= 0 or None, got {v!r}.")
    if candidate == 0:
        # reached at the very first evaluation (x = 0): no finite speed-up is measured
        return math.inf if reference > 0 else 1.0
    return float(reference) / float(candidate)


def paired_bootstrap(a, b, *, confidence: float = 0.95, n_boot: int = 10000,
                     seed: int = 0) -> MeanCI:
    """The mean paired difference ``a - b`` with a two-level bootstrap interval.

    ``a`` and ``b`` hold one outcome per (seed, init state), paired: row ``s`` of both
    comes from seed ``s``, column ``i`` from the same eval init state. Each bootstrap
    draw resamples the seeds with replacement, then the init states within each drawn
    seed, and takes the mean difference; the interval is the percentile interval of
    ``n_boot`` draws. Seeds carry the run-to-run (and warm-up) variance, init states the
    eval noise, so both enter the interval. With one seed only the states are resampled.

    Args:
        a, b: ``[seeds, init_states]`` outcomes (e.g. 0/1 success), the same shape.

    Keyword Args:
        confidence (float): the coverage in ``(0, 1)``. Defaults to ``0.95``.
        n_boot (int): bootstrap draws. Defaults to ``10000``.
        seed (int): seeds the resampling (the same inputs give the same interval).

    Returns:
        a :class:`MeanCI` ``(mean, lo, hi, n)`` with ``n`` the number of seeds.

    Example:
        >>> a = [[1, 1, 0, 1], [1, 0, 1, 1]]
        >>> b = [[0, 1, 0, 0], [1, 0, 0, 1]]
        >>> m = paired_bootstrap(a, b, n_boot=2000)
        >>> m.mean, m.n, m.lo <= m.mean <= m.hi
        (0.375, 2, True)
    """
    confidence = _check_confidence(confidence)
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 2 or min(a.shape) < 1:
        raise ValueError(f"paired_bootstrap() needs a and b of one shape [seeds, init_states], "
                         f"got {a.shape} and {b.shape}.")
    d = a - b
    if not np.isfinite(d).all():
        raise ValueError("paired_bootstrap() values must be finite.")
    n_boot = check_int("n_boot", n_boot)
    rng = np.random.default_rng(seed)
    seeds, states = d.shape
    rows = rng.integers(0, seeds, size=(n_boot, seeds)) if seeds > 1 else \
        np.zeros((n_boot, 1), dtype=int)
    cols = rng.integers(0, states, size=(n_boot, seeds, states))
    draws = d[rows[..., None], cols].mean(axis=(1, 2))
    tail = (1 - confidence) / 2
    lo, hi = np.quantile(draws, [tail, 1 - tail])
    return MeanCI(float(d.mean()), float(lo), float(hi), seeds)


def bootstrap_seeds(stat, groups: Sequence[Sequence], *, confidence: float = 0.95,
                    n_boot: int = 2000, seed: int = 0) -> tuple[float | None, float | None,
                                                               float | None, float]:
    """A statistic of several groups of seeds, with a percentile interval over seeds.

    Each draw resamples every group's items (one per seed) with replacement and calls
    ``stat(*resampled_groups)``; a draw where ``stat`` returns ``None`` (e.g. a threshold
    never reached) counts as undefined.

    Args:
        stat (callable): ``stat(group_0, group_1, ...) -> float | None``.
        groups: one sequence of per-seed items per argument of ``stat``.

    Keyword Args:
        confidence (float): the coverage. Defaults to ``0.95``.
        n_boot (int): draws. Defaults to ``2000``.
        seed (int): seeds the resampling.

    Returns:
        ``(point, lo, hi, defined)``: ``stat`` on the groups as given, the percentile
        interval over the defined draws (``None`` when fewer than half are defined), and
        the fraction of draws that were defined.

    Example:
        >>> point, lo, hi, ok = bootstrap_seeds(lambda a, b: sum(a) / sum(b), [[1, 2], [2, 2]],
        ...                                     n_boot=200)
        >>> point, ok, lo <= hi
        (0.75, 1.0, True)
    """
    confidence = _check_confidence(confidence)
    n_boot = check_int("n_boot", n_boot)
    groups = [list(g) for g in groups]
    if not groups or any(not g for g in groups):
        raise ValueError("bootstrap_seeds() needs at least one non-empty group.")
    rng = np.random.default_rng(seed)
    point = stat(*groups)
    values = []
    for _ in range(n_boot):
        drawn = [[g[i] for i in rng.integers(0, len(g), size=len(g))] for g in groups]
        v = stat(*drawn)
        if v is not None:
            values.append(float(v))
    defined = len(values) / n_boot
    if defined < 0.5:
        return (None if point is None else float(point)), None, None, defined
    tail = (1 - confidence) / 2
    # an infinite draw (a ratio against 0 interactions) would make an interpolated
    # quantile inf - inf = nan: take the draws themselves then
    method = "inverted_cdf" if np.isinf(values).any() else "linear"
    lo, hi = np.quantile(values, [tail, 1 - tail], method=method)
    return (None if point is None else float(point)), float(lo), float(hi), defined


class PowerEstimate(NamedTuple):
    """What :func:`seeds_for_power` found: the seeds needed and what they rest on.

    ``seeds`` is the smallest seed count with the asked power (``None``: more than
    ``max_seeds``); ``sd_seed_difference`` the standard deviation of one seed's mean
    paired difference that it used, ``between`` and ``within`` its two estimates (the
    seeds' spread, and the eval noise alone: the per-state variance over the states);
    ``pilot_difference`` the pilot's mean difference and ``pilot_seeds`` its seed count.
    """

    seeds: int | None
    sd_seed_difference: float
    between: float
    within: float
    pilot_difference: float
    pilot_seeds: int


def seeds_for_power(a, b, *, delta: float, alpha: float = 0.05, power: float = 0.8,
                    max_seeds: int = 100) -> PowerEstimate:
    """Seeds needed to detect a paired difference ``delta`` between two methods, from a pilot.

    ``a`` and ``b`` are the pilot's outcomes, ``[seeds, init_states]`` and paired as in
    :func:`paired_bootstrap`. One seed's mean difference ``d_s`` varies by run (warm-up
    and RL seed) and by eval noise; its standard deviation is taken as the larger of the
    pilot seeds' spread (``std(d_s)``, ``ddof=1``) and the eval noise alone
    (``sqrt(var(a_si - b_si) / init_states)``, pooled over seeds), so that a pilot of two
    seeds that happen to agree cannot promise power that the eval noise alone rules out.
    The count is the smallest ``n >= 2`` for which a two-sided paired t-test over seeds at
    level ``alpha`` has at least ``power`` against ``delta`` (the noncentral t
    distribution, ``n - 1`` degrees of freedom).

    Args:
        a, b: the pilot's paired outcomes, ``[seeds, init_states]``, at least 2 seeds.

    Keyword Args:
        delta (float): the difference to detect (> 0), in the outcomes' unit.
        alpha (float): the two-sided test level. Defaults to ``0.05``.
        power (float): the power asked for. Defaults to ``0.8``.
        max_seeds (int): the largest count tried. Defaults to ``100``.

    Returns:
        a :class:`PowerEstimate`.

    Raises:
        ValueError: for fewer than 2 pilot seeds, shapes that differ, non-finite values,
            or ``delta``, ``alpha``, ``power`` out of range.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> a = rng.integers(0, 2, size=(2, 500)); b = rng.integers(0, 2, size=(2, 500))
        >>> est = seeds_for_power(a, b, delta=0.03)
        >>> est.seeds >= 2, est.sd_seed_difference >= est.within
        (True, True)
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] < 2 or a.shape[1] < 2:
        raise ValueError(f"seeds_for_power() needs paired pilot outcomes a and b of one shape "
                         f"[seeds >= 2, init_states >= 2], got {a.shape} and {b.shape}.")
    d = a - b
    if not np.isfinite(d).all():
        raise ValueError("seeds_for_power() values must be finite.")
    for name, v, low, high in (("delta", delta, 0.0, math.inf), ("alpha", alpha, 0.0, 1.0),
                               ("power", power, 0.0, 1.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not low < v < high:
            raise ValueError(f"{name} must be a number in ({low}, {high}), got {v!r}.")
    max_seeds = check_int("max_seeds", max_seeds, 2)
    per_seed = d.mean(axis=1)
    between = float(per_seed.std(ddof=1))
    within = float(math.sqrt(d.var(axis=1, ddof=1).mean() / d.shape[1]))
    sd = max(between, within)
    needed = None
    for n in range(2, max_seeds + 1):
        if sd == 0:
            needed = n
            break
        df = n - 1
        crit = _scipy_stats.t.ppf(1 - alpha / 2, df)
        shift = delta / (sd / math.sqrt(n))
        achieved = (_scipy_stats.nct.sf(crit, df, shift) + _scipy_stats.nct.cdf(-crit, df, shift))
        if achieved >= power:
            needed = n
            break
    return PowerEstimate(needed, sd, between, within, float(d.mean()), int(d.shape[0]))
