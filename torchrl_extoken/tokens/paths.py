"""Path geometry shared by the trajectory encoders: valid lengths, resampling, task frames."""

from __future__ import annotations

import torch

__all__ = [
    "last_valid_index",
    "resample",
    "resample_at",
    "arc_length_times",
    "time_grid",
    "to_task_frame",
    "rotate_to_task_frame",
]


def last_valid_index(mask: torch.Tensor) -> torch.Tensor:
    """Index of the last valid step of each trajectory.

    Args:
        mask: bool ``[N, T]``, ``True`` on valid steps (a valid prefix, then padding).

    Returns:
        int64 ``[N]``.

    Raises:
        ValueError: if a trajectory has no valid step (naming its row).

    Example:
        >>> last_valid_index(torch.tensor([[True, True, False], [True, False, False]]))
        tensor([1, 0])
    """
    mask = torch.as_tensor(mask, dtype=torch.bool)
    if mask.ndim != 2:
        raise ValueError(f"Expected a [N, T] mask, got shape {tuple(mask.shape)}.")
    n_valid = mask.sum(-1)
    empty = torch.nonzero(n_valid == 0).flatten()
    if empty.numel():
        raise ValueError(
            f"Trajectories {empty[:10].tolist()} have no valid step (mask is all False); "
            "expected at least the initial observation."
        )
    return n_valid - 1


def time_grid(last: torch.Tensor, num_points: int) -> torch.Tensor:
    """Evenly spaced fractional step indices ``0 .. last`` per trajectory.

    Args:
        last: ``[N]`` index of each trajectory's last valid step.
        num_points: points per trajectory (``>= 2``).

    Returns:
        float64 ``[N, num_points]``.

    Example:
        >>> time_grid(torch.tensor([4, 2]), 3).tolist()
        [[0.0, 2.0, 4.0], [0.0, 1.0, 2.0]]
    """
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}.")
    last = torch.as_tensor(last, dtype=torch.int64)
    return torch.linspace(0.0, 1.0, num_points, dtype=torch.float64)[None] * last[:, None]


def arc_length_times(path: torch.Tensor, last: torch.Tensor, num_points: int,
                     eps: float = 1e-9) -> torch.Tensor:
    """Fractional step indices at which ``path`` has covered equally spaced arc lengths.

    The cumulative length of each trajectory's valid prefix (piecewise linear between
    steps) is split into ``num_points - 1`` equal parts; the returned times are where the
    path reaches each part's end, so resampling at them (:func:`resample_at`) gives
    points evenly spaced *along the path*, whatever the speed it was driven at. Steps
    where the path stands still take no arc length, so pauses vanish. A trajectory whose
    path does not move (total length ``<= eps``) falls back to evenly spaced times
    (:func:`time_grid`), so the result is always finite.

    Args:
        path: ``[N, T, d]`` positions (e.g. the end-effector path, in metres).
        last: ``[N]`` index of each trajectory's last valid step.
        num_points: points per trajectory (``>= 2``).
        eps: total length below which a path counts as not moving.

    Returns:
        float64 ``[N, num_points]``, non-decreasing from ``0`` to ``last`` per row.

    Example:
        >>> # moves 1 m in one step, then stands still for two steps
        >>> p = torch.tensor([[[0.0], [1.0], [1.0], [1.0]]])
        >>> arc_length_times(p, torch.tensor([3]), 3).tolist()
        [[0.0, 0.5, 1.0]]
        >>> arc_length_times(torch.zeros(1, 4, 1), torch.tensor([3]), 3).tolist()
        [[0.0, 1.5, 3.0]]
    """
    grid = time_grid(last, num_points)  # validates num_points
    path = torch.as_tensor(path).to(torch.float64)
    if path.ndim != 3:
        raise ValueError(f"Expected a path of shape [N, T, d], got {tuple(path.shape)}.")
    n, t = path.shape[:2]
    last = torch.as_tensor(last, dtype=torch.int64).clamp(0, t - 1)
    seg = torch.linalg.vector_norm(path[:, 1:] - path[:, :-1], dim=-1)  # [N, T-1]
    # segment i joins steps i and i+1: only those inside the valid prefix count
    seg = seg * (torch.arange(1, t)[None, :] <= last[:, None])
    cum = torch.cat([torch.zeros(n, 1, dtype=torch.float64), seg.cumsum(1)], dim=1)  # [N, T]
    total = cum.gather(1, last[:, None])  # [N, 1]
    target = torch.linspace(0.0, 1.0, num_points, dtype=torch.float64)[None] * total
    # first step whose cumulative length reaches the target; cum[i0] < target <= cum[i1]
    i1 = torch.searchsorted(cum.contiguous(), target.contiguous(), side="left")
    i1 = torch.minimum(i1, last[:, None])
    i0 = (i1 - 1).clamp(min=0)
    c0, c1 = cum.gather(1, i0), cum.gather(1, i1)
    denom = c1 - c0
    frac = torch.where(denom > 0, (target - c0) / torch.where(denom > 0, denom, 1.0), 0.0)
    times = torch.where(i1 > 0, i0 + frac.clamp(0.0, 1.0), torch.zeros_like(frac))
    moving = total > eps
    return torch.where(moving, times, grid)


