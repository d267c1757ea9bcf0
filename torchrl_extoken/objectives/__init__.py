"""Losses: token-conditioned behaviour cloning (and the GRPO wiring)."""

from .bc import TokenBCLoss

__all__ = ["TokenBCLoss"]
