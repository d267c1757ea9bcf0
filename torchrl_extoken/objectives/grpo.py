"""GRPO for action-chunk policies, wired from TorchRL's own pieces.

GRPO here is exactly: ``G`` rollouts from one initial state form a group; the return
``R`` of a rollout is its binary success; the advantage is ``(R - mean) / std`` within the
group; the policy loss is PPO's clipped surrogate with an asymmetric clip ``(0.2, 0.28)``
and no critic; groups whose mean success falls outside ``keep_return_bounds`` (all-fail
and all-success groups) are dropped.

Nothing of that is re-implemented here:

- :class:`torchrl.objectives.llm.MCAdvantage` computes the group advantages on whole
  trajectories as a replay-buffer transform, and drops the groups outside
  ``keep_return_bounds`` (:func:`make_grpo_buffer`);
- :class:`torchrl.objectives.ClipPPOLoss` with ``critic_network=None`` is the loss
  (:func:`make_grpo_loss`). When the actor's log-prob is per action element
  (``ExTokenActor(log_prob_level="element")``), ``ClipPPOLoss`` broadcasts the decision's
  advantage over the chunk and clips one ratio per action token, the SimpleVLA-RL /
  TorchRL ``vla_grpo`` ("per token") semantics.

What this module adds is the one term those classes do not have: an optional KL penalty
to a frozen reference policy (the warm-up policy), :class:`ReferenceKL`.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.llm import MCAdvantage

from ..validation import MissingKeyError

__all__ = ["GRPOLoss", "make_grpo_loss", "make_grpo_buffer", "ReferenceKL",
           "DEFAULT_CLIP_EPSILON"]

DEFAULT_CLIP_EPSILON = (0.2, 0.28)


class GRPOLoss(ClipPPOLoss):
    """``ClipPPOLoss`` that names a missing input instead of reaching for a critic.

    Without a critic, ``ClipPPOLoss`` answers a missing advantage with "Critic network
    is not specified"; GRPO's advantage comes from ``MCAdvantage`` instead, so a missing
    entry is a wiring error this class reports by key. Everything else is
    ``ClipPPOLoss``'s; build it with :func:`make_grpo_loss`.

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> loss = make_grpo_loss(ExTokenActor(instruction="none", seed=0))
        >>> isinstance(loss, ClipPPOLoss)
        True
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """See :meth:`torchrl.objectives.ClipPPOLoss.forward`."""
        keys = self.tensor_keys
        for key, what in ((keys.advantage, "the group advantage (MCAdvantage writes it)"),
                          (keys.sample_log_prob, "the behaviour log-prob (the actor writes it)"),
                          (keys.action, "the action")):
            if tensordict.get(key, None) is None:
                present = sorted(map(str, tensordict.keys(True, True)))
                raise MissingKeyError(
                    f"GRPOLoss expected {what} at key {key!r}, but the batch has no such "
                    f"entry. Present keys: {present}.")
        return super().forward(tensordict)


def make_grpo_loss(
    actor: TensorDictModuleBase,
    *,
    clip_epsilon: float | tuple[float, float] = DEFAULT_CLIP_EPSILON,
    entropy_coef: float = 0.0,
    advantage_key="advantage",
) -> ClipPPOLoss:
    """The GRPO policy loss: ``ClipPPOLoss`` with no critic and a precomputed advantage.

    The loss reads the actor's stored log-prob (``actor.log_prob_keys[0]``) as the
    behaviour log-prob and recomputes the current one through ``actor.get_dist``, so a
    collection policy and a loss that share the actor (and its temperature) give a ratio
    of exactly 1 before the first update.

    The entropy term is always computed, so that ``"entropy"`` is logged; its weight is
    ``entropy_coef`` (``0`` by default: GRPO as the peers run it has no entropy bonus).

    Args:
        actor: the policy, e.g. an :class:`~torchrl_extoken.modules.ExTokenActor`.

    Keyword Args:
        clip_epsilon (float or (low, high)): the clip range of the ratio,
            ``[1 - low, 1 + high]``. Defaults to ``(0.2, 0.28)``.
        entropy_coef (float): weight of the entropy bonus. Defaults to ``0.0``.
        advantage_key (NestedKey): where the group advantage is read. Defaults to
            ``"advantage"``.

    Returns:
        a configured :class:`GRPOLoss` (a :class:`~torchrl.objectives.ClipPPOLoss`).

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="none", seed=0)
        >>> loss = make_grpo_loss(actor)
        >>> loss.critic_network is None, loss.tensor_keys.sample_log_prob
        (True, 'action_log_prob')
    """
    if isinstance(clip_epsilon, tuple | list):
        if len(clip_epsilon) != 2 or min(clip_epsilon) <= 0:
            raise ValueError(
                f"clip_epsilon must be a positive float or a (low, high) pair of positive "
                f"floats, got {clip_epsilon!r}."
            )
        clip_epsilon = (float(clip_epsilon[0]), float(clip_epsilon[1]))
    elif float(clip_epsilon) <= 0:
        raise ValueError(f"clip_epsilon must be > 0, got {clip_epsilon!r}.")
    if entropy_coef < 0:
        raise ValueError(f"entropy_coef must be >= 0, got {entropy_coef}.")
    loss = GRPOLoss(
        actor_network=actor,
        critic_network=None,
        clip_epsilon=clip_epsilon,
        entropy_bonus=True,
        entropy_coeff=float(entropy_coef),
        normalize_advantage=False,  # MCAdvantage already standardised it within groups
    )
    loss.set_keys(advantage=advantage_key, sample_log_prob=actor.log_prob_keys[0],
                  action=getattr(actor, "action_key", "action"))
    return loss


