"""Losses: token-conditioned behaviour cloning (:class:`TokenBCLoss`), GRPO's wiring on
TorchRL's ``ClipPPOLoss`` and ``MCAdvantage`` (:mod:`~torchrl_extoken.objectives.grpo`) and
REINFORCE for the token selector (:class:`TokenReinforceLoss`)."""

from .bc import TokenBCLoss
from .grpo import DEFAULT_CLIP_EPSILON, GRPOLoss, ReferenceKL, make_grpo_buffer, make_grpo_loss
from .reinforce import TokenReinforceLoss

__all__ = ["TokenBCLoss", "GRPOLoss", "ReferenceKL", "make_grpo_buffer", "make_grpo_loss",
           "DEFAULT_CLIP_EPSILON", "TokenReinforceLoss"]
