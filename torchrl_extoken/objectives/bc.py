"""Token-conditioned behaviour cloning of action chunks (the warm-up SFT loss)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.data.vla.schema import ACTION_IS_PAD_KEY, ACTION_KEY

from ..modules.distributions import BinnedChunkDistribution
from ..validation import MissingKeyError
from .keyed_loss import KeyedLoss

__all__ = ["TokenBCLoss"]


class TokenBCLoss(KeyedLoss):
    """Negative log-likelihood of demonstrated action chunks under a chunk policy.

    The actor (an :class:`~torchrl_extoken.modules.ExTokenActor`, or any probabilistic
    actor whose distribution has ``log_prob_elements``) is evaluated on the observation,
    instruction and, for a token-conditioned policy, the demo's exploration token. With
    the bin head this is the cross-entropy over the 256 bins of every action dimension of
    every chunk step, the SFT loss of OpenVLA-style policies. Padded chunk steps (past the
    end of a demo, ``action_is_pad == True``) are left out.

    Conditioning is entirely the actor's business: the same loss trains the
    token-conditioned policy and the unconditioned baseline on the same samples (the
    baseline does not read the token entry).

    ``loss_bc`` is the mean NLL per valid action element (per step, per dimension), so
    its scale does not depend on ``H``. Detached diagnostics: ``bin_accuracy`` (argmax bin
    equals the target bin; bin head only), ``action_error`` (mean ``|mode - target|``) and
    ``entropy`` (mean per-element entropy; bin head only).

    Args:
        actor_network (ProbabilisticTensorDictSequential): the chunk policy.

    Keyword Args:
        mask_padding (bool): leave the padded chunk steps out of the loss. ``False`` trains
            on them too (they repeat the demo's last action: "hold still at the end").
            Defaults to ``True``.
        target_margin (float): continuous head only: targets are clipped to
            ``[low + margin, high - margin]`` so that the tanh density of a demo action at
            exactly ``±1`` (the gripper) stays finite. Defaults to ``1e-3``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=4, seed=0)
        >>> loss = TokenBCLoss(actor)
        >>> data = TensorDict({
        ...     ("observation", "state"): torch.zeros(8, 31),
        ...     "exploration_token": torch.zeros(8, 1, dtype=torch.long),
        ...     "action": torch.rand(8, 4, 4) * 2 - 1,
        ...     "action_is_pad": torch.zeros(8, 4, dtype=torch.bool),
        ... }, [8])
        >>> out = loss(data)
        >>> out["loss_bc"].backward()
        >>> sorted(out.keys())
        ['action_error', 'bin_accuracy', 'entropy', 'loss_bc']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys of :class:`TokenBCLoss`.

        Attributes:
            action (NestedKey): the demonstrated chunk ``[*B, H, action_dim]``.
                Defaults to ``"action"``.
            action_is_pad (NestedKey): bool ``[*B, H]``, ``True`` for padded chunk
                steps; a missing entry means no padding. Defaults to ``"action_is_pad"``
                (TorchRL's VLA schema).
        """

        action: NestedKey = ACTION_KEY
        action_is_pad: NestedKey = ACTION_IS_PAD_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc", "bin_accuracy", "action_error", "entropy"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        mask_padding: bool = True,
        target_margin: float = 1e-3,
    ) -> None:
        super().__init__()
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(
                f"TokenBCLoss needs a probabilistic actor with get_dist(), got "
                f"{type(actor_network).__name__}."
            )
        self.mask_padding = bool(mask_padding)
        self.target_margin = float(target_margin)
        self.convert_to_functional(actor_network, "actor_network")

    def _in_key_list(self) -> list[NestedKey]:
        keys = [self.tensor_keys.action, *self.actor_network.in_keys]
        if self.mask_padding:
            keys.append(self.tensor_keys.action_is_pad)
        return keys

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_bc`` and the diagnostics on a batch of (observation, chunk) pairs."""
        target = tensordict.get(self.tensor_keys.action, None)
        if target is None:
            raise MissingKeyError(
                f"TokenBCLoss expected the demonstrated action chunk at key "
                f"{self.tensor_keys.action!r}; build training samples with "
                "torchrl_extoken.training.chunk_dataset."
            )
        if target.ndim < tensordict.ndim + 2:
            raise ValueError(
                f"The action at {self.tensor_keys.action!r} must be a chunk "
                f"[*batch, H, action_dim] = {list(tensordict.batch_size)} + [H, action_dim], "
                f"got shape {list(target.shape)}."
            )
        pad = tensordict.get(self.tensor_keys.action_is_pad, None) if self.mask_padding else None
        valid = (
            torch.ones(target.shape[:-1], dtype=torch.bool, device=target.device)
            if pad is None
            else ~pad.to(torch.bool)
        )
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(tensordict.copy())
        binned = isinstance(dist, BinnedChunkDistribution)
        if not binned:
            low, high = float(dist.low), float(dist.high)
            target = target.clamp(low + self.target_margin, high - self.target_margin)
        log_prob = dist.log_prob_elements(target)  # [*B, H, A]
        weight = valid.unsqueeze(-1).expand_as(log_prob).to(log_prob.dtype)
        n_valid = weight.sum().clamp_min(1.0)
        loss = -(log_prob * weight).sum() / n_valid

        with torch.no_grad():
            mode = dist.mode if binned else dist.deterministic_sample
            action_error = ((mode - target).abs() * weight).sum() / n_valid
            if binned:
                hit = (dist.logits.argmax(-1) == dist.bins(target)).to(weight.dtype)
                bin_accuracy = (hit * weight).sum() / n_valid
                elem_entropy = -(dist.logits.exp() * dist.logits).sum(-1)
                entropy = (elem_entropy * weight).sum() / n_valid
            else:
                bin_accuracy = entropy = torch.full_like(loss, float("nan"))
        return TensorDict(
            {
                "loss_bc": loss,
                "bin_accuracy": bin_accuracy.detach(),
                "action_error": action_error.detach(),
                "entropy": entropy.detach(),
            }
        )