def make_grpo_buffer(
    group_size: int,
    capacity: int,
    *,
    minibatch_size: int,
    keep_return_bounds: tuple[float, float] | None = (0.1, 0.9),
    group_key="group_id",
) -> ReplayBuffer:
    """A one-step replay buffer whose write path computes GRPO group advantages.

    ``MCAdvantage`` is appended as a transform: every complete group of ``group_size``
    trajectories written to the buffer gets ``advantage = (R - mean) / std`` (unbiased
    std, clamped at 1e-6, so a zero-variance group gives zeros, never NaN), and groups
    whose mean return is outside ``keep_return_bounds`` are not written at all. Reads
    sample decisions without replacement, epoch after epoch.

    Args:
        group_size (int): ``G``, rollouts per initial state.
        capacity (int): decisions the buffer holds (one RL step's worth).

    Keyword Args:
        minibatch_size (int): decisions per :meth:`~torchrl.data.ReplayBuffer.sample`.
        keep_return_bounds ((float, float), optional): keep groups with mean return
            strictly inside these bounds (dynamic sampling). ``(0.1, 0.9)`` drops the
            all-fail and all-success groups for any ``G <= 10``. ``None`` keeps all.
        group_key (NestedKey): the key that says which rollouts share an initial state.
            Defaults to ``"group_id"``.

    Returns:
        a :class:`~torchrl.data.ReplayBuffer` with the ``MCAdvantage`` transform.

    Examples:
        >>> rb = make_grpo_buffer(8, 1000, minibatch_size=64)
        >>> type(rb.transform[0]).__name__
        'MCAdvantage'
    """
    if int(group_size) < 2:
        raise ValueError(
            f"group_size (G) must be >= 2: a group advantage needs at least two rollouts "
            f"per initial state, got {group_size}."
        )
    if keep_return_bounds is not None:
        lo, hi = keep_return_bounds
        if not lo < hi:
            raise ValueError(
                f"keep_return_bounds must be (low, high) with low < high, got "
                f"{keep_return_bounds!r}."
            )
        keep_return_bounds = (float(lo), float(hi))
    rb = ReplayBuffer(
        storage=LazyTensorStorage(int(capacity)),
        sampler=SamplerWithoutReplacement(drop_last=False),
        batch_size=int(minibatch_size),
    )
    rb.append_transform(
        MCAdvantage(
            grpo_size=int(group_size),
            prompt_key=group_key,
            trajectory_return="sum",
            keep_return_bounds=keep_return_bounds,
        )
    )
    return rb


class ReferenceKL(nn.Module):
    """Exact KL divergence from the current policy to a frozen reference policy.

    ``KL(pi || pi_ref)`` of the action distributions at the batch's observations, summed
    over the chunk's elements and averaged over the batch. For the bin head it is exact
    (a sum over bins); other heads fall back to a one-sample estimate at the stored
    action. Both policies use the same temperature, so the penalty measures how far RL
    moved the policy, not the sampling temperature.

    Args:
        actor: the policy being trained.

    Keyword Args:
        reference: a frozen copy to measure against; default: a deep copy of ``actor``
            taken now (the warm-up policy, when built before RL starts).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="none", seed=0)
        >>> kl = ReferenceKL(actor)
        >>> td = TensorDict({("observation", "state"): torch.zeros(4, 31)}, [4])
        >>> float(kl(td))
        0.0
    """

    def __init__(self, actor: TensorDictModuleBase, *, reference=None) -> None:
        super().__init__()
        self.actor = actor
        ref = copy.deepcopy(actor) if reference is None else reference
        for p in ref.parameters():
            p.requires_grad_(False)
        # a list, not an attribute: the frozen copy is not a trainable submodule
        self._reference = [ref]

    @property
    def reference(self):
        """The frozen reference policy."""
        return self._reference[0]

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Returns the mean KL over the batch (a scalar with gradients to ``actor``)."""
        dist = self.actor.get_dist(tensordict.copy())
        with torch.no_grad():
            ref = self.reference.get_dist(tensordict.copy())
        if hasattr(dist, "logits") and hasattr(ref, "logits"):
            kl = (dist.logits.exp() * (dist.logits - ref.logits)).sum(-1)
        else:
            action = tensordict.get(getattr(self.actor, "action_key", "action"))
            kl = dist.log_prob(action) - ref.log_prob(action)
        return kl.reshape(tensordict.shape.numel(), -1).sum(-1).mean()
