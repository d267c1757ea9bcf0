"""The token selector: a policy over the ``K`` exploration tokens, given the initial scene.

ExToken's third stage replaces the uniform token draw by a learned choice: at reset, a
small actor reads the initial observation and the instruction and picks the behaviour
token of the episode. :class:`TokenSelectorNet` writes the ``K`` logits;
:class:`TokenSelector` wraps it into a :class:`~torchrl.modules.ProbabilisticActor` over
a :class:`~torchrl_extoken.modules.TemperedCategorical`, which is what
:class:`~torchrl_extoken.transforms.ExplorationTokenTransform` calls with
``source="selector"``. It is trained by cross-entropy on the demos' tokens
(:func:`~torchrl_extoken.training.warmup_selector`) and then by REINFORCE on the success
of the GRPO groups (:class:`~torchrl_extoken.objectives.TokenReinforceLoss`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla.schema import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY
from torchrl.modules import ProbabilisticActor

from ..validation import allowed_tokens, check_fraction, check_int, check_token_mask, num_tokens_of
from .distributions import TemperedCategorical
from .net_attribute import NetAttribute
from .observation import InstructionMode, ObservationEncoder, check_instruction_mode
from .policy_inputs import HashedInstructionEmbedding, ImageEncoder
from .seeding import seeded_init

__all__ = ["TokenSelectorNet", "TokenSelector", "DEFAULT_SELECTOR_TEMPERATURE"]


#: ExToken samples its selector at temperature 2: a warm-started selector stays
#: exploratory while REINFORCE sharpens it
DEFAULT_SELECTOR_TEMPERATURE = 2.0


class TokenSelectorNet(ObservationEncoder, TensorDictModuleBase):
    """An MLP from the initial observation and the instruction to ``K`` token logits.

    Inputs, each optional except that at least one must be read:

    - the state ``("observation", "state")`` ``[*batch, S]`` (``use_state=True``);
    - the instruction: hashed from ``"language_instruction"``
      (:class:`~torchrl_extoken.modules.HashedInstructionEmbedding`), or a learned
      embedding of ``"task_id"`` (``[*batch, 1]``), as in
      :class:`~torchrl_extoken.modules.ExTokenPolicyNet`;
    - a camera image ``("observation", "image")`` ``[*batch, C, H, W]``, through the
      project's small CNN (``image_shape``) or any encoder module (``image_encoder``, e.g.
      a frozen SigLIP tower, :class:`~torchrl_extoken.modules.hf_vision.HFVisionEncoder`).

    The features are concatenated into an MLP whose last layer starts at zero, so an
    untrained selector is the uniform draw of ExToken's exploration.

    **Per-task tokens.** With ``token_mask`` (bool ``[num_tasks, K]``, e.g.
    ``book.token_mask()`` of a book fitted with ``K="auto"``), the network also reads the
    task id and sets the logits of the tokens its task does not have to ``-inf``: their
    probability is 0 at any temperature, the argmax and every sample are tokens the task
    has, and the log-probabilities of those stay finite (as do their gradients). The
    mask is a buffer, saved with the ``state_dict``. Without it (default) nothing is
    masked.

    Args:
        num_tokens (int or TokenBook): ``K`` (or an object to read it from, see
            :func:`~torchrl_extoken.validation.num_tokens_of`).

    Keyword Args:
        state_dim (int): ``S``. Defaults to ``31``.
        use_state (bool): read the state. Defaults to ``True``.
        instruction (str): ``"hash"``, ``"task_id"`` or ``"none"``. Defaults to ``"hash"``.
        num_tasks (int, optional): the task table's size, required with
            ``instruction="task_id"``.
        text_buckets (int): rows of the hashed instruction table. Defaults to ``1024``.
        image_shape (tuple of int, optional): ``(C, H, W)``: read the image through an
            :class:`~torchrl_extoken.modules.ImageEncoder`.
        image_encoder (nn.Module, optional): read the image through this module instead
            (``[B, C, H, W] -> [B, F]``); its ``out_features`` attribute gives ``F``, or
            pass ``image_features``.
        image_features (int, optional): ``F`` of ``image_encoder``.
        hidden_dim (int): width of the embeddings and hidden layers. Defaults to ``64``.
        num_layers (int): hidden layers of the MLP. Defaults to ``2``.
        seed (int, optional): seeds the initialisation without touching the global RNG.
        state_key, image_key, instruction_key, task_id_key (NestedKey): input keys.
        logits_key (NestedKey): output key. Defaults to ``"exploration_token_logits"``.
        token_mask (torch.Tensor, optional): bool ``[num_tasks, K]``, the tokens each task
            id has; the task id is then read at ``task_id_key``.

    Examples:
        >>> from tensordict import TensorDict
        >>> net = TokenSelectorNet(4, instruction="task_id", num_tasks=2, seed=0)
        >>> td = TensorDict({("observation", "state"): torch.zeros(3, 31),
        ...                  "task_id": torch.tensor([[0], [1], [1]])}, [3])
        >>> net(td)["exploration_token_logits"].shape
        torch.Size([3, 4])
        >>> mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
        >>> masked = TokenSelectorNet(4, instruction="task_id", num_tasks=2, token_mask=mask)
        >>> masked(td)["exploration_token_logits"][0].tolist()
        [0.0, 0.0, -inf, -inf]
    """

    observation_role = "selector"

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys of :class:`TokenSelectorNet`."""

        state: NestedKey = STATE_KEY
        image: NestedKey = IMAGE_KEY
        instruction: NestedKey = INSTRUCTION_KEY
        task_id: NestedKey = "task_id"
        logits: NestedKey = "exploration_token_logits"

    def __init__(
        self,
        num_tokens,
        *,
        state_dim: int = 31,
        use_state: bool = True,
        instruction: InstructionMode = "hash",
        num_tasks: int | None = None,
        text_buckets: int = 1024,
        image_shape: tuple[int, int, int] | None = None,
        image_encoder: nn.Module | None = None,
        image_features: int | None = None,
        hidden_dim: int = 64,
        num_layers: int = 2,
        seed: int | None = None,
        state_key: NestedKey = STATE_KEY,
        image_key: NestedKey = IMAGE_KEY,
        instruction_key: NestedKey = INSTRUCTION_KEY,
        task_id_key: NestedKey = "task_id",
        logits_key: NestedKey = "exploration_token_logits",
        token_mask: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.num_tokens = check_int("num_tokens", num_tokens_of(num_tokens))
        # a None buffer is left out of the state_dict: an unmasked selector saves no mask
        self.register_buffer("token_mask", None if token_mask is None
                             else check_token_mask(token_mask, self.num_tokens).clone())
        check_instruction_mode(instruction, num_tasks)
        if image_shape is not None and image_encoder is not None:
            raise ValueError("Pass image_shape (the built-in CNN) or image_encoder, not both.")
        if image_encoder is not None and image_features is None:
            image_features = getattr(image_encoder, "out_features", None)
            if not isinstance(image_features, int):
                raise ValueError(
                    f"Cannot read the feature size of {type(image_encoder).__name__}: give it "
                    "an integer out_features attribute or pass image_features."
                )
        has_image = image_shape is not None or image_encoder is not None
        if not (use_state or instruction != "none" or has_image):
            raise ValueError("TokenSelectorNet reads nothing: enable the state, the instruction "
                             "or an image.")
        self.state_dim = check_int("state_dim", state_dim)
        self.use_state = bool(use_state)
        self.instruction = instruction
        self.num_tasks = None if num_tasks is None else int(num_tasks)
        self.hidden_dim = check_int("hidden_dim", hidden_dim)
        self._tensor_keys = self._AcceptedKeys(
            state=state_key, image=image_key, instruction=instruction_key,
            task_id=task_id_key, logits=logits_key,
        )
        with seeded_init(seed):
            d = self.hidden_dim
            width = 0
            self.state_encoder = None
            if self.use_state:
                self.state_encoder = nn.Sequential(nn.Linear(self.state_dim, d), nn.GELU())
                width += d
            self.text_embedding = self.task_embedding = None
            if instruction == "hash":
                self.text_embedding = HashedInstructionEmbedding(d, buckets=text_buckets)
                width += d
            elif instruction == "task_id":
                # a task's row is its prior over tokens: std 1, not the policy's 0.02, so
                # that tasks start apart and the MLP can give each its own best token
                self.task_embedding = nn.Embedding(self.num_tasks, d)
                width += d
            self.image_encoder = None
            if image_shape is not None:
                self.image_encoder = ImageEncoder(image_shape, d)
                width += d
            elif image_encoder is not None:
                self.image_encoder = image_encoder
                width += int(image_features)
            layers: list[nn.Module] = []
            for _ in range(check_int("num_layers", num_layers, low=0)):
                layers += [nn.Linear(width, d), nn.GELU()]
                width = d
            self.trunk = nn.Sequential(*layers)
            self.head = nn.Linear(width, self.num_tokens)
            # zero head: the untrained selector draws uniformly, like ExToken's exploration
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
        self._update_keys()

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The keys this module reads and writes."""
        return self._tensor_keys

    def set_keys(self, **kwargs) -> TokenSelectorNet:
        """Sets tensordict keys, e.g. ``set_keys(task_id="task")``. Returns ``self``."""
        for key, value in kwargs.items():
            if key not in self._AcceptedKeys.__dataclass_fields__:
                raise KeyError(f"{key!r} is not a key of {type(self).__name__}; expected one of "
                               f"{sorted(self._AcceptedKeys.__dataclass_fields__)}.")
            setattr(self._tensor_keys, key, value)
        self._update_keys()
        return self

    def _update_keys(self) -> None:
        k = self._tensor_keys
        in_keys = self.observation_in_keys(state=self.use_state)
        if self.token_mask is not None and k.task_id not in in_keys:
            in_keys.append(k.task_id)
        self.in_keys = in_keys
        self.out_keys = [k.logits]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the token logits ``[*batch, K]`` under ``logits_key``."""
        k = self._tensor_keys
        batch_shape = tensordict.batch_size
        n = batch_shape.numel()
        state = self.read_state(tensordict, batch_shape) if self.use_state else None
        feats = self.observation_features(tensordict, batch_shape, state)
        logits = self.head(self.trunk(torch.cat(feats, -1)))
        if self.token_mask is not None:
            task = self.read_task(tensordict, batch_shape, self.token_mask.shape[0],
                                  "the task id (for token_mask)")
            allowed = allowed_tokens(self.token_mask, task.reshape(n),
                                     what=f"The task ids at key {k.task_id!r}")
            logits = logits.masked_fill(~allowed, float("-inf"))
        tensordict.set(k.logits, logits.reshape(*batch_shape, self.num_tokens))
        return tensordict


class TokenSelector(ProbabilisticActor):
    """A TorchRL actor that picks one of ``K`` exploration tokens from the initial scene.

    A :class:`~torchrl.modules.ProbabilisticActor` around a :class:`TokenSelectorNet`,
    over a :class:`~torchrl_extoken.modules.TemperedCategorical` with
    ``return_log_prob=True``. It writes the token ``int64 [*batch, 1]`` under
    ``token_key`` and its log-probability ``[*batch, 1]`` under ``log_prob_key``, the
    layout :class:`~torchrl_extoken.transforms.ExplorationTokenTransform` reads with
    ``source="selector"`` (it calls the selector on the reset observation).

    **Temperature.** The logits are divided by ``temperature`` (default ``2.0``) both
    when sampling and in the log-prob, so :meth:`get_dist` recomputes exactly the
    log-prob stored at collection. Under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the token is the argmax of
    the logits. The default interaction type is ``RANDOM``: the selector explores.
    Samples use the global torch RNG (seed with ``torch.manual_seed``).

    Args:
        net (TokenSelectorNet, optional): the network; built from ``num_tokens`` and
            ``net_kwargs`` if omitted.
        num_tokens (int or TokenBook, optional): ``K``, when ``net`` is omitted.

    Keyword Args:
        temperature (float): sampling temperature. Defaults to ``2.0``.
        epsilon (float): epsilon-uniform mixture of the sampling distribution (and of
            its log-prob), see :class:`~torchrl_extoken.modules.TemperedCategorical`.
            Defaults to ``0.0``.
        token_key (NestedKey): where the token is written. Defaults to
            ``"exploration_token"``.
        log_prob_key (NestedKey): where its log-prob is written. Defaults to
            ``"exploration_token_log_prob"``.
        default_interaction_type (InteractionType): used when no exploration context is
            set. Defaults to ``InteractionType.RANDOM``.
        **net_kwargs: forwarded to :class:`TokenSelectorNet`, e.g.
            ``token_mask=book.token_mask()`` for a book with per-task token counts
            (``fit_tokens(..., K="auto")``): the tokens a task lacks get logit ``-inf``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> selector = TokenSelector(num_tokens=4, instruction="task_id", num_tasks=2, seed=0)
        >>> td = TensorDict({("observation", "state"): torch.zeros(3, 31),
        ...                  "task_id": torch.tensor([[0], [1], [1]])}, [3])
        >>> td = selector(td)
        >>> td["exploration_token"].shape, td["exploration_token_log_prob"].shape
        (torch.Size([3, 1]), torch.Size([3, 1]))
        >>> lp = selector.get_dist(td).log_prob(td["exploration_token"])
        >>> bool(torch.allclose(lp, td["exploration_token_log_prob"]))
        True
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     greedy = selector(td.clone())["exploration_token"]
        >>> bool((greedy == td["exploration_token_logits"].argmax(-1, keepdim=True)).all())
        True
    """

    def __init__(
        self,
        net: TokenSelectorNet | None = None,
        num_tokens=None,
        *,
        temperature: float = DEFAULT_SELECTOR_TEMPERATURE,
        epsilon: float = 0.0,
        token_key: NestedKey = "exploration_token",
        log_prob_key: NestedKey = "exploration_token_log_prob",
        default_interaction_type: InteractionType = InteractionType.RANDOM,
        **net_kwargs,
    ) -> None:
        if net is None:
            if num_tokens is None:
                raise TypeError("TokenSelector needs a net or num_tokens (K).")
            net = TokenSelectorNet(num_tokens, **net_kwargs)
        elif net_kwargs:
            raise TypeError(
                f"Pass either a net or network keyword arguments, not both (got {sorted(net_kwargs)})."
            )
        elif num_tokens is not None and num_tokens_of(num_tokens) != net.num_tokens:
            raise ValueError(f"num_tokens={num_tokens_of(num_tokens)} but the net has "
                             f"K={net.num_tokens}.")
        temperature = float(temperature)
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}.")
        super().__init__(
            module=net,
            in_keys={"logits": net.tensor_keys.logits},
            out_keys=[token_key],
            distribution_class=TemperedCategorical,
            distribution_kwargs={"temperature": temperature, "epsilon": check_fraction("epsilon", epsilon)},
            return_log_prob=True,
            log_prob_key=log_prob_key,
            default_interaction_type=default_interaction_type,
        )
        self.token_key = token_key

    @property
    def net(self) -> TokenSelectorNet:
        """The wrapped :class:`TokenSelectorNet`."""
        return self.module[0]

    num_tokens = NetAttribute("num_tokens", "``K``, the number of exploration tokens.")
    logits_key = NetAttribute("tensor_keys.logits", "Where the network writes the logits.")

    @property
    def temperature(self) -> float:
        """The sampling temperature (it also enters the log-prob)."""
        return float(self.module[-1].distribution_kwargs["temperature"])

    def set_temperature(self, temperature: float) -> TokenSelector:
        """Changes the temperature in place (sampling and log-prob alike). Returns ``self``.

        Example:
            >>> TokenSelector(num_tokens=3, seed=0).set_temperature(1.0).temperature
            1.0
        """
        temperature = float(temperature)
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}.")
        self.module[-1].distribution_kwargs["temperature"] = temperature
        return self

    @property
    def epsilon(self) -> float:
        """The epsilon-uniform mixture of the sampling distribution (and log-prob)."""
        return float(self.module[-1].distribution_kwargs.get("epsilon", 0.0))

    def set_epsilon(self, epsilon: float) -> TokenSelector:
        """Changes the epsilon-uniform mixture in place. Returns ``self``.

        Example:
            >>> TokenSelector(num_tokens=3, seed=0).set_epsilon(0.1).epsilon
            0.1
        """
        self.module[-1].distribution_kwargs["epsilon"] = check_fraction("epsilon", epsilon)
        return self

    def check_num_tokens(self, source) -> None:
        """Raises if ``source`` (an int, a TokenBook, a transform) declares another ``K``.

        Example:
            >>> TokenSelector(num_tokens=3, seed=0).check_num_tokens(4)
            Traceback (most recent call last):
            ...
            ValueError: The token source has K=4 exploration tokens but the selector picks among K=3.
        """
        k = num_tokens_of(source)
        if k != self.num_tokens:
            raise ValueError(f"The token source has K={k} exploration tokens but the selector "
                             f"picks among K={self.num_tokens}.")
