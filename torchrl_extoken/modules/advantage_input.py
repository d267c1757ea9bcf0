"""The RECAP advantage indicator as an input of the policy network.

RECAP (:func:`~torchrl_extoken.training.train_recap`) conditions the policy on a binary
indicator ``I`` of each step's advantage. :class:`AdvantageInput` gives
:class:`~torchrl_extoken.modules.ExTokenPolicyNet` the indicator's embedding table, the
switch that fixes the indicator for collection and deployment, and the reading of it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from ..validation import require_entry

__all__ = ["AdvantageInput", "ADVANTAGE_KEY", "ADVANTAGE_FROM_INPUT"]

#: where an advantage-conditioned policy reads its indicator I (RECAP): int64 [*batch, 1],
#: 1 (advantage above the threshold), 0 (below) or -1 (dropped: unconditioned)
ADVANTAGE_KEY: NestedKey = "advantage_indicator"
#: :meth:`AdvantageInput.set_advantage` value that reads the indicator from the input
ADVANTAGE_FROM_INPUT = "input"


class AdvantageInput:
    """The advantage-indicator input of a network (a mixin of
    :class:`~torchrl_extoken.modules.ExTokenPolicyNet`).

    The host sets ``advantage_embedding = None`` and ``fixed_advantage =
    ADVANTAGE_FROM_INPUT`` at construction, has ``d_model``, a ``head`` (whose device the
    table follows), ``_tensor_keys.advantage`` and ``_update_keys()``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenPolicyNet
        >>> isinstance(ExTokenPolicyNet(instruction="none"), AdvantageInput)
        True
    """

    @property
    def advantage_input(self) -> bool:
        """Whether the network reads the RECAP advantage indicator."""
        return self.advantage_embedding is not None

    def add_advantage_input(self):
        """Adds the advantage-indicator input in place, with a zero embedding table.

        The network's outputs stay bit-identical until the table is trained (an added
        zero changes no float). Call it before wrapping the network in an actor, or use
        :meth:`~torchrl_extoken.modules.ExTokenActor.with_advantage_input`.

        Returns:
            ``self``.

        Example:
            >>> from torchrl_extoken.modules import ExTokenPolicyNet
            >>> net = ExTokenPolicyNet(instruction="none").add_advantage_input()
            >>> net.advantage_input, net.in_keys[-1]
            (True, 'advantage_indicator')
        """
        if self.advantage_input:
            raise ValueError("This network already reads the advantage indicator.")
        device = self.head.weight.device
        # rows: dropped (-1), I = 0, I = 1
        self.advantage_embedding = nn.Embedding(3, self.d_model, device=device)
        nn.init.zeros_(self.advantage_embedding.weight)
        self._update_keys()
        return self

    def set_advantage(self, advantage: int | str | None):
        """Fixes the indicator for every input, or reads it from the input again.

        Args:
            advantage: ``1`` (condition on a positive advantage: RECAP's deployment and
                collection), ``0``, ``None`` (unconditioned: the dropped indicator), or
                ``"input"`` (default state: read ``"advantage_indicator"`` from the
                tensordict, as RECAP's SFT does).

        Returns:
            ``self``.

        Example:
            >>> from torchrl_extoken.modules import ExTokenPolicyNet
            >>> net = ExTokenPolicyNet(instruction="none", advantage_input=True)
            >>> net.set_advantage(1).fixed_advantage
            1
        """
        if not self.advantage_input:
            raise ValueError(
                f"set_advantage({advantage!r}) conditions on the advantage indicator, but this "
                "policy was built without one (advantage_input=False): build it with "
                "advantage_input=True, or take actor.with_advantage_input().")
        if advantage not in (0, 1, None, ADVANTAGE_FROM_INPUT) or isinstance(advantage, bool):
            raise ValueError(f"advantage must be 1, 0, None (unconditioned) or "
                             f"{ADVANTAGE_FROM_INPUT!r} (read from the input), got {advantage!r}.")
        self.fixed_advantage = advantage
        return self

    def _advantage(self, td: TensorDictBase, batch_shape, n: int) -> torch.Tensor:
        """The indicator's embedding ``[n, d_model]`` (rows: dropped, ``I=0``, ``I=1``)."""
        fixed = self.fixed_advantage
        device = self.advantage_embedding.weight.device
        if fixed != ADVANTAGE_FROM_INPUT:
            row = 0 if fixed is None else int(fixed) + 1
            index = torch.full((n,), row, dtype=torch.long, device=device)
        else:
            key = self._tensor_keys.advantage
            value = require_entry(
                td, key, "the advantage indicator", owner=type(self).__name__,
                hint="Fix it with set_advantage(1) (deployment) or None (unconditioned).")
            if value.shape == batch_shape + (1,):
                value = value.squeeze(-1)
            if value.shape != batch_shape:
                raise ValueError(f"The advantage indicator at key {key!r} must have shape "
                                 f"[*batch, 1] = {list(batch_shape) + [1]}, got "
                                 f"{list(value.shape)}.")
            bad = value[(value < -1) | (value > 1)]
            if bad.numel():
                raise ValueError(f"The advantage indicator at key {key!r} must be 1, 0 or -1 "
                                 f"(dropped), got {sorted(set(bad.tolist()))[:5]}.")
            index = value.reshape(n).long().to(device) + 1
        return self.advantage_embedding(index)
