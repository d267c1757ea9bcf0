"""Coverage of the workspace: convex-hull volumes of visited points, and a per-token scatter.

The points are typically end-effector positions
(:attr:`~torchrl_extoken.evaluation.EvalResult.ee_paths`, or
:meth:`~torchrl_extoken.evaluation.EvalResult.task_frame_paths` so that layouts line up),
pooled over the rollouts of one method or of one token. A larger hull means the rollouts
reached more of the space.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ..utils import atomic_write
from ._inputs import as_labels, as_matrix

__all__ = ["convex_hull_volume", "hull_volume_per_group", "plot_token_scatter"]

# relative to the points' extent: below it a direction counts as flat
_FLAT_TOLERANCE = 1e-9


def convex_hull_volume(points) -> float:
    """Volume (``D``-dimensional measure) of the convex hull of ``points`` ``[N, D]``.

    A set that spans fewer than ``D`` dimensions has a hull of zero volume, and that is
    what is returned, not an error: fewer than ``D + 1`` points, or points on a line or
    a plane in 3-D (a straight reach, a single repeated position), give ``0.0``. Flatness
    is read from the singular values of the centred points, relative to their largest.
    For ``D = 1`` the volume is the length ``max - min``.

    Args:
        points: ``[N, D]`` finite coordinates, ``N >= 1``, e.g. ``ee_paths.reshape(-1, 3)``.

    Returns:
        the volume, in the points' unit to the power ``D`` (m^3 for positions).

    Raises:
        ValueError: for a non-2-D, empty or non-finite input.

    Example:
        >>> import itertools
        >>> cube = list(itertools.product([0.0, 1.0], repeat=3))
        >>> round(convex_hull_volume(cube), 6)
        1.0
        >>> convex_hull_volume([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]])  # a line
        0.0
    """
    x = as_matrix(points, "points")
    n, d = x.shape
    if d == 1:
        return float(x.max() - x.min())
    if n < d + 1:
        return 0.0
    centred = x - x.mean(0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0 or sv[-1] <= _FLAT_TOLERANCE * sv[0]:
        return 0.0
    try:
        return float(ConvexHull(x).volume)
    except QhullError as err:  # nearly flat beyond what the SVD test caught
        raise ValueError(f"Qhull could not build the hull of {n} points in {d}-D "
                         f"(numerically degenerate?): {err}") from err


def hull_volume_per_group(points, groups) -> dict[int, float]:
    """:func:`convex_hull_volume` of the points of each group, e.g. of each token.

    Args:
        points: ``[N, D]`` coordinates.
        groups: ``[N]`` integer label of each point (a token, a method id).

    Returns:
        ``{label: volume}`` in ascending label order.

    Example:
        >>> import itertools
        >>> cube = np.array(list(itertools.product([0.0, 2.0], repeat=3)))
        >>> hull_volume_per_group(np.concatenate([cube, cube / 2]), [0] * 8 + [1] * 8)
        {0: 8.0, 1: 1.0}
    """
    x = as_matrix(points, "points")
    g = as_labels(groups, "groups", x.shape[0])
    return {int(label): round(convex_hull_volume(x[g == label]), 12) for label in np.unique(g)}


def _token_order(token):
    # JSON object keys are strings: read "2" < "10" as the token ids they are
    text = str(token)
    return (0, int(text), "") if text.lstrip("-").isdigit() else (1, 0, text)


def plot_token_scatter(
    points_by_token: Mapping,
    path: str | os.PathLike,
    *,
    title: str | None = None,
    dpi: int = 120,
    max_points: int = 5000,
) -> Path:
    """Writes a 3-D scatter of the points of each token, one colour per token, as a PNG.

    Rendered with matplotlib's Agg canvas on a standalone ``Figure`` (no pyplot state, no
    display needed) and written through :func:`~torchrl_extoken.utils.atomic_write`, so
    an interrupted call leaves no partial image.

    Args:
        points_by_token (mapping): ``{token: [N, 3] points}``; tokens are drawn in
            ascending order (integer strings such as JSON keys ``"10"`` as integers), so
            the colours are stable.
        path: the PNG to write.

    Keyword Args:
        title (str, optional): the figure title.
        dpi (int): resolution. Defaults to ``120``.
        max_points (int): per token, at most this many points are drawn (an even stride
            over them), to keep the file small. Defaults to ``5000``.

    Returns:
        the path written.

    Example:
        >>> import tempfile, os
        >>> p = plot_token_scatter({0: np.zeros((4, 3)), 1: np.ones((4, 3))},
        ...                        os.path.join(tempfile.mkdtemp(), "s.png"))
        >>> p.read_bytes()[:4]
        b'\\x89PNG'
    """
    from matplotlib.figure import Figure

    if not isinstance(points_by_token, Mapping) or not points_by_token:
        raise ValueError("points_by_token must be a non-empty {token: [N, 3] points} mapping.")
    clouds = {}
    for token in sorted(points_by_token, key=_token_order):
        x = as_matrix(points_by_token[token], f"points of token {token!r}")
        if x.shape[1] != 3:
            raise ValueError(f"plot_token_scatter() draws 3-D points; token {token!r} has "
                             f"{x.shape[1]} columns.")
        stride = max(1, -(-x.shape[0] // max_points))
        clouds[token] = x[::stride]
    fig = Figure(figsize=(5.5, 4.5))
    ax = fig.add_subplot(projection="3d")
    for token, x in clouds.items():
        ax.scatter(x[:, 0], x[:, 1], x[:, 2], s=4, alpha=0.6, label=f"token {token}")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.legend(loc="upper left", fontsize="small", markerscale=3)
    if title:
        ax.set_title(title)
    # no "Software" stamp: the same points give the same bytes across matplotlib patches
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi,
                                                      metadata={"Software": None}))
