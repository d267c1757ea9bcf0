"""Input checks shared by the analysis modules: tensors, arrays or lists in, float64 out.

Every analysis function accepts torch tensors, numpy arrays or nested lists, so results
from :class:`~torchrl_extoken.evaluation.EvalResult` and from JSON files read alike.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["as_matrix", "as_vector", "as_labels"]


def _to_numpy(values, what: str, dtype) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    try:
        return np.asarray(values, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{what} must be numbers (a tensor, an array or a list), "
                        f"got {type(values).__name__}: {err}") from err


def as_matrix(values, what: str, *, min_rows: int = 1) -> np.ndarray:
    """``values`` as a finite float64 ``[N, D]`` array, or a ``ValueError`` saying why not.

    Example:
        >>> as_matrix([[1, 2], [3, 4]], "points").shape
        (2, 2)
    """
    x = _to_numpy(values, what, np.float64)
    if x.ndim != 2:
        raise ValueError(f"{what} must be a 2-D [N, D] array, got shape {list(x.shape)}.")
    if x.shape[0] < min_rows or x.shape[1] < 1:
        raise ValueError(f"{what} needs at least {min_rows} row(s) of at least 1 column, "
                         f"got shape {list(x.shape)}.")
    if not np.isfinite(x).all():
        bad = np.flatnonzero(~np.isfinite(x).all(1))[:10].tolist()
        raise ValueError(f"{what} holds NaN or inf (rows {bad}).")
    return x


def as_vector(values, what: str, *, min_len: int = 1) -> np.ndarray:
    """``values`` as a finite float64 ``[N]`` array, or a ``ValueError`` saying why not.

    Example:
        >>> as_vector([1, 2, 3], "values").tolist()
        [1.0, 2.0, 3.0]
    """
    x = _to_numpy(values, what, np.float64)
    if x.ndim != 1:
        raise ValueError(f"{what} must be 1-D, got shape {list(x.shape)}.")
    if x.size < min_len:
        raise ValueError(f"{what} needs at least {min_len} value(s), got {x.size}.")
    if not np.isfinite(x).all():
        raise ValueError(f"{what} holds NaN or inf at {np.flatnonzero(~np.isfinite(x))[:10].tolist()}.")
    return x


def as_labels(values, what: str, n: int | None = None) -> np.ndarray:
    """``values`` as an int64 ``[N]`` array of labels (group or mode ids).

    Args:
        values: integers; a float that is not integral is refused.
        what (str): the argument, for the messages.
        n (int, optional): the length it must have.

    Example:
        >>> as_labels(torch.tensor([[0], [1]]), "groups").tolist()  # [N, 1] keys flatten
        [0, 1]
    """
    raw = _to_numpy(values, what, None)
    if raw.ndim == 2 and raw.shape[1] == 1:  # the project's [N, 1] id keys
        raw = raw[:, 0]
    if raw.ndim != 1:
        raise ValueError(f"{what} must be 1-D (or [N, 1]), got shape {list(raw.shape)}.")
    if raw.dtype.kind == "b" or raw.dtype.kind not in "iuf":
        raise TypeError(f"{what} must be integers, got dtype {raw.dtype}.")
    if raw.dtype.kind == "f" and not (np.isfinite(raw).all() and (raw == np.round(raw)).all()):
        raise TypeError(f"{what} must be integers, got non-integral values.")
    labels = raw.astype(np.int64)
    if n is not None and labels.size != n:
        raise ValueError(f"{what} must have one entry per row ({n}), got {labels.size}.")
    return labels
