"""The action head of a chunk network: bin logits or Gaussian parameters, per chunk step.

:class:`ChunkHead` turns a network's per-step features ``[B, H, width]`` into the
parameters of an action-chunk distribution and writes them into the tensordict: bin logits
for :class:`~torchrl_extoken.modules.BinnedChunkDistribution` (with, optionally, a learned
rollout std and a continuous mean offset), or ``loc`` / ``scale`` for
:class:`~torchrl_extoken.modules.ChunkTanhNormal`. Every network that an
:class:`~torchrl_extoken.modules.ExTokenActor` wraps reads out its features through it:
:class:`~torchrl_extoken.modules.ExTokenPolicyNet` and
:class:`~torchrl_extoken.modules.HFPolicyNet`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla import UniformActionTokenizer
from torchrl.data.vla.schema import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY

from ..validation import check_int, num_tokens_of
from .advantage_input import ADVANTAGE_FROM_INPUT, ADVANTAGE_KEY

__all__ = ["ChunkHead", "ChunkNetKeys", "token_input_count"]


@dataclass
class ChunkNetKeys:
    """Configurable tensordict keys of a chunk network (TorchRL's VLA schema by default).

    Example:
        >>> ChunkNetKeys().logits
        ('vla_action', 'logits')
    """

    state: NestedKey = STATE_KEY
    image: NestedKey = IMAGE_KEY
    instruction: NestedKey = INSTRUCTION_KEY
    task_id: NestedKey = "task_id"
    exploration_token: NestedKey = "exploration_token"
    advantage: NestedKey = ADVANTAGE_KEY
    logits: NestedKey = ("vla_action", "logits")
    loc: NestedKey = ("vla_action", "loc")
    scale: NestedKey = ("vla_action", "scale")
    noise_std: NestedKey = ("vla_action", "noise_std")
    mean_offset: NestedKey = ("vla_action", "mean_offset")


def token_input_count(num_tokens, use_token: bool | None) -> tuple[bool, int]:
    """``(use_token, K)`` of a chunk network, checked: ``K`` read from an int or a book.

    Args:
        num_tokens (int or TokenBook): ``K``, or a TokenBook-like object.
        use_token (bool, optional): whether the network reads a token; ``None``: ``K > 0``.

    Raises:
        ValueError: for a negative or non-integer ``K``, or ``use_token=True`` with ``K=0``.

    Example:
        >>> token_input_count(3, None), token_input_count(3, False)
        ((True, 3), (False, 0))
    """
    if not any(hasattr(num_tokens, attr) for attr in ("K", "num_tokens")):
        check_int("num_tokens", num_tokens, 0, strict=True)
    num_tokens = num_tokens_of(num_tokens)
    if num_tokens < 0:
        raise ValueError(f"num_tokens must be >= 0, got {num_tokens}.")
    if use_token is None:
        use_token = num_tokens > 0
    if use_token and num_tokens == 0:
        raise ValueError(
            "use_token=True needs num_tokens >= 1 (the number K of exploration tokens); "
            "got num_tokens=0. Use use_token=False for the unconditioned baseline."
        )
    return bool(use_token), int(num_tokens) if use_token else 0


class ChunkHead:
    """The action head of a chunk network (a mixin of ``TensorDictModuleBase`` subclasses).

    The host sets ``action_head`` (``"bins"`` or ``"continuous"``), ``action_dim``,
    ``chunk_size``, ``num_bins``, ``d_model`` (the width of its features), ``use_token``,
    ``num_tokens``, a ``_tensor_keys`` (:class:`ChunkNetKeys`) and an
    ``observation_keys()`` method (the keys it reads before the token). It calls :meth:`build_head`
    where its initialisation draws the head's weights, then :meth:`start_options`, and
    :meth:`write_head_outputs` at the end of its ``forward``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenPolicyNet
        >>> isinstance(ExTokenPolicyNet(instruction="none"), ChunkHead)
        True
    """

    def build_head(self, width: int) -> None:
        """Builds the linear head from ``width`` features to one chunk step's parameters.

        Its weights start small (std ``0.01``, zero bias), so the initial bin
        distribution is close to uniform, a neutral start.

        Args:
            width (int): the size of the features the head reads.
        """
        out_per_step = self.action_dim * (self.num_bins if self.action_head == "bins" else 2)
        self.head = nn.Linear(width, out_per_step)
        nn.init.normal_(self.head.weight, std=0.01)
        nn.init.zeros_(self.head.bias)
        self._normal_params = NormalParamExtractor() if self.action_head == "continuous" else None

    def start_options(self, *, advantage_input: bool, low: float, high: float) -> None:
        """Starts the options off (fixed rollout std, no mean offset, the indicator read from
        the input), adds the advantage input if asked, sets the action codec, the keys.

        Keyword Args:
            advantage_input (bool): add RECAP's advantage input (zero-initialised).
            low, high (float): the bounds of the bins.
        """
        self.advantage_embedding = None
        self.noise_logit = None
        self.noise_bounds: tuple[float, float] | None = None
        self.offset_head = None
        self.fixed_advantage: int | str | None = ADVANTAGE_FROM_INPUT
        if advantage_input:
            self.add_advantage_input()
        # the action codec is part of the policy: BC targets and sampled chunks must agree
        self.tokenizer = UniformActionTokenizer(self.num_bins, low=low, high=high)
        self._update_keys()

    def _update_keys(self) -> None:
        """Sets ``in_keys`` (the host's ``observation_keys()``, then the token and the
        indicator, those read) and ``out_keys`` (:meth:`head_out_keys`)."""
        k = self._tensor_keys
        in_keys = list(self.observation_keys())
        if self.use_token:
            in_keys.append(k.exploration_token)
        if self.advantage_input:
            in_keys.append(k.advantage)
        self.in_keys = in_keys
        self.out_keys = self.head_out_keys()

    def head_out_keys(self) -> list:
        """The keys :meth:`write_head_outputs` writes, in order."""
        k = self._tensor_keys
        keys = [k.logits] if self.action_head == "bins" else [k.loc, k.scale]
        if self.learned_noise:
            keys.append(k.noise_std)
        if self.mean_offset:
            keys.append(k.mean_offset)
        return keys

    def write_head_outputs(self, tensordict: TensorDictBase, feat: torch.Tensor,
                           batch_shape: torch.Size) -> TensorDictBase:
        """Writes the chunk-distribution parameters read out of ``feat`` into ``tensordict``.

        Args:
            tensordict (TensorDictBase): the output.
            feat (torch.Tensor): the features ``[B, H, d_model]``, ``B`` the number of
                elements of ``batch_shape``.
            batch_shape (torch.Size): the batch shape of ``tensordict``.

        Returns:
            ``tensordict``.
        """
        out = self.head(feat)
        if self.action_head == "bins":
            logits = out.reshape(*batch_shape, self.chunk_size, self.action_dim, self.num_bins)
            tensordict.set(self._tensor_keys.logits, logits)
            if self.learned_noise:
                std = self.noise_std_value().expand(*batch_shape, self.chunk_size, self.action_dim)
                tensordict.set(self._tensor_keys.noise_std, std)
            if self.mean_offset:
                offset = self.offset_head(feat).reshape(*batch_shape, self.chunk_size,
                                                        self.action_dim)
                tensordict.set(self._tensor_keys.mean_offset, offset)
        else:
            out = out.reshape(*batch_shape, self.chunk_size, self.action_dim, 2)
            loc, scale = self._normal_params(out.movedim(-1, -2).flatten(-2, -1))
            tensordict.set(self._tensor_keys.loc, loc)
            tensordict.set(self._tensor_keys.scale, scale)
        return tensordict

    @property
    def mean_offset(self) -> bool:
        """Whether a continuous offset is added to the bins' expected value (:meth:`add_mean_offset`)."""
        return self.offset_head is not None

    def add_mean_offset(self):
        """Adds a continuous, zero-initialised offset to the action the bins decode, in place.

        A linear head on the trunk's features writes ``("vla_action", "mean_offset")``
        ``[*batch, H, action_dim]``, which the distribution adds to its expected bin value
        (and to its argmax), in the Gaussian rollouts and in the greedy action alike. The
        expected bin value moves only through the softmax, whose Jacobian
        ``p_i (c_i - mu)`` is small where a trained head is sharp; the offset is a
        residual with Jacobian 1 (ResiP's residual policy), so GRPO's gradient moves the
        deployed action directly. Zero at first: the actions stay bit-identical until RL
        trains it. Bins head only.

        Returns:
            ``self``.

        Example:
            >>> from torchrl_extoken import modules
            >>> net = modules.ExTokenPolicyNet(instruction="none").add_mean_offset()
            >>> net.mean_offset, net.out_keys[-1]
            (True, ('vla_action', 'mean_offset'))
        """
        if self.action_head != "bins":
            raise ValueError("add_mean_offset() offsets the bins head's decoded action; this "
                             f"network has action_head={self.action_head!r}.")
        if self.mean_offset:
            raise ValueError("This network already has a mean offset.")
        self.offset_head = nn.Linear(self.d_model, self.action_dim, device=self.head.weight.device)
        nn.init.zeros_(self.offset_head.weight)
        nn.init.zeros_(self.offset_head.bias)
        self._update_keys()
        return self

    @property
    def learned_noise(self) -> bool:
        """Whether the Gaussian rollouts' std is a learned parameter (:meth:`add_learned_noise`)."""
        return self.noise_logit is not None

    def add_learned_noise(self, init: float = 0.1, bounds: tuple[float, float] = (0.01, 0.2)
                          ):
        """Makes the std of the Gaussian rollouts a learned, bounded parameter, in place.

        One state-independent value per action dimension (ResiP's log-std; DPPO's
        bounds), ``std = low + (high - low) * sigmoid(theta)``: smooth inside the bounds, so
        that GRPO can narrow the exploration where precision pays (a grasp, a stack) and
        widen it elsewhere, and never leave ``[low, high]``. It starts at ``init``, so the
        distribution is the fixed-std one until RL moves it. The network then also writes
        ``("vla_action", "noise_std")`` ``[*batch, H, action_dim]``. Bins head only.

        Args:
            init (float): the starting std, strictly inside ``bounds``. Defaults to ``0.1``.
            bounds (tuple of float): ``(low, high)``, ``0 < low < high``. Defaults to
                ``(0.01, 0.2)``.

        Returns:
            ``self``.

        Example:
            >>> from torchrl_extoken.modules import ExTokenPolicyNet
            >>> net = ExTokenPolicyNet(instruction="none").add_learned_noise(0.1, (0.01, 0.2))
            >>> round(float(net.noise_std_value()[0]), 6), net.out_keys[-1]
            (0.1, ('vla_action', 'noise_std'))
        """
        if self.action_head != "bins":
            raise ValueError("add_learned_noise() learns the std of the bins head's Gaussian "
                             f"rollouts; this network has action_head={self.action_head!r}.")
        if self.learned_noise:
            raise ValueError("This network already learns its rollout std.")
        low, high = (float(b) for b in bounds)
        if not (0 < low < high) or not math.isfinite(high):
            raise ValueError(f"bounds must be (low, high) with 0 < low < high < inf, got {bounds!r}.")
        if not low < float(init) < high:
            raise ValueError(f"init must lie strictly inside bounds {bounds!r}, got {init!r}.")
        frac = (float(init) - low) / (high - low)
        self.noise_bounds = (low, high)
        self.noise_logit = nn.Parameter(torch.full((self.action_dim,), math.log(frac / (1 - frac)),
                                                   device=self.head.weight.device))
        self._update_keys()
        return self

    def noise_std_value(self) -> torch.Tensor:
        """The learned rollout std ``[action_dim]`` (see :meth:`add_learned_noise`)."""
        if not self.learned_noise:
            raise ValueError("This network's rollout std is not learned (add_learned_noise()).")
        low, high = self.noise_bounds
        return low + (high - low) * torch.sigmoid(self.noise_logit)

    def check_num_tokens(self, source) -> None:
        """Raises if ``source`` (an int or a TokenBook-like object) has another ``K``.

        Args:
            source: an ``int`` or an object with ``num_tokens`` / ``K``.

        Example:
            >>> from torchrl_extoken.modules import ExTokenPolicyNet
            >>> ExTokenPolicyNet(num_tokens=4, instruction="none").check_num_tokens(4)
        """
        k = num_tokens_of(source)
        if not self.use_token:
            raise ValueError(
                f"This policy is the unconditioned baseline (use_token=False) and takes no "
                f"exploration token, but was given a token source with K={k}."
            )
        if k != self.num_tokens:
            raise ValueError(
                f"The token source has K={k} exploration tokens but the policy was built with "
                f"num_tokens={self.num_tokens}; rebuild the policy with num_tokens={k}."
            )

