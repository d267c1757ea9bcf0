"""Seeded parameter initialisation that leaves the global RNG alone."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["seeded_init"]


@contextlib.contextmanager
def seeded_init(seed: int | None) -> Iterator[None]:
    """Runs its body under ``torch.manual_seed(seed)`` and restores the global CPU RNG after.

    With ``seed=None`` the body draws from the global RNG as it stands (and advances it),
    as an unseeded ``nn.Module`` does.

    Args:
        seed (int, optional): the initialisation seed.

    Example:
        >>> with seeded_init(0):
        ...     a = torch.randn(2)
        >>> with seeded_init(0):
        ...     b = torch.randn(2)
        >>> bool(torch.equal(a, b))
        True
    """
    if seed is None:
        yield
        return
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield
