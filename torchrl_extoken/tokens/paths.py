"""Path geometry shared by the trajectory encoders: valid lengths, resampling, task frames."""

from __future__ import annotations

import torch

__all__ = ["last_valid_index", "resample", "to_task_frame", "rotate_to_task_frame"]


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


def resample(x: torch.Tensor, last: torch.Tensor, num_points: int) -> torch.Tensor:
    """Resamples each trajectory's valid prefix to ``num_points`` evenly spaced times.

    Time, not arc length, is the resampling axis: pauses (grasping, releasing) and the
    order of sub-goals are part of the behaviour, and arc length would erase them.
    Values between steps are linearly interpolated.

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
    n, t = x.shape[:2]
    last = torch.as_tensor(last, dtype=torch.int64).clamp(0, t - 1)
    s = torch.linspace(0.0, 1.0, num_points, dtype=torch.float64)[None] * last[:, None]
    i0 = s.floor().long().clamp(0, t - 1)
    i1 = torch.minimum(i0 + 1, last[:, None])
    w = s - i0
    tail = x.shape[2:]
    shape = (n, num_points) + (1,) * len(tail)

    def take(idx):
        return torch.gather(x, 1, idx.view(shape).expand((n, num_points) + tail))

    w = w.view(shape)
    return take(i0) * (1 - w) + take(i1) * w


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