def resample_at(x: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """Values of per-step data at fractional step indices, linearly interpolated.

    Args:
        x: ``[N, T, ...]`` per-step values.
        times: ``[N, P]`` fractional step indices in ``[0, T - 1]`` (e.g. from
            :func:`time_grid` or :func:`arc_length_times`).

    Returns:
        ``[N, P, ...]`` float64.

    Example:
        >>> x = torch.arange(5.0)[None, :, None]
        >>> resample_at(x, torch.tensor([[0.0, 1.5, 4.0]])).flatten().tolist()
        [0.0, 1.5, 4.0]
    """
    x = torch.as_tensor(x).to(torch.float64)
    times = torch.as_tensor(times, dtype=torch.float64)
    n, t = x.shape[:2]
    if times.ndim != 2 or times.shape[0] != n:
        raise ValueError(f"Expected times of shape [{n}, P], got {tuple(times.shape)}.")
    p = times.shape[1]
    times = times.clamp(0.0, t - 1)
    i0 = times.floor().long().clamp(0, t - 1)
    i1 = (i0 + 1).clamp(max=t - 1)
    w = times - i0
    tail = x.shape[2:]
    shape = (n, p) + (1,) * len(tail)

    def take(idx):
        return torch.gather(x, 1, idx.view(shape).expand((n, p) + tail))

    w = w.view(shape)
    return take(i0) * (1 - w) + take(i1) * w


def resample(x: torch.Tensor, last: torch.Tensor, num_points: int) -> torch.Tensor:
    """Resamples each trajectory's valid prefix to ``num_points`` evenly spaced times.

    Time is the resampling axis here: pauses (grasping, releasing) and the order of
    sub-goals are part of the behaviour. For speed-invariant descriptors, resample at
    :func:`arc_length_times` with :func:`resample_at` instead. Values between steps are
    linearly interpolated.

    Args:
        x: ``[N, T, ...]`` per-step values.
        last: ``[N]`` index of each trajectory's last valid step.
        num_points: points per resampled path (``>= 2``).

    Returns:
        ``[N, num_points, ...]`` float tensor.

    Example:
        >>> x = torch.arange(5.0)[None, :, None]
        >>> resample(x, torch.tensor([4]), 3).flatten().tolist()
        [0.0, 2.0, 4.0]
    """
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}.")
    x = torch.as_tensor(x).to(torch.float64)
    t = x.shape[1]
    last = torch.as_tensor(last, dtype=torch.int64).clamp(0, t - 1)
    return resample_at(x, time_grid(last, num_points))


def rotate_to_task_frame(vec: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotates xyz vectors by ``-yaw`` about z (world axes to task-frame axes).

    Args:
        vec: ``[N, ..., 3]``.
        yaw: ``[N]`` task-frame heading (its x axis, in world coordinates).

    Example:
        >>> v = torch.tensor([[0.0, 1.0, 0.5]])  # world +y, with the task x axis along +y
        >>> out = rotate_to_task_frame(v, torch.tensor([torch.pi / 2]))
        >>> torch.allclose(out, torch.tensor([[1.0, 0.0, 0.5]], dtype=torch.float64), atol=1e-6)
        True
    """
    vec = torch.as_tensor(vec, dtype=torch.float64)
    yaw = torch.as_tensor(yaw, dtype=torch.float64).reshape(-1)
    shape = (-1,) + (1,) * (vec.ndim - 2)
    c, s = torch.cos(yaw).view(shape), torch.sin(yaw).view(shape)
    x, y = vec[..., 0], vec[..., 1]
    return torch.stack([c * x + s * y, -s * x + c * y, vec[..., 2]], dim=-1)


def to_task_frame(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Expresses world points in each trajectory's task frame.

    Args:
        points: ``[N, ..., 3]`` world xyz.
        origin: ``[N, 3]`` task-frame origin (the manipulated object's start).
        yaw: ``[N]`` heading of the task frame's x axis (toward the goal).

    Example:
        >>> p = torch.tensor([[[1.0, 1.0, 0.2]]])  # one point, 1 m along the task x axis
        >>> out = to_task_frame(p, torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([torch.pi / 2]))
        >>> torch.allclose(out, torch.tensor([[[1.0, 0.0, 0.2]]], dtype=torch.float64), atol=1e-6)
        True
    """
    points = torch.as_tensor(points, dtype=torch.float64)
    origin = torch.as_tensor(origin, dtype=torch.float64)
    shape = (origin.shape[0],) + (1,) * (points.ndim - 2) + (3,)
    return rotate_to_task_frame(points - origin.view(shape), yaw)
