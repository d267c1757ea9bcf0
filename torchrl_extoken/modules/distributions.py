"""Action-chunk distributions with a log-prob per decision or per action element.

``ClipPPOLoss`` forms one importance ratio per log-prob entry, ``exp(log_prob -
old_log_prob)``. With ``log_prob_level="chunk"`` (default) the log-prob of a whole chunk
``[H, action_dim]`` is summed to the batch shape: one ratio per decision. With
``log_prob_level="element"`` it stays ``[*batch, H, action_dim]``: ``ClipPPOLoss``
broadcasts the decision's advantage over those dims and clips one ratio per action
element (per action *token*), the SimpleVLA-RL / TorchRL ``vla_grpo`` semantics. Both
distributions also expose the per-element terms (for masked behaviour cloning) as
:meth:`log_prob_elements`.
"""

from __future__ import annotations

import math

import torch
from torch import distributions as D
from torchrl.data.vla import UniformActionTokenizer
from torchrl.modules import TanhNormal

from ..validation import check_fraction

__all__ = ["BinnedChunkDistribution", "ChunkTanhNormal", "TemperedCategorical",
           "LOG_PROB_LEVELS", "DECODINGS", "SAMPLINGS"]

LOG_PROB_LEVELS = ("chunk", "element")
DECODINGS = ("argmax", "mean")
SAMPLINGS = ("bins", "gaussian")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}.")
    return value


class BinnedChunkDistribution(D.Distribution):
    """Independent categoricals over action bins, read out as continuous actions.

    The distribution is parametrised by logits of shape ``[*batch, H, action_dim, n_bins]``
    (OpenVLA-style discretisation: each action dimension of each chunk step has its own
    ``n_bins``-way categorical over uniform bins of ``[low, high]``). It speaks continuous
    actions on both sides, so that it drops into a :class:`~torchrl.modules.ProbabilisticActor`
    whose output goes straight to the env:

    - :meth:`sample`, :attr:`mode` and :attr:`deterministic_sample` return **bin centres**
      ``[*batch, H, action_dim]``;
    - :meth:`log_prob` maps an action back to its bin and returns the exact log-probability
      of the chunk, summed over ``H`` and ``action_dim``: one scalar per sample, shape
      ``[*batch]``.

    Because a bin centre maps back to its own bin, ``log_prob(sample())`` is exact, which
    is what lets ``ClipPPOLoss`` recompute the log-probs of collected chunks.

    The binning is :class:`torchrl.data.vla.UniformActionTokenizer` (``floor`` binning,
    bin-centre decoding), reused rather than re-implemented.

    Args:
        logits (torch.Tensor): unnormalised log-probabilities
            ``[*batch, H, action_dim, n_bins]``.

    Keyword Args:
        low (float): lower bound of the action space. Defaults to ``-1.0``.
        high (float): upper bound of the action space. Defaults to ``1.0``.
        temperature (float): sampling temperature; it divides the logits, so sampling and
            :meth:`log_prob` agree. Defaults to ``1.0``.
        tokenizer (UniformActionTokenizer, optional): a prebuilt codec (avoids building
            one per call); must have ``num_bins == n_bins``. Overrides ``low``/``high``.
        log_prob_level (str): ``"chunk"`` (default; :meth:`log_prob` is ``[*batch]``) or
            ``"element"`` (``[*batch, H, action_dim]``, one ratio per action token).
        decoding (str): what :attr:`deterministic_sample` returns: ``"argmax"`` (default;
            the most likely bin of every element) or ``"mean"`` (the expected value of
            the tempered bin distribution, a smoother greedy action).
        sampling (str): the exploration distribution that :meth:`sample` draws from and
            :meth:`log_prob` scores. ``"bins"`` (default): the categoricals themselves.
            ``"gaussian"``: a Normal centred on :attr:`mean` with standard deviation
            ``noise_std`` per element, so exploration is centred on the ``"mean"``
            decoding that evaluation deploys and shrinks to it as ``noise_std -> 0``;
            its gradient moves the expected bin value (through the softmax) towards
            the chunks that succeeded. Behaviour cloning should keep ``"bins"``.
        noise_std (float or torch.Tensor): the Normal's standard deviation with
            ``sampling="gaussian"``, in action units (the box is ``[low, high]``); a tensor
            broadcast against ``[*batch, H, action_dim]`` is a learned std
            (:meth:`~torchrl_extoken.modules.ExTokenPolicyNet.add_learned_noise`). Defaults
            to ``0.1``.
        mean_offset (torch.Tensor, optional): ``[*batch, H, action_dim]``, a continuous
            offset added to the decoded action (:attr:`mean`, :attr:`mode` and the
            Gaussian's centre; :meth:`~torchrl_extoken.modules.ExTokenPolicyNet.add_mean_offset`).
            ``sampling="bins"`` draws bin centres and cannot carry it: an offset needs
            ``"gaussian"``.
        noise_correlation (float): ``rho`` in ``[0, 1)``, the correlation of the Gaussian
            noise between the ``H`` steps of a chunk, per action dimension: covariance
            ``sigma^2 ((1 - rho) I + rho 11^T)``. At ``rho = 0`` (default) the noise is
            white; a larger ``rho`` explores with a whole chunk's worth of one offset (a
            speed or a direction held for ``H`` steps) instead of jitter that the position
            controller averages away. With ``rho > 0`` the log-prob is the joint density of
            the ``H`` steps of each action dimension: ``[*batch, action_dim]`` at
            ``log_prob_level="element"`` (one PPO ratio per dimension and decision).

    Examples:
        >>> import torch
        >>> dist = BinnedChunkDistribution(torch.zeros(2, 8, 4, 256))
        >>> chunk = dist.sample()
        >>> chunk.shape, dist.log_prob(chunk).shape
        (torch.Size([2, 8, 4]), torch.Size([2]))
        >>> bool(torch.allclose(dist.log_prob(chunk), torch.full((2,), -32 * torch.log(torch.tensor(256.0)))))
        True
    """

    arg_constraints = {}
    has_rsample = False

    def __init__(
        self,
        logits: torch.Tensor,
        *,
        low: float = -1.0,
        high: float = 1.0,
        temperature: float = 1.0,
        tokenizer: UniformActionTokenizer | None = None,
        log_prob_level: str = "chunk",
        decoding: str = "argmax",
        sampling: str = "bins",
        noise_std: float | torch.Tensor = 0.1,
        mean_offset: torch.Tensor | None = None,
        noise_correlation: float = 0.0,
    ) -> None:
        self.log_prob_level = _check_choice("log_prob_level", log_prob_level, LOG_PROB_LEVELS)
        self.decoding = _check_choice("decoding", decoding, DECODINGS)
        self.sampling = _check_choice("sampling", sampling, SAMPLINGS)
        if isinstance(noise_std, torch.Tensor):
            if not bool((noise_std > 0).all()):
                raise ValueError(f"noise_std must be > 0, got a tensor with minimum "
                                 f"{float(noise_std.min())}.")
            self.noise_std = noise_std
        else:
            if not noise_std > 0:
                raise ValueError(f"noise_std must be > 0, got {noise_std}.")
            self.noise_std = float(noise_std)
        if logits.ndim < 3:
            raise ValueError(
                "BinnedChunkDistribution expects logits of shape [*batch, H, action_dim, n_bins], "
                f"got shape {tuple(logits.shape)}."
            )
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}.")
        n_bins = logits.shape[-1]
        if tokenizer is None:
            tokenizer = UniformActionTokenizer(n_bins, low=low, high=high)
        elif tokenizer.num_bins != n_bins:
            raise ValueError(
                f"tokenizer has num_bins={tokenizer.num_bins} but the logits have "
                f"{n_bins} bins in their last dimension."
            )
        rho = float(noise_correlation)
        if not 0.0 <= rho < 1.0:
            raise ValueError(f"noise_correlation must be in [0, 1), got {noise_correlation!r}.")
        if rho > 0 and self.sampling != "gaussian":
            raise ValueError("noise_correlation correlates the Gaussian rollouts' noise: it "
                             f"needs sampling='gaussian', got {self.sampling!r}.")
        self.noise_correlation = rho
        if mean_offset is not None and self.sampling != "gaussian":
            raise ValueError("mean_offset shifts the Gaussian rollouts' centre: it needs "
                             f"sampling='gaussian', got {self.sampling!r}.")
        self.mean_offset = mean_offset
        self.tokenizer = tokenizer
        self.temperature = float(temperature)
        self.logits = (logits / self.temperature).log_softmax(-1)
        super().__init__(
            batch_shape=logits.shape[:-3],
            event_shape=logits.shape[-3:-1],
            validate_args=False,
        )

    @property
    def num_bins(self) -> int:
        """Number of bins per action dimension."""
        return self.logits.shape[-1]

    @property
    def probs(self) -> torch.Tensor:
        """Bin probabilities ``[*batch, H, action_dim, n_bins]``."""
        return self.logits.exp()

    def bins(self, action: torch.Tensor) -> torch.Tensor:
        """Maps continuous actions ``[..., H, action_dim]`` to bin indices (int64)."""
        return self.tokenizer.encode(action)

    def decode(self, bins: torch.Tensor) -> torch.Tensor:
        """Maps bin indices to bin centres (continuous actions)."""
        return self.tokenizer.decode(bins).to(self.logits.dtype)

    def _normal(self) -> D.Normal:
        mean = self.mean
        if isinstance(self.noise_std, torch.Tensor):
            return D.Normal(mean, self.noise_std.to(mean.dtype).expand_as(mean))
        return D.Normal(mean, torch.full_like(mean, self.noise_std))

    def _sigma(self, like: torch.Tensor) -> torch.Tensor:
        if isinstance(self.noise_std, torch.Tensor):
            return self.noise_std.to(like.dtype).expand_as(like)
        return torch.full_like(like, self.noise_std)

    def _correlated_log_prob(self, action: torch.Tensor) -> torch.Tensor:
        # the joint density of the H steps of each action dimension, covariance
        # a I + b 11^T with a = sigma^2 (1 - rho), b = sigma^2 rho: eigenvalues a (H - 1
        # times) and a + b H, so the determinant and the inverse are closed-form
        mean = self.mean
        x = action - mean
        var = self._sigma(mean)[..., 0, :] ** 2          # [*batch, A]: constant over H
        h = mean.shape[-2]
        a, b = var * (1 - self.noise_correlation), var * self.noise_correlation
        quad = (x.pow(2).sum(-2) - b / (a + b * h) * x.sum(-2).pow(2)) / a
        logdet = (h - 1) * a.log() + (a + b * h).log()
        return -0.5 * (h * math.log(2 * math.pi) + logdet + quad)

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        """Draws chunks, shape ``[*sample_shape, *batch, H, action_dim]``: bin centres
        (``sampling="bins"``) or Normal draws around :attr:`mean` (``"gaussian"``)."""
        with torch.no_grad():
            if self.sampling == "gaussian" and self.noise_correlation > 0:
                mean = self.mean
                shape = torch.Size(sample_shape) + mean.shape
                rho = self.noise_correlation
                own = torch.randn(shape, dtype=mean.dtype, device=mean.device)
                shared = torch.randn(shape[:-2] + (1, shape[-1]), dtype=mean.dtype,
                                     device=mean.device)
                noise = math.sqrt(1 - rho) * own + math.sqrt(rho) * shared
                return mean + self._sigma(mean) * noise
            if self.sampling == "gaussian":
                return self._normal().sample(torch.Size(sample_shape))
            flat = self.logits.reshape(-1, self.num_bins)
            n = int(torch.Size(sample_shape).numel())
            idx = torch.multinomial(flat.exp(), n, replacement=True)  # [B*H*A, n]
            idx = idx.T.reshape(*sample_shape, *self.logits.shape[:-1])
            return self.decode(idx)

    def _offset(self, action: torch.Tensor) -> torch.Tensor:
        return action if self.mean_offset is None else action + self.mean_offset

    @property
    def mode(self) -> torch.Tensor:
        """The most likely bin centre of every element (plus the mean offset, if any),
        ``[*batch, H, action_dim]``."""
        return self._offset(self.decode(self.logits.argmax(-1)))

    @property
    def mean(self) -> torch.Tensor:
        """The expected bin centre of every element (plus the mean offset, if any),
        ``[*batch, H, action_dim]``."""
        centres = self.decode(torch.arange(self.num_bins, device=self.logits.device))
        return self._offset((self.logits.exp() * centres).sum(-1))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """What ``InteractionType.DETERMINISTIC`` reads: :attr:`mode` or :attr:`mean`."""
        return self.mode if self.decoding == "argmax" else self.mean

    def log_prob_elements(self, action: torch.Tensor) -> torch.Tensor:
        """Per-element log-probs of ``action``, shape ``[*batch, H, action_dim]``.

        With ``sampling="bins"``, actions outside ``[low, high]`` fall into the edge bins
        (the tokenizer clamps); with ``"gaussian"`` these are the Normal's log-densities.
        Correlated noise (``noise_correlation > 0``) has no per-element terms.
        """
        if self.noise_correlation > 0:
            raise ValueError("Correlated Gaussian noise (noise_correlation > 0) has no "
                             "per-element log-prob: use log_prob() (per action dimension).")
        if self.sampling == "gaussian":
            return self._normal().log_prob(action)
        bins = self.bins(action)
        logits = self.logits
        if bins.shape != logits.shape[:-1]:
            # sample_shape-prefixed actions broadcast against the parameters
            logits = logits.expand(*bins.shape, self.num_bins)
        return logits.gather(-1, bins.unsqueeze(-1)).squeeze(-1)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """Log-probability of ``action``: ``[*batch]`` summed over the chunk
        (``log_prob_level="chunk"``) or ``[*batch, H, action_dim]`` (``"element"``;
        ``[*batch, action_dim]`` with correlated noise)."""
        if self.noise_correlation > 0:
            per_dim = self._correlated_log_prob(action)
            return per_dim if self.log_prob_level == "element" else per_dim.sum(-1)
        elements = self.log_prob_elements(action)
        return elements if self.log_prob_level == "element" else elements.sum((-2, -1))

    def entropy(self) -> torch.Tensor:
        """Entropy, reduced like :meth:`log_prob` (a sum of element entropies per chunk).

        With ``sampling="gaussian"`` it is the Normal's, which does not depend on the
        logits: an entropy bonus has no effect there."""
        if self.noise_correlation > 0:
            var = self._sigma(self.mean)[..., 0, :] ** 2
            h = self.mean.shape[-2]
            a, b = var * (1 - self.noise_correlation), var * self.noise_correlation
            per_dim = 0.5 * (h * (1 + math.log(2 * math.pi)) + (h - 1) * a.log()
                             + (a + b * h).log())
            return per_dim if self.log_prob_level == "element" else per_dim.sum(-1)
        if self.sampling == "gaussian":
            elements = self._normal().entropy()
        else:
            elements = -(self.logits.exp() * self.logits).sum(-1)
        return elements if self.log_prob_level == "element" else elements.sum((-2, -1))


class ChunkTanhNormal(TanhNormal):
    """A TanhNormal over a whole action chunk, with a per-step log-prob.

    This is TorchRL's :class:`~torchrl.modules.TanhNormal` with ``event_dims=2``, so that
    :meth:`log_prob` of an action chunk ``[*batch, H, action_dim]`` sums over both
    trailing dimensions into ``[*batch]``. :meth:`log_prob_elements` gives the
    ``[*batch, H, action_dim]`` terms that masked behaviour cloning needs.

    Args:
        loc (torch.Tensor): pre-tanh location ``[*batch, H, action_dim]``.
        scale (torch.Tensor): pre-tanh scale, same shape.

    Keyword Args:
        low (float): lower action bound. Defaults to ``-1.0``.
        high (float): upper action bound. Defaults to ``1.0``.
        upscale (float): see :class:`~torchrl.modules.TanhNormal`. Defaults to ``5.0``.
        log_prob_level (str): ``"chunk"`` (default; ``[*batch]``) or ``"element"``
            (``[*batch, H, action_dim]``).

    Examples:
        >>> import torch
        >>> dist = ChunkTanhNormal(torch.zeros(2, 8, 4), torch.ones(2, 8, 4))
        >>> dist.log_prob(dist.sample()).shape
        torch.Size([2])
    """

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        *,
        low: float = -1.0,
        high: float = 1.0,
        upscale: float = 5.0,
        log_prob_level: str = "chunk",
    ) -> None:
        self.log_prob_level = _check_choice("log_prob_level", log_prob_level, LOG_PROB_LEVELS)
        event_dims = 2 if log_prob_level == "chunk" else 0
        super().__init__(loc, scale, low=low, high=high, upscale=upscale, event_dims=event_dims)
        self._params = (loc, scale)
        self._low, self._high, self._upscale = low, high, upscale

    def log_prob_elements(self, action: torch.Tensor) -> torch.Tensor:
        """Per-element log-densities, ``[*batch, H, action_dim]``."""
        loc, scale = self._params
        per_elem = TanhNormal(
            loc, scale, low=self._low, high=self._high, upscale=self._upscale,
            event_dims=0,
        )
        return per_elem.log_prob(action)


class TemperedCategorical(D.Categorical):
    """A categorical over ``K`` ids at a temperature, with samples shaped ``[*batch, 1]``.

    The distribution of :class:`~torchrl_extoken.modules.TokenSelector`. The temperature
    divides the logits both when sampling and in :meth:`log_prob`, so the log-prob stored
    at collection is the one a REINFORCE or PPO update recomputes (an exact ratio).
    Samples, the mode and :meth:`log_prob` carry a trailing singleton dim, the layout of
    ``"exploration_token"`` and ``"exploration_token_log_prob"`` (``int64 [..., 1]``,
    ``float32 [..., 1]``); :meth:`entropy` does too. The deterministic sample is the
    argmax of the logits (the temperature does not move it).

    Args:
        logits (torch.Tensor): unnormalised log-probabilities ``[*batch, K]``.

    Keyword Args:
        temperature (float): divides the logits; ``> 1`` flattens the distribution.
            Defaults to ``1.0``.
        epsilon (float): in ``[0, 1)``, an epsilon-uniform mixture: the probabilities are
            ``(1 - epsilon) * softmax(logits / temperature) + epsilon / K``, in sampling
            and in :meth:`log_prob` alike (so REINFORCE stays on-policy). It keeps every
            token tried however sure the logits are; the argmax does not move. Defaults
            to ``0.0``.

    A logit of ``-inf`` marks a masked token (a task without that token, see
    :class:`~torchrl_extoken.modules.TokenSelectorNet`'s ``token_mask``): its probability
    is 0, with ``epsilon`` too (the uniform share is spread over the unmasked tokens
    only), and a row whose every logit is ``-inf`` raises ``ValueError``.

    Examples:
        >>> logits = torch.tensor([[2.0, 0.0, 0.0]])
        >>> dist = TemperedCategorical(logits, temperature=2.0)
        >>> dist.deterministic_sample
        tensor([[0]])
        >>> dist.log_prob(torch.tensor([[0]])).shape
        torch.Size([1, 1])
        >>> bool(torch.allclose(dist.log_prob(torch.tensor([[0]])),
        ...                     (logits / 2).log_softmax(-1)[:, :1]))
        True
        >>> TemperedCategorical(torch.tensor([[50.0, 0.0]]), epsilon=0.2).probs
        tensor([[0.9000, 0.1000]])
        >>> TemperedCategorical(torch.tensor([[50.0, 0.0, -float("inf")]]), epsilon=0.2).probs
        tensor([[0.9000, 0.1000, 0.0000]])
    """

    def __init__(self, logits: torch.Tensor, *, temperature: float = 1.0, epsilon: float = 0.0,
                 validate_args=None):
        temperature, epsilon = float(temperature), check_fraction("epsilon", epsilon)
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}.")
        self.temperature, self.epsilon = temperature, epsilon
        self.raw_logits = logits
        # a -inf logit is a masked token (TokenSelectorNet's token_mask): probability 0
        masked = torch.isneginf(logits)
        any_masked = bool(masked.any())
        if any_masked and bool(masked.all(-1).any()):
            rows = torch.nonzero(masked.all(-1).reshape(-1)).flatten()[:10].tolist()
            raise ValueError(f"Every token's logit is -inf in rows {rows} (flattened batch): "
                             "the token mask leaves those rows no token to draw.")
        if epsilon == 0.0:
            super().__init__(logits=logits / temperature, validate_args=validate_args)
        elif not any_masked:
            probs = (1 - epsilon) * (logits / temperature).softmax(-1) + epsilon / logits.shape[-1]
            super().__init__(probs=probs, validate_args=validate_args)
        else:
            # the uniform share goes to the tokens that exist, never to a masked one
            allowed = (~masked).to(logits.dtype)
            uniform = allowed / allowed.sum(-1, keepdim=True)
            probs = (1 - epsilon) * (logits / temperature).softmax(-1) + epsilon * uniform
            super().__init__(probs=probs, validate_args=validate_args)

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        """Draws ids ``[*sample_shape, *batch, 1]`` (int64)."""
        return super().sample(sample_shape).unsqueeze(-1)

    @property
    def mode(self) -> torch.Tensor:
        """The most likely id ``[*batch, 1]``: the argmax of the logits."""
        return self.raw_logits.argmax(-1, keepdim=True)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """What ``ExplorationType.DETERMINISTIC`` returns: :attr:`mode`."""
        return self.mode

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Log-probability ``[*batch, 1]`` of ids ``[*batch, 1]`` (or ``[*batch]``)."""
        value = torch.as_tensor(value)
        if value.ndim == self.logits.ndim:  # [*batch, 1]: drop the trailing id dim
            value = value.squeeze(-1)
        return super().log_prob(value.long()).unsqueeze(-1)

    def entropy(self) -> torch.Tensor:
        """Entropy ``[*batch, 1]`` of the tempered distribution (nats)."""
        return super().entropy().unsqueeze(-1)
