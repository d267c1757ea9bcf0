"""The token-conditioned policy as a TorchRL actor.

:class:`ExTokenActor` wraps an :class:`~torchrl_extoken.modules.ExTokenPolicyNet` (in
:mod:`torchrl_extoken.modules.policy_net`) into a :class:`~torchrl.modules.ProbabilisticActor`
whose action is a continuous chunk ``[*batch, H, action_dim]`` with one log-prob per
decision, so that it runs unchanged in a collector, in ``ClipPPOLoss`` and in behaviour
cloning.
"""

from __future__ import annotations

import copy

from tensordict import TensorDictBase
from tensordict.nn import InteractionType
from tensordict.utils import NestedKey
from torchrl.modules import ProbabilisticActor

from ..arguments import check_arguments, choice, flag, number
from .distributions import BinnedChunkDistribution, ChunkTanhNormal
from .net_attribute import NetAttribute
from .policy_net import ExTokenPolicyNet

__all__ = ["ExTokenActor"]


#: the rules of :class:`ExTokenActor`'s sampling arguments
ACTOR_ARGUMENTS = {
    "temperature": number(0, low_open=True), "noise_std": number(0, low_open=True),
    "noise_correlation": number(0, 1, high_open=True), "return_dist_params": flag(),
    "log_prob_level": choice("chunk", "element"), "decoding": choice("argmax", "mean"),
    "sampling": choice("bins", "gaussian"),
}


class ExTokenActor(ProbabilisticActor):
    """The token-conditioned policy as a TorchRL actor that outputs action chunks.

    A :class:`~torchrl.modules.ProbabilisticActor` around an :class:`ExTokenPolicyNet`:

    - ``action_head="bins"``: :class:`~torchrl_extoken.modules.BinnedChunkDistribution`;
      the action is the chunk of bin centres ``[*batch, H, action_dim]``;
    - ``action_head="continuous"``: :class:`~torchrl_extoken.modules.ChunkTanhNormal`.

    Either way the log-prob written under ``actor.log_prob_keys[0]`` (``"action_log_prob"``
    by default) is one scalar per decision (summed over ``H`` and the action dimensions),
    as ``ClipPPOLoss`` needs, and ``ClipPPOLoss`` recomputes it exactly from the stored
    chunk through :meth:`get_dist`.

    It implements :class:`~torchrl_extoken.validation.TokenPolicy`: ``chunk_size``,
    ``use_token``, ``num_tokens``, ``token_key``, ``instruction_key`` and
    ``task_table_size`` say how to run it, without reaching into :attr:`net`.

    Unlike ``ProbabilisticActor``, the default interaction type is ``RANDOM``: this actor
    is meant to explore. Evaluation wraps calls in
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` (per-element argmax bins).

    Pair it with :func:`~torchrl_extoken.transforms.make_chunked_env` so that one decision
    executes ``H`` env steps.

    Args:
        net (ExTokenPolicyNet, optional): the network; built from ``net_kwargs`` if omitted.

    Keyword Args:
        action_key (NestedKey): where the chunk is written. Defaults to ``"action"``.
        return_dist_params (bool): also leave the distribution parameters (the bin
            logits ``[*batch, H, action_dim, num_bins]``, or ``loc``/``scale``) in the
            output. Defaults to ``False``, as TorchRL's VLA policies (``return_logits``): the
            logits are 256 times the size of the chunk, would fill rollouts and replay
            buffers, and the loss recomputes them anyway.
        temperature (float): sampling temperature of the bin head (it also enters the
            log-prob, so ratios stay exact). Defaults to ``1.0``.
        log_prob_level (str): ``"chunk"`` (default): one log-prob per decision, summed
            over the chunk; ``"element"``: ``[*batch, H, action_dim]``, one per action
            token, so that ``ClipPPOLoss`` forms and clips a ratio per token.
        decoding (str): the deterministic action of the bin head: ``"argmax"``
            (default) or ``"mean"`` (expected bin centre). See
            :class:`~torchrl_extoken.modules.BinnedChunkDistribution`.
        sampling (str): the bin head's exploration distribution: ``"bins"`` (default,
            the categoricals) or ``"gaussian"`` (a Normal of std ``noise_std`` around the
            expected bin centre, i.e. around the ``"mean"`` decoding).
        noise_std (float): std of the ``"gaussian"`` sampling. Defaults to ``0.1``.
        noise_correlation (float): correlation of the ``"gaussian"`` noise between the
            steps of a chunk (see
            :class:`~torchrl_extoken.modules.BinnedChunkDistribution`). Defaults to ``0.0``.
        default_interaction_type (InteractionType): used when no exploration context is
            set. Defaults to ``InteractionType.RANDOM``.
        **net_kwargs: forwarded to :class:`ExTokenPolicyNet` when ``net`` is omitted.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = ExTokenActor(num_tokens=4, instruction="none", chunk_size=8, seed=0)
        >>> td = TensorDict(
        ...     {("observation", "state"): torch.zeros(3, 31),
        ...      "exploration_token": torch.tensor([[0], [1], [2]])},
        ...     batch_size=[3],
        ... )
        >>> td = actor(td)
        >>> td["action"].shape, td[actor.log_prob_keys[0]].shape
        (torch.Size([3, 8, 4]), torch.Size([3]))
        >>> lp = actor.get_dist(td).log_prob(td["action"])
        >>> bool(torch.allclose(lp, td["action_log_prob"]))
        True
    """

    def __init__(
        self,
        net: ExTokenPolicyNet | None = None,
        *,
        action_key: NestedKey = "action",
        temperature: float = 1.0,
        log_prob_level: str = "chunk",
        decoding: str = "argmax",
        sampling: str = "bins",
        noise_std: float = 0.1,
        noise_correlation: float = 0.0,
        default_interaction_type: InteractionType = InteractionType.RANDOM,
        return_dist_params: bool = False,
        **net_kwargs,
    ) -> None:
        check_arguments(ACTOR_ARGUMENTS, temperature=temperature, noise_std=noise_std,
                        noise_correlation=noise_correlation,
                        return_dist_params=return_dist_params, log_prob_level=log_prob_level,
                        decoding=decoding, sampling=sampling)
        if net is None:
            net = ExTokenPolicyNet(**net_kwargs)
        elif net_kwargs:
            raise TypeError(
                f"Pass either a net or network keyword arguments, not both (got {sorted(net_kwargs)})."
            )
        keys = net.tensor_keys
        if net.action_head == "bins":
            in_keys = {"logits": keys.logits}
            dist_cls = BinnedChunkDistribution
            dist_kwargs = {"tokenizer": net.tokenizer, "temperature": temperature,
                           "log_prob_level": log_prob_level, "decoding": decoding,
                           "sampling": sampling, "noise_std": noise_std,
                           "noise_correlation": float(noise_correlation)}
            if net.learned_noise:
                # the std is the network's output, read like the logits
                in_keys["noise_std"] = keys.noise_std
                del dist_kwargs["noise_std"]
            if net.mean_offset:
                in_keys["mean_offset"] = keys.mean_offset
        else:
            if temperature != 1.0:
                raise ValueError(
                    f"temperature applies to the 'bins' head only, got temperature={temperature} "
                    "with action_head='continuous'."
                )
            in_keys = {"loc": keys.loc, "scale": keys.scale}
            dist_cls = ChunkTanhNormal
            if decoding != "argmax" or sampling != "bins" or noise_correlation:
                raise ValueError(
                    f"decoding and sampling apply to the 'bins' head only, got "
                    f"decoding={decoding!r}, sampling={sampling!r} with "
                    "action_head='continuous' (its deterministic action is the mode)."
                )
            dist_kwargs = {"low": float(net.tokenizer.low), "high": float(net.tokenizer.high),
                           "log_prob_level": log_prob_level}
        super().__init__(
            module=net,
            in_keys=in_keys,
            out_keys=[action_key],
            distribution_class=dist_cls,
            distribution_kwargs=dist_kwargs,
            return_log_prob=True,
            default_interaction_type=default_interaction_type,
        )
        self.action_key = action_key
        self.temperature = float(temperature)
        self.log_prob_level = log_prob_level
        self.decoding = decoding
        self.sampling = sampling
        self.noise_std = float(noise_std)
        self.noise_correlation = float(noise_correlation)
        self.return_dist_params = bool(return_dist_params)
        self._dist_param_keys = list(in_keys.values())
        if not self.return_dist_params:
            self.out_keys = [k for k in self.out_keys if k not in self._dist_param_keys]

    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs) -> TensorDictBase:
        """Samples a chunk (or its mode, under ``DETERMINISTIC``) and its log-prob."""
        out = super().forward(tensordict, tensordict_out=tensordict_out, **kwargs)
        if not self.return_dist_params:
            for key in self._dist_param_keys:
                out.pop(key, None)
            if isinstance(self._dist_param_keys[0], tuple):
                # drop the ("vla_action",) sub-tensordict the logits left behind, if empty
                root = self._dist_param_keys[0][:-1]
                sub = out.get(root, None)
                if isinstance(sub, TensorDictBase) and sub.is_empty():
                    out.pop(root)
        return out

    def set_distribution(
        self,
        *,
        temperature: float | None = None,
        log_prob_level: str | None = None,
        decoding: str | None = None,
        sampling: str | None = None,
        noise_std: float | None = None,
        noise_correlation: float | None = None,
    ) -> ExTokenActor:
        """Changes the action distribution in place; ``None`` keeps a setting.

        The distribution is rebuilt from these settings at every forward, so collection
        and the loss always use the same one: set them once before RL, not in between.

        Keyword Args:
            temperature (float, optional): the bin head's temperature.
            log_prob_level (str, optional): ``"chunk"`` or ``"element"``.
            decoding (str, optional): ``"argmax"`` or ``"mean"``.
            sampling (str, optional): ``"bins"`` or ``"gaussian"`` (bins head only).
            noise_std (float, optional): std of ``"gaussian"`` sampling.
            noise_correlation (float, optional): its correlation between chunk steps.

        Returns:
            ``self``.

        Example:
            >>> actor = ExTokenActor(instruction="none", seed=0)
            >>> actor.set_distribution(temperature=0.7, log_prob_level="element").temperature
            0.7
        """
        kwargs = self.module[-1].distribution_kwargs
        binned = self.net.action_head == "bins"
        if temperature is not None:
            if float(temperature) <= 0:
                raise ValueError(f"temperature must be > 0, got {temperature}.")
            if not binned and float(temperature) != 1.0:
                raise ValueError(f"temperature applies to the 'bins' head only, got "
                                 f"temperature={temperature} with action_head='continuous'.")
            if binned:
                kwargs["temperature"] = float(temperature)
            self.temperature = float(temperature)
        if log_prob_level is not None:
            if log_prob_level not in ("chunk", "element"):
                raise ValueError(
                    f"log_prob_level must be 'chunk' or 'element', got {log_prob_level!r}.")
            kwargs["log_prob_level"] = log_prob_level
            self.log_prob_level = log_prob_level
        for name, value, choices in (("decoding", decoding, ("argmax", "mean")),
                                     ("sampling", sampling, ("bins", "gaussian"))):
            if value is None:
                continue
            # the continuous head has the first choice only
            if value not in choices or (not binned and value != choices[0]):
                raise ValueError(f"{name} must be {choices[0]!r} or {choices[1]!r} (bins head "
                                 f"only), got {value!r}.")
            if binned:
                kwargs[name] = value
            setattr(self, name, value)
        if noise_std is not None:
            if self.learned_noise:
                raise ValueError(f"noise_std={noise_std} fixes the rollout std, but this actor "
                                 "learns it (with_learned_noise()): build it without.")
            if not float(noise_std) > 0:
                raise ValueError(f"noise_std must be > 0, got {noise_std}.")
            if binned:
                kwargs["noise_std"] = float(noise_std)
            self.noise_std = float(noise_std)
        if noise_correlation is not None:
            if not 0.0 <= float(noise_correlation) < 1.0 or (not binned and noise_correlation):
                raise ValueError(f"noise_correlation must be in [0, 1) (bins head only), got "
                                 f"{noise_correlation!r}.")
            if binned:
                kwargs["noise_correlation"] = float(noise_correlation)
            self.noise_correlation = float(noise_correlation)
        return self

    @property
    def action_range(self) -> tuple[float, float]:
        """``(low, high)``: the actions its bins span (``ExTokenPolicyNet(low=, high=)``)."""
        tok = self.net.tokenizer
        return float(tok.low.min()), float(tok.high.max())

    @property
    def learned_noise(self) -> bool:
        """Whether the Gaussian rollouts' std is learned (:meth:`with_learned_noise`)."""
        return self.net.learned_noise

    @property
    def noise_bounds(self) -> tuple[float, float] | None:
        """The learned std's ``(low, high)``, or ``None`` when the std is fixed."""
        return self.net.noise_bounds

    @property
    def mean_offset(self) -> bool:
        """Whether a continuous offset is added to the decoded action (:meth:`with_mean_offset`)."""
        return self.net.mean_offset

    def with_mean_offset(self) -> ExTokenActor:
        """A copy of this actor with a zero-initialised continuous offset on its decoded action.

        See :meth:`ExTokenPolicyNet.add_mean_offset`. The copy acts bit-identically to this
        actor until RL trains the offset; this actor is left untouched. Needs
        ``sampling="gaussian"`` for rollouts (bin samples cannot carry an offset).

        Returns:
            a new :class:`ExTokenActor`.

        Example:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> actor = ExTokenActor(instruction="none", seed=0, sampling="gaussian",
            ...                      decoding="mean")
            >>> td = TensorDict({("observation", "state"): torch.zeros(2, 31)}, [2])
            >>> a = actor.get_dist(td.clone()).mean
            >>> bool(torch.equal(a, actor.with_mean_offset().get_dist(td.clone()).mean))
            True
        """
        net = copy.deepcopy(self.net).add_mean_offset()
        return self._rebuilt(net)

    def _rebuilt(self, net: ExTokenPolicyNet) -> ExTokenActor:
        return type(self)(net, action_key=self.action_key, temperature=self.temperature,
                          log_prob_level=self.log_prob_level, decoding=self.decoding,
                          sampling=self.sampling, noise_std=self.noise_std,
                          noise_correlation=self.noise_correlation,
                          default_interaction_type=self.default_interaction_type,
                          return_dist_params=self.return_dist_params)

    def with_learned_noise(self, init: float | None = None,
                           bounds: tuple[float, float] = (0.01, 0.2)) -> ExTokenActor:
        """A copy of this actor whose Gaussian rollout std is a learned, bounded parameter.

        See :meth:`ExTokenPolicyNet.add_learned_noise`: one std per action dimension,
        starting at ``init`` (default: this actor's ``noise_std``), so the copy samples
        from exactly this actor's distribution until RL trains it. This actor is left
        untouched; use ``sampling="gaussian"`` for the std to matter.

        Args:
            init (float, optional): the starting std.
            bounds (tuple of float): ``(low, high)``. Defaults to ``(0.01, 0.2)`` (DPPO's).

        Returns:
            a new :class:`ExTokenActor`.

        Example:
            >>> actor = ExTokenActor(instruction="none", seed=0, sampling="gaussian")
            >>> learned = actor.with_learned_noise(bounds=(0.01, 0.2))
            >>> learned.learned_noise, [round(v, 4) for v in learned.net.noise_std_value().tolist()]
            (True, [0.1, 0.1, 0.1, 0.1])
        """
        net = copy.deepcopy(self.net).add_learned_noise(
            self.noise_std if init is None else init, bounds)
        return self._rebuilt(net)

    @property
    def net(self) -> ExTokenPolicyNet:
        """The wrapped :class:`ExTokenPolicyNet`."""
        return self.module[0]

    num_tokens = NetAttribute("num_tokens",
                              "``K``, the number of exploration tokens (``0`` for the baseline).")
    use_token = NetAttribute("use_token", "Whether the policy reads an exploration token.")
    chunk_size = NetAttribute("chunk_size", "``H``, the number of env steps per decision.")
    token_key = NetAttribute("tensor_keys.exploration_token",
                             "Where the policy reads its exploration token.")
    advantage_input = NetAttribute("advantage_input", "Whether the policy reads RECAP's advantage "
                                   "indicator (see :class:`ExTokenPolicyNet`).")
    advantage_key = NetAttribute("tensor_keys.advantage",
                                 "Where the policy reads the advantage indicator (when it reads one).")
    fixed_advantage = NetAttribute("fixed_advantage", "The indicator fixed by :meth:`set_advantage` "
                                   '(``"input"``: read from the input).')

    @property
    def instruction_key(self) -> NestedKey | None:
        """Where the policy reads the instruction string, or ``None`` when it reads none."""
        return self.net.tensor_keys.instruction if self.net.instruction == "hash" else None

    @property
    def task_table_size(self) -> int | None:
        """Task ids the policy can look up (``instruction="task_id"``), else ``None``."""
        return self.net.num_tasks if self.net.instruction == "task_id" else None

    def set_advantage(self, advantage) -> ExTokenActor:
        """Fixes the advantage indicator: ``1`` at deployment, ``None`` for unconditioned,
        ``"input"`` to read it from the tensordict (RECAP's SFT). See
        :meth:`ExTokenPolicyNet.set_advantage`.

        Returns:
            ``self``.

        Example:
            >>> actor = ExTokenActor(instruction="none", seed=0).with_advantage_input()
            >>> actor.set_advantage(1).fixed_advantage
            1
        """
        self.net.set_advantage(advantage)
        return self

    def with_advantage_input(self) -> ExTokenActor:
        """A copy of this actor that also reads RECAP's advantage indicator.

        The copy's indicator table starts at zero, so it acts bit-identically to this
        actor until RECAP trains it: a warmed-up policy starts RECAP unchanged. Its
        distribution settings are this actor's; this actor is left untouched.

        Returns:
            a new :class:`ExTokenActor`.

        Example:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> actor = ExTokenActor(instruction="none", seed=0)
            >>> recap = actor.with_advantage_input().set_advantage(1)
            >>> td = TensorDict({("observation", "state"): torch.zeros(2, 31)}, [2])
            >>> a = actor.get_dist(td.clone()).logits
            >>> bool(torch.equal(a, recap.get_dist(td.clone()).logits))
            True
        """
        return self._rebuilt(copy.deepcopy(self.net).add_advantage_input())

    def check_num_tokens(self, source) -> None:
        """See :meth:`ExTokenPolicyNet.check_num_tokens`."""
        self.net.check_num_tokens(source)
