"""Losses: token-conditioned behaviour cloning of action chunks (:class:`TokenBCLoss`)."""

from .bc import TokenBCLoss

__all__ = ["TokenBCLoss"]
