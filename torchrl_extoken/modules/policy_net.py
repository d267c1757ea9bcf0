"""The token-conditioned VLA-like network: observation, instruction and token in, chunk-distribution parameters out.

:class:`ExTokenPolicyNet` reads the observation, the instruction and the exploration
token from a tensordict and writes the parameters of an action-chunk distribution. The
TorchRL actor around it, :class:`~torchrl_extoken.modules.ExTokenActor`, lives in
:mod:`torchrl_extoken.modules.policy`.

With ``use_token=False`` the very same class is the GRPO baseline: the token slot of the
sequence (or of the concatenation) is absent, nothing else changes.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla.schema import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY

from ..arguments import check_arguments, count, number, optional
from .advantage_input import ADVANTAGE_KEY, AdvantageInput
from .chunk_head import ChunkHead, ChunkNetKeys, token_input_count
from .observation import InstructionMode, ObservationEncoder, check_instruction_mode, index_entry
from .policy_inputs import HashedInstructionEmbedding, ImageEncoder
from .seeding import seeded_init

__all__ = ["ExTokenPolicyNet"]

ActionHead = Literal["bins", "continuous"]
Trunk = Literal["transformer", "mlp"]
TokenInput = Literal["slot", "queries", "film"]
TOKEN_INPUTS = ("slot", "queries", "film")

TOKEN_KEY: NestedKey = "exploration_token"
TASK_ID_KEY: NestedKey = "task_id"


#: the rules of :class:`ExTokenPolicyNet`'s size arguments
NET_ARGUMENTS = {
    "state_dim": count(1), "action_dim": count(1), "chunk_size": count(1), "num_bins": count(1),
    "d_model": count(1), "num_layers": count(1), "num_heads": count(1),
    "num_tasks": optional(count(1)), "text_buckets": count(1), "low": number(),
    "high": number(), "seed": optional(count(None)),
}


class ExTokenPolicyNet(ObservationEncoder, ChunkHead, AdvantageInput, TensorDictModuleBase):
    """A small VLA-like network conditioned on an exploration token.

    Inputs, each optional except the state:

    - the proprioceptive/object state ``("observation", "state")`` ``[*batch, S]``;
    - a camera image ``("observation", "image")`` ``[*batch, C, H, W]`` through a small CNN
      (set ``image_shape``);
    - the language instruction, either hashed from ``"language_instruction"`` (unigrams and
      bigrams, see :class:`~torchrl_extoken.modules.HashedInstructionEmbedding`) or looked
      up from ``"task_id"``;
    - the exploration token ``"exploration_token"`` int64 ``[*batch, 1]`` in ``[0, K)``, a
      learned embedding.

    **How the token enters.** With ``trunk="transformer"`` (default), every input becomes
    one ``d_model`` token of a small transformer encoder; the exploration-token embedding is
    *appended to that input sequence*, after the observation and instruction tokens, the
    way ExToken adds its tokens to a VLA's token-embedding layer. ``H`` learned action-query
    tokens follow it; the encoder output at each query is read out as the distribution of
    that chunk step (bidirectional attention, so the queries see the token). With
    ``trunk="mlp"`` (cheaper), the same embeddings are concatenated into an MLP.
    ``token_input="queries"`` adds a second, learned token embedding to *every* action
    query as well (to every chunk step's feature with the MLP), so each chunk step reads
    the token directly instead of through attention to one slot. ``token_input="film"``
    keeps the slot and also modulates the trunk's features after every layer,
    ``h * (1 + gamma_l(token)) + beta_l(token)`` (FiLM, as RT-1 conditions on language):
    a token can then flip the sign of a layout-dependent feature, which "go round the
    obstacle on the left / on the right" needs and an added embedding learns poorly. The
    FiLM tables start at zero, so the untrained network is the slot network.

    **The advantage indicator** (RECAP, :func:`~torchrl_extoken.training.train_recap`).
    With ``advantage_input=True`` the network also reads a binary indicator ``I``
    (``"advantage_indicator"``, int64 ``[*batch, 1]``: ``1`` for a step whose advantage
    exceeds the threshold, ``0`` below it, ``-1`` for "dropped", the unconditioned
    query). Its own three-row embedding table (dropped, ``I=0``, ``I=1``) is added to
    every action query (to every chunk step's feature with the MLP): an input
    independent of the exploration token, which keeps its own table and slot. The table
    starts at zero, so adding the indicator to a warmed-up policy
    (:meth:`~torchrl_extoken.modules.ExTokenActor.with_advantage_input`) leaves its
    actions bit-identical until RECAP trains it. :meth:`set_advantage` fixes the
    indicator for collection and deployment (``1``, or ``None`` for unconditioned), so
    that no env has to write it.

    **Outputs.** ``action_head="bins"`` (default) writes logits
    ``[*batch, H, action_dim, num_bins]`` (OpenVLA-style, 256 uniform bins over ``[-1, 1]``
    per action dimension); ``"continuous"`` writes ``loc``/``scale`` ``[*batch, H,
    action_dim]`` for a :class:`~torchrl_extoken.modules.ChunkTanhNormal`.

    With ``use_token=False`` (or ``num_tokens=0``) the token slot is absent: that network
    is the unconditioned GRPO baseline.

    Keys follow TorchRL's VLA schema (:mod:`torchrl.data.vla.schema`) and can be changed
    through the constructor or :meth:`set_keys`.

    Keyword Args:
        state_dim (int): size of the state vector ``S``. Defaults to ``31``.
        action_dim (int): size of one action. Defaults to ``4``.
        chunk_size (int): chunk horizon ``H``. Defaults to ``8``.
        num_tokens (int or TokenBook): number of exploration tokens ``K``, or a
            TokenBook-like object to read it from (see :func:`num_tokens_of`). Defaults to
            ``0``.
        use_token (bool, optional): read the exploration token. Defaults to
            ``num_tokens > 0``; ``True`` with ``num_tokens=0`` is an error.
        action_head (str): ``"bins"`` or ``"continuous"``. Defaults to ``"bins"``.
        num_bins (int): bins per action dimension. Defaults to ``256``.
        trunk (str): ``"transformer"`` or ``"mlp"``. Defaults to ``"transformer"``.
        token_input (str): ``"slot"`` (the token is one input of the sequence or the
            concatenation), ``"queries"`` (also added to every action query) or ``"film"``
            (also a per-layer feature-wise scale and shift). Defaults to ``"slot"``.
        d_model (int): width of the embeddings and of the trunk. Defaults to ``64``.
        num_layers (int): transformer layers, or hidden layers of the MLP. Defaults to ``2``.
        num_heads (int): attention heads. Defaults to ``4``.
        instruction (str): ``"hash"`` (read the instruction string), ``"task_id"`` or
            ``"none"``. Defaults to ``"hash"``.
        num_tasks (int, optional): size of the task table, required with
            ``instruction="task_id"``.
        text_buckets (int): rows of the hashed instruction table. Defaults to ``1024``.
        image_shape (tuple of int, optional): ``(C, H, W)`` of the camera image; ``None``
            (default) uses no image.
        low (float): lower action bound. Defaults to ``-1.0``.
        high (float): upper action bound. Defaults to ``1.0``.
        seed (int, optional): seeds the parameter initialisation without touching the
            global RNG. Defaults to ``None`` (the global RNG).
        advantage_input (bool): read the RECAP advantage indicator (see above). Defaults
            to ``False``.
        state_key, image_key, instruction_key, task_id_key, token_key, advantage_key
            (NestedKey): input keys.
        logits_key, loc_key, scale_key (NestedKey): output keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = ExTokenPolicyNet(num_tokens=4, instruction="none", chunk_size=8)
        >>> td = TensorDict(
        ...     {("observation", "state"): torch.zeros(2, 31),
        ...      "exploration_token": torch.tensor([[0], [3]])},
        ...     batch_size=[2],
        ... )
        >>> net(td)["vla_action", "logits"].shape
        torch.Size([2, 8, 4, 256])
    """

    observation_role = "policy"

    #: the configurable tensordict keys
    _AcceptedKeys = ChunkNetKeys

    def __init__(
        self,
        *,
        state_dim: int = 31,
        action_dim: int = 4,
        chunk_size: int = 8,
        num_tokens=0,
        use_token: bool | None = None,
        action_head: ActionHead = "bins",
        num_bins: int = 256,
        trunk: Trunk = "transformer",
        token_input: TokenInput = "slot",
        d_model: int = 64,
        num_layers: int = 2,
        num_heads: int = 4,
        instruction: InstructionMode = "hash",
        num_tasks: int | None = None,
        text_buckets: int = 1024,
        image_shape: tuple[int, int, int] | None = None,
        low: float = -1.0,
        high: float = 1.0,
        seed: int | None = None,
        advantage_input: bool = False,
        state_key: NestedKey = STATE_KEY,
        image_key: NestedKey = IMAGE_KEY,
        instruction_key: NestedKey = INSTRUCTION_KEY,
        task_id_key: NestedKey = TASK_ID_KEY,
        token_key: NestedKey = TOKEN_KEY,
        advantage_key: NestedKey = ADVANTAGE_KEY,
        logits_key: NestedKey = ("vla_action", "logits"),
        loc_key: NestedKey = ("vla_action", "loc"),
        scale_key: NestedKey = ("vla_action", "scale"),
    ) -> None:
        super().__init__()
        check_arguments(NET_ARGUMENTS, state_dim=state_dim, action_dim=action_dim,
                        chunk_size=chunk_size, num_bins=num_bins, d_model=d_model,
                        num_layers=num_layers, num_heads=num_heads, num_tasks=num_tasks,
                        text_buckets=text_buckets, low=low, high=high, seed=seed)
        if not low < high:
            raise ValueError(f"low must be < high (the bins span [low, high]), got low={low} "
                             f"and high={high}.")
        use_token, num_tokens = token_input_count(num_tokens, use_token)
        if action_head not in ("bins", "continuous"):
            raise ValueError(f"action_head must be 'bins' or 'continuous', got {action_head!r}.")
        if trunk not in ("transformer", "mlp"):
            raise ValueError(f"trunk must be 'transformer' or 'mlp', got {trunk!r}.")
        if token_input not in TOKEN_INPUTS:
            raise ValueError(f"token_input must be one of {TOKEN_INPUTS}, got {token_input!r}.")
        check_instruction_mode(instruction, num_tasks)
        for name, value in (("state_dim", state_dim), ("action_dim", action_dim),
                            ("chunk_size", chunk_size), ("num_bins", num_bins),
                            ("d_model", d_model), ("num_layers", num_layers)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if trunk == "transformer" and d_model % num_heads:
            raise ValueError(f"d_model ({d_model}) must be divisible by num_heads ({num_heads}).")

        self.state_dim = int(state_dim)
        self.action_dim = int(action_dim)
        self.chunk_size = int(chunk_size)
        self.use_token, self.num_tokens = use_token, num_tokens
        self.action_head = action_head
        self.num_bins = int(num_bins)
        self.trunk_type = trunk
        self.token_input = token_input
        self.d_model = int(d_model)
        self.instruction = instruction
        self.num_tasks = None if num_tasks is None else int(num_tasks)
        self.image_shape = None if image_shape is None else tuple(int(s) for s in image_shape)
        self._tensor_keys = self._AcceptedKeys(
            state=state_key, image=image_key, instruction=instruction_key, task_id=task_id_key,
            exploration_token=token_key, advantage=advantage_key, logits=logits_key,
            loc=loc_key, scale=scale_key,
        )

        with seeded_init(seed):
            self._build(num_layers=num_layers, num_heads=num_heads, text_buckets=text_buckets)
        self.start_options(advantage_input=advantage_input, low=low, high=high)

    def _build(self, *, num_layers: int, num_heads: int, text_buckets: int) -> None:
        d = self.d_model
        self.state_encoder = nn.Sequential(nn.Linear(self.state_dim, d), nn.GELU(), nn.Linear(d, d))
        self.image_encoder = None if self.image_shape is None else ImageEncoder(self.image_shape, d)
        self.text_embedding = None
        self.task_embedding = None
        if self.instruction == "hash":
            self.text_embedding = HashedInstructionEmbedding(d, buckets=text_buckets)
        elif self.instruction == "task_id":
            self.task_embedding = nn.Embedding(self.num_tasks, d)
            nn.init.normal_(self.task_embedding.weight, std=0.02)
        self.token_embedding = None
        if self.use_token:
            self.token_embedding = nn.Embedding(self.num_tokens, d)
            nn.init.normal_(self.token_embedding.weight, std=0.02)
        self.token_query_embedding = None
        if self.use_token and self.token_input == "queries":
            self.token_query_embedding = nn.Embedding(self.num_tokens, d)
            nn.init.normal_(self.token_query_embedding.weight, std=0.02)
        self.token_film = None
        if self.use_token and self.token_input == "film":
            # per token, a (gamma, beta) pair per trunk layer; zero: no modulation at first
            width = d if self.trunk_type == "transformer" else 4 * d
            self._film_shape = (num_layers, 2, width)
            self.token_film = nn.Embedding(self.num_tokens, num_layers * 2 * width)
            nn.init.zeros_(self.token_film.weight)
        n_inputs = self.num_input_slots
        if self.trunk_type == "transformer":
            # one learned embedding per sequence slot: which input a token is, and which
            # chunk step a query is
            self.slot_embedding = nn.Parameter(torch.randn(n_inputs, d) * 0.02)
            self.action_queries = nn.Parameter(torch.randn(self.chunk_size, d) * 0.02)
            layer = nn.TransformerEncoderLayer(
                d, num_heads, dim_feedforward=4 * d, dropout=0.0, activation="gelu",
                batch_first=True, norm_first=True,
            )
            self.trunk = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        else:
            layers: list[nn.Module] = []
            width = n_inputs * d
            for _ in range(num_layers):
                layers += [nn.Linear(width, 4 * d), nn.GELU()]
                width = 4 * d
            # the MLP emits one d_model feature per chunk step and shares the step head, so
            # the head does not grow as H * action_dim * num_bins
            layers.append(nn.Linear(width, self.chunk_size * d))
            self.trunk = nn.Sequential(*layers)
        self.out_norm = nn.LayerNorm(d)
        self.build_head(d)

    @property
    def num_input_slots(self) -> int:
        """Number of input embeddings (sequence tokens before the action queries)."""
        return (
            1
            + (self.image_encoder is not None)
            + (self.instruction != "none")
            + self.use_token
        )

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The keys this module reads and writes."""
        return self._tensor_keys

    def set_keys(self, **kwargs) -> ExTokenPolicyNet:
        """Sets tensordict keys, e.g. ``set_keys(exploration_token="z")``.

        Must be called before the network is wrapped in :class:`ExTokenActor` (the actor
        reads the output keys when it is built).
        """
        for key, value in kwargs.items():
            if key not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{key!r} is not an accepted key; accepted keys are "
                    f"{list(self._AcceptedKeys.__dataclass_fields__)}."
                )
            setattr(self._tensor_keys, key, value)
        self._update_keys()
        return self

    def observation_keys(self) -> list[NestedKey]:
        """The observation keys the network reads: state, image, instruction (those read)."""
        return self.observation_in_keys(state=True)

    def _embeddings(self, td: TensorDictBase
                    ) -> tuple[list[torch.Tensor], torch.Size, torch.Tensor | None]:
        """The input embeddings ``[B, d]`` each, the batch shape, and the query token embedding."""
        k = self._tensor_keys
        state = self.read_state(td)
        batch_shape = state.shape[:-1]
        n = batch_shape.numel()
        query_token = None
        feats = self.observation_features(
            td, batch_shape, state,
            image_hint="Build the env with pixels, or the policy with image_shape=None.")
        if self.use_token:
            token = self._observation_entry(
                td, k.exploration_token, "the exploration token",
                "Wrap the env in an exploration-token transform, or build the policy with "
                "use_token=False for the baseline.",
            )
            token = index_entry(
                token, k.exploration_token, self.num_tokens, "The exploration token", batch_shape
            )
            feats.append(self.token_embedding(token.reshape(n)))
            if self.token_query_embedding is not None:
                query_token = self.token_query_embedding(token.reshape(n))
            elif self.token_film is not None:
                query_token = self.token_film(token.reshape(n))
        return feats, batch_shape, query_token

    def _features(self, feats: list[torch.Tensor], query_token: torch.Tensor | None = None,
                  advantage: torch.Tensor | None = None) -> torch.Tensor:
        """Runs the trunk; returns the normalised features ``[B, H, d_model]`` the heads read.

        ``query_token`` ``[B, d_model]`` (``token_input="queries"``) is added to every
        action query (every chunk step's feature with the MLP); with ``token_input="film"``
        it holds the ``[B, num_layers * 2 * width]`` FiLM parameters. ``advantage``
        ``[B, d_model]``, the indicator's embedding, is added to every action query too.
        """
        b = feats[0].shape[0]
        film = None
        if self.token_film is not None:
            film, query_token = query_token.reshape(b, *self._film_shape), None
        if self.trunk_type == "transformer":
            seq = torch.stack(feats, 1) + self.slot_embedding
            queries = self.action_queries.expand(b, -1, -1)
            if query_token is not None:
                queries = queries + query_token[:, None]
            if advantage is not None:
                queries = queries + advantage[:, None]
            x = torch.cat([seq, queries], 1)
            if film is None:
                x = self.trunk(x)
            else:
                for i, layer in enumerate(self.trunk.layers):
                    x = layer(x)
                    x = x * (1 + film[:, i, 0, None]) + film[:, i, 1, None]
            return self.out_norm(x[:, -self.chunk_size :])
        if film is None:
            out = self.trunk(torch.cat(feats, -1))
        else:
            out = torch.cat(feats, -1)
            for i, (linear, act) in enumerate(self._mlp_hidden()):
                out = act(linear(out)) * (1 + film[:, i, 0]) + film[:, i, 1]
            out = self.trunk[-1](out)
        out = out.reshape(b, self.chunk_size, self.d_model)
        if query_token is not None:
            out = out + query_token[:, None]
        if advantage is not None:
            out = out + advantage[:, None]
        return self.out_norm(out)

    def _mlp_hidden(self) -> list[tuple[nn.Module, nn.Module]]:
        """The MLP trunk's (linear, activation) hidden layers, before its output layer."""
        layers = list(self.trunk)[:-1]
        return list(zip(layers[0::2], layers[1::2]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the chunk-distribution parameters into ``tensordict``."""
        feats, batch_shape, query_token = self._embeddings(tensordict)
        advantage = None
        if self.advantage_input:
            advantage = self._advantage(tensordict, batch_shape, batch_shape.numel())
        feat = self._features(feats, query_token, advantage)
        return self.write_head_outputs(tensordict, feat, batch_shape)
