"""A ``transformers`` causal LM as the trunk of the token-conditioned chunk policy.

:class:`HFPolicyNet` builds each decision's input sequence the way a VLA does: the
instruction as prompt tokens, the exploration token appended to the prompt
(:func:`~torchrl_extoken.modules.hf.append_exploration_embedding`, after
:func:`~torchrl_extoken.modules.hf.add_exploration_tokens` added ``K`` special tokens to the
vocabulary), the state as one embedding (a linear projection into the hidden size), then
``H`` learned action queries. The backbone's last hidden state at the queries goes through
the project's action head (:class:`~torchrl_extoken.modules.chunk_head.ChunkHead`: bins or
Gaussian), so :class:`~torchrl_extoken.modules.HFActor` wraps it exactly as
:class:`~torchrl_extoken.modules.ExTokenActor` wraps its own network.

``transformers`` is an optional dependency (``pip install torchrl-extoken[hf]``): the
network takes the model and tokenizer objects it is given, and only
:meth:`HFPolicyNet.from_config`, :meth:`HFPolicyNet.from_pretrained` and
:func:`word_tokenizer` import it. Nothing here downloads: ``from_pretrained`` reads a
local directory only.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from ..arguments import check_arguments, choice, count, number, optional
from .advantage_input import AdvantageInput
from .chunk_head import ChunkHead, ChunkNetKeys, token_input_count
from .hf import add_exploration_tokens, append_exploration_embedding, exploration_token_ids
from .observation import ObservationEncoder, index_entry
from .policy_inputs import instruction_strings
from .seeding import seeded_init

__all__ = ["HFPolicyNet", "HF_INSTRUCTION_MODES", "word_tokenizer"]

#: how :class:`HFPolicyNet` gets its prompt: the instruction string, or a task id's text
HF_INSTRUCTION_MODES = ("text", "task_id")

#: the rules of :class:`HFPolicyNet`'s size arguments
HF_NET_ARGUMENTS = {
    "state_dim": count(1), "action_dim": count(1), "chunk_size": count(1), "num_bins": count(1),
    "max_prompt_tokens": optional(count(1)), "low": number(), "high": number(),
    "seed": optional(count(None)), "action_head": choice("bins", "continuous"),
    "instruction": choice(*HF_INSTRUCTION_MODES),
}


def word_tokenizer(texts: Sequence[str]):
    """A word-level ``transformers`` tokenizer over the words of ``texts``, built locally.

    For a small randomly initialised backbone that has no tokenizer of its own: one
    vocabulary entry per lower-cased word, plus ``[UNK]`` and ``[PAD]`` (ids 0 and 1).

    Args:
        texts (sequence of str): the instructions the policy will read.

    Returns:
        a ``transformers.PreTrainedTokenizerFast``.

    Example:
        >>> tok = word_tokenizer(["pick up the cube", "open the drawer"])  # doctest: +SKIP
        >>> tok("Open the cube")["input_ids"]  # doctest: +SKIP
        [6, 4, 5]
    """
    if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
        raise TypeError(f"texts must be a sequence of strings, got {texts!r}.")
    import transformers
    from tokenizers import Tokenizer, normalizers
    from tokenizers.models import WordLevel
    from tokenizers.pre_tokenizers import Whitespace

    words = sorted({w for t in texts for w in t.lower().split()})
    vocab = {w: i for i, w in enumerate(["[UNK]", "[PAD]", *words])}
    core = Tokenizer(WordLevel(vocab, unk_token="[UNK]"))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = Whitespace()
    return transformers.PreTrainedTokenizerFast(tokenizer_object=core, unk_token="[UNK]",
                                                pad_token="[PAD]")


def _switch_off_dropout(model: nn.Module) -> None:
    # GRPO's ratio needs one distribution at collection and in the loss, and the loss runs
    # in train mode: a dropout would make the ratio random from the first minibatch on
    for module in model.modules():
        if isinstance(module, nn.Dropout):
            module.p = 0.0
        for name in ("attention_dropout", "dropout"):
            if isinstance(getattr(module, name, None), float):
                setattr(module, name, 0.0)


class HFPolicyNet(ObservationEncoder, ChunkHead, AdvantageInput, TensorDictModuleBase):
    """A ``transformers`` causal LM conditioned on the instruction, the state and an exploration token.

    One decision's input sequence, left-padded to ``max_prompt_tokens`` prompt tokens (a
    fixed length, so every batch runs the same shapes and collection and the loss give
    the same log-probs):

    ``[pad ... pad, instruction tokens, <extoken_k>, state, query_1 ... query_H]``

    - the **instruction** is the prompt: the ``"language_instruction"`` string
      (``instruction="text"``), or the text of the task id's entry of ``instructions``
      (``instruction="task_id"``), tokenised by ``tokenizer``;
    - the **exploration token** ``<extoken_k>`` is one of ``K`` special tokens the
      network adds to the tokenizer and to the backbone's embeddings at construction
      (:func:`~torchrl_extoken.modules.hf.add_exploration_tokens`; a tokenizer that
      already holds ``K`` of them, e.g. a saved HF policy, keeps its own), appended to
      the prompt with :func:`~torchrl_extoken.modules.hf.append_exploration_embedding`;
    - the **state** ``("observation", "state")`` ``[*batch, S]`` enters as one embedding,
      a linear projection into the backbone's hidden size;
    - ``H`` learned **action queries** follow. The causal backbone lets each query read
      the whole prompt; its last hidden state is the feature of that chunk step, read out
      by the project's action head (bins or Gaussian, see
      :class:`~torchrl_extoken.modules.ExTokenPolicyNet`).

    With ``advantage_input=True`` (RECAP) the indicator's zero-initialised table is added
    to every action query, as in :class:`~torchrl_extoken.modules.ExTokenPolicyNet`, so
    :meth:`~torchrl_extoken.modules.ExTokenActor.with_advantage_input` starts from the
    same actions. The backbone's dropout is switched off at construction (the PPO ratio
    must be exactly 1 at the first minibatch). The network owns the backbone (it resizes
    its embeddings) and a copy of the tokenizer, ``text_tokenizer`` (``tokenizer`` is the
    action codec, as in :class:`~torchrl_extoken.modules.ExTokenPolicyNet`).

    Args:
        backbone: a ``transformers`` causal LM (``PreTrainedModel`` with
            ``get_input_embeddings`` and a ``base_model`` that takes ``inputs_embeds``).
        tokenizer: its ``transformers`` tokenizer (see :func:`word_tokenizer` for a local
            one).

    Keyword Args:
        instruction (str): ``"task_id"`` (default) or ``"text"``.
        instructions (sequence of str, optional): the instruction of each task id
            (required with ``instruction="task_id"``).
        max_prompt_tokens (int, optional): the prompt's length in tokens; a longer
            instruction is an error. Defaults to the longest of ``instructions`` with
            ``"task_id"``, ``32`` with ``"text"``.
        num_tokens (int or TokenBook): ``K``. Defaults to ``0``.
        use_token (bool, optional): read the exploration token. Defaults to ``K > 0``.
        state_dim (int): ``S``. Defaults to ``31``.
        action_dim (int): size of one action. Defaults to ``4``.
        chunk_size (int): ``H``. Defaults to ``8``.
        action_head (str): ``"bins"`` (default) or ``"continuous"``.
        num_bins (int): bins per action dimension. Defaults to ``256``.
        low, high (float): the action bounds. Default to ``-1.0`` and ``1.0``.
        seed (int, optional): seeds the new parameters (state projection, queries, head,
            the exploration tokens' rows). Defaults to ``None`` (the global RNG).
        advantage_input (bool): read RECAP's advantage indicator. Defaults to ``False``.
        keys (dict, optional): tensordict keys to change, by
            :class:`~torchrl_extoken.modules.ChunkNetKeys` field, e.g.
            ``{"state": ("observation", "proprio")}``.

    Examples:
        >>> import transformers  # doctest: +SKIP
        >>> texts = ["pick up the red cube", "open the drawer"]
        >>> tok = word_tokenizer(texts)  # doctest: +SKIP
        >>> config = transformers.GPT2Config(vocab_size=len(tok), n_embd=32, n_layer=2,
        ...                                  n_head=2, n_positions=64)  # doctest: +SKIP
        >>> net = HFPolicyNet.from_config(config, tok, num_tokens=3, instructions=texts,
        ...                               chunk_size=4, seed=0)  # doctest: +SKIP
        >>> td = TensorDict({("observation", "state"): torch.zeros(2, 31),  # doctest: +SKIP
        ...                  "task_id": torch.tensor([[0], [1]]),
        ...                  "exploration_token": torch.tensor([[0], [2]])}, [2])
        >>> net(td)["vla_action", "logits"].shape  # doctest: +SKIP
        torch.Size([2, 4, 4, 256])
    """

    observation_role = "policy"

    #: the configurable tensordict keys (``image`` is not read)
    _AcceptedKeys = ChunkNetKeys

    def __init__(
        self,
        backbone: nn.Module,
        tokenizer,
        *,
        instruction: str = "task_id",
        instructions: Sequence[str] | None = None,
        max_prompt_tokens: int | None = None,
        num_tokens=0,
        use_token: bool | None = None,
        state_dim: int = 31,
        action_dim: int = 4,
        chunk_size: int = 8,
        action_head: str = "bins",
        num_bins: int = 256,
        low: float = -1.0,
        high: float = 1.0,
        seed: int | None = None,
        advantage_input: bool = False,
        keys: Mapping[str, NestedKey] | None = None,
    ) -> None:
        super().__init__()
        check_arguments(HF_NET_ARGUMENTS, state_dim=state_dim, action_dim=action_dim,
                        chunk_size=chunk_size, num_bins=num_bins,
                        max_prompt_tokens=max_prompt_tokens, low=low, high=high, seed=seed,
                        action_head=action_head, instruction=instruction)
        if not low < high:
            raise ValueError(f"low must be < high (the bins span [low, high]), got low={low} "
                             f"and high={high}.")
        if not all(hasattr(backbone, m) for m in ("get_input_embeddings", "base_model")):
            raise TypeError(f"backbone must be a transformers causal LM (with "
                            f"get_input_embeddings and base_model), got {type(backbone).__name__}.")
        if not hasattr(tokenizer, "convert_tokens_to_ids"):
            raise TypeError(f"tokenizer must be a transformers tokenizer, got "
                            f"{type(tokenizer).__name__}.")
        use_token, num_tokens = token_input_count(num_tokens, use_token)
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        self.chunk_size, self.num_bins = int(chunk_size), int(num_bins)
        self.use_token, self.num_tokens = use_token, num_tokens
        self.action_head = action_head
        self.instruction = instruction
        fields = self._AcceptedKeys.__dataclass_fields__
        unknown = sorted(set(keys or {}) - set(fields))
        if unknown:
            raise ValueError(f"keys holds {unknown}, which are not keys of the network; its "
                             f"keys are {list(fields)}.")
        self._tensor_keys = self._AcceptedKeys(**(keys or {}))
        self.backbone = backbone
        self.text_tokenizer = copy.deepcopy(tokenizer)
        self.pad_id = self._pad_id()
        self.instructions = self._check_instructions(instructions)
        if max_prompt_tokens is None:
            max_prompt_tokens = 32 if self.instructions is None else max(
                len(self.text_tokenizer(t)["input_ids"]) for t in self.instructions)
        self.max_prompt_tokens = int(max_prompt_tokens)
        self.num_tasks = None if self.instructions is None else len(self.instructions)
        _switch_off_dropout(backbone)
        embeddings = backbone.get_input_embeddings()
        self.d_model = int(embeddings.embedding_dim)
        with seeded_init(seed):
            self.state_proj = nn.Linear(self.state_dim, self.d_model)
            self.action_queries = nn.Parameter(torch.randn(self.chunk_size, self.d_model) * 0.02)
            self.build_head(self.d_model)
        token_ids = self._exploration_token_ids(seed) if use_token else torch.zeros(0, dtype=torch.long)
        self.register_buffer("token_ids", token_ids, persistent=False)
        rows = backbone.get_input_embeddings().weight.shape[0]
        if len(self.text_tokenizer) > rows:
            raise ValueError(f"The tokenizer holds {len(self.text_tokenizer)} tokens but the "
                             f"backbone embeds {rows} ids: give the tokenizer saved with the model.")
        self._prompt_cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if self.instructions is not None:
            ids, mask = zip(*(self._encode(t) for t in self.instructions))
            self.register_buffer("task_prompt_ids", torch.stack(ids), persistent=False)
            self.register_buffer("task_prompt_mask", torch.stack(mask), persistent=False)
        self.start_options(advantage_input=advantage_input, low=low, high=high)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, config, tokenizer, *, seed: int | None = None, **kwargs) -> HFPolicyNet:
        """A network over a randomly initialised causal LM built from a ``transformers`` config.

        Args:
            config: a ``transformers.PretrainedConfig`` of a causal LM (``LlamaConfig``,
                ``GPT2Config``, ...); its ``vocab_size`` must cover ``tokenizer``.
            tokenizer: the tokenizer.

        Keyword Args:
            seed (int, optional): seeds the backbone's and the network's initialisation.
            **kwargs: the other :class:`HFPolicyNet` arguments.

        Example:
            >>> net = HFPolicyNet.from_config(config, tok, instructions=texts)  # doctest: +SKIP
        """
        import transformers

        vocab = getattr(config, "vocab_size", None)
        if not isinstance(vocab, int) or vocab < len(tokenizer):
            raise ValueError(f"config.vocab_size must cover the tokenizer's {len(tokenizer)} "
                             f"tokens, got vocab_size={vocab!r}.")
        with seeded_init(seed):
            backbone = transformers.AutoModelForCausalLM.from_config(config)
        return cls(backbone, tokenizer, seed=seed, **kwargs)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, tokenizer=None, **kwargs) -> HFPolicyNet:
        """A network over the causal LM (and tokenizer) saved in the local directory ``path``.

        Only local files are read (``local_files_only=True``): nothing is downloaded.

        Args:
            path (path): a directory written by ``save_pretrained``.
            tokenizer (optional): the tokenizer; default: the one saved in ``path``.

        Keyword Args:
            **kwargs: the other :class:`HFPolicyNet` arguments (``seed`` seeds the new
                parameters only).

        Raises:
            FileNotFoundError: naming ``path`` when it is not a directory.

        Example:
            >>> net = HFPolicyNet.from_pretrained("models/tiny", instructions=texts)  # doctest: +SKIP
        """
        if not Path(path).is_dir():
            raise FileNotFoundError(f"model={str(path)!r} is not a local directory; give the "
                                    "directory save_pretrained() wrote (nothing is downloaded).")
        import transformers

        backbone = transformers.AutoModelForCausalLM.from_pretrained(path, local_files_only=True)
        if tokenizer is None:
            tokenizer = transformers.AutoTokenizer.from_pretrained(path, local_files_only=True)
        return cls(backbone, tokenizer, **kwargs)

    def _pad_id(self) -> int:
        tok = self.text_tokenizer
        for pad in (tok.pad_token_id, getattr(tok, "eos_token_id", None)):
            if pad is not None:
                return int(pad)
        raise ValueError("The tokenizer has neither a pad_token nor an eos_token to pad the "
                         "prompt with: set tokenizer.pad_token.")

    def _check_instructions(self, instructions) -> list[str] | None:
        if instructions is None:
            if self.instruction == "task_id":
                raise ValueError("instruction='task_id' needs instructions, the text of each "
                                 "task id (e.g. get_suite(name).instructions), got None.")
            return None
        if isinstance(instructions, str) or not all(isinstance(t, str) for t in instructions) \
                or not len(instructions):
            raise ValueError(f"instructions must be a non-empty list of strings, one per task "
                             f"id, got {instructions!r}.")
        return list(instructions)

    def _exploration_token_ids(self, seed: int | None) -> torch.Tensor:
        tok, k = self.text_tokenizer, self.num_tokens
        if "<extoken_0>" in tok.get_vocab():
            ids = exploration_token_ids(tok, k)
            rows = self.backbone.get_input_embeddings().weight.shape[0]
            if int(ids.max()) >= rows:
                raise ValueError(f"The tokenizer holds the exploration tokens up to id "
                                 f"{int(ids.max())}, but the backbone embeds {rows} ids: give "
                                 "the backbone those tokens were added to.")
            return ids
        return add_exploration_tokens(self.backbone, tok, k, seed=0 if seed is None else seed)

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The keys this module reads and writes."""
        return self._tensor_keys

    def observation_keys(self) -> list[NestedKey]:
        """The state's key, then the instruction's (``"text"``) or the task id's."""
        k = self._tensor_keys
        return [k.state, k.instruction if self.instruction == "text" else k.task_id]

    # ------------------------------------------------------------------ the prompt
    def _encode(self, text: str) -> tuple[torch.Tensor, torch.Tensor]:
        """``text``'s ids and mask ``[max_prompt_tokens]``, left-padded."""
        ids = list(self.text_tokenizer(text)["input_ids"])
        if len(ids) > self.max_prompt_tokens:
            raise ValueError(f"The instruction {text!r} is {len(ids)} tokens long, more than "
                             f"max_prompt_tokens={self.max_prompt_tokens}: build the policy "
                             "with a larger max_prompt_tokens.")
        pad = self.max_prompt_tokens - len(ids)
        return (torch.tensor([self.pad_id] * pad + ids, dtype=torch.long),
                torch.tensor([0] * pad + [1] * len(ids), dtype=torch.long))

    def prompt(self, td: TensorDictBase, batch_shape: torch.Size) -> tuple[torch.Tensor, torch.Tensor]:
        """The prompt ids and attention mask ``[B, max_prompt_tokens]`` of each element of ``td``.

        Args:
            td (TensorDictBase): the input (its instruction string or task id).
            batch_shape (torch.Size): its batch shape.
        """
        n = batch_shape.numel()
        if self.instruction == "task_id":
            task = self.read_task(td, batch_shape).reshape(n).to(self.task_prompt_ids.device)
            return self.task_prompt_ids[task], self.task_prompt_mask[task]
        value = self._observation_entry(td, self._tensor_keys.instruction,
                                        "the language instruction",
                                        "Or build the policy with instruction='task_id'.")
        texts = instruction_strings(value, n)
        index: dict[str, int] = {}
        inverse = [index.setdefault(t, len(index)) for t in texts]
        for text in index:
            if text not in self._prompt_cache:
                self._prompt_cache[text] = self._encode(text)
        device = self.action_queries.device
        ids = torch.stack([self._prompt_cache[t][0] for t in index]).to(device)
        mask = torch.stack([self._prompt_cache[t][1] for t in index]).to(device)
        rows = torch.tensor(inverse, dtype=torch.long, device=device)
        return ids[rows], mask[rows]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the chunk-distribution parameters into ``tensordict``."""
        k = self._tensor_keys
        state = self.read_state(tensordict)
        batch_shape = state.shape[:-1]
        n = batch_shape.numel()
        ids, mask = self.prompt(tensordict, batch_shape)
        seq = self.backbone.get_input_embeddings()(ids)
        if self.use_token:
            token = self._observation_entry(
                tensordict, k.exploration_token, "the exploration token",
                "Wrap the env in an exploration-token transform, or build the policy with "
                "use_token=False for the baseline.")
            token = index_entry(token, k.exploration_token, self.num_tokens,
                                "The exploration token", batch_shape)
            seq, mask = append_exploration_embedding(self.backbone, seq, token.reshape(n),
                                                     self.token_ids, mask)
        queries = self.action_queries.expand(n, -1, -1)
        if self.advantage_input:
            queries = queries + self._advantage(tensordict, batch_shape, n)[:, None]
        state_emb = self.state_proj(state.reshape(n, self.state_dim).float())
        seq = torch.cat([seq, state_emb[:, None].to(seq.dtype), queries.to(seq.dtype)], 1)
        mask = torch.cat([mask, mask.new_ones(n, 1 + self.chunk_size)], 1)
        positions = (mask.cumsum(-1) - 1).clamp(min=0)
        hidden = self.backbone.base_model(inputs_embeds=seq, attention_mask=mask,
                                          position_ids=positions).last_hidden_state
        return self.write_head_outputs(tensordict, hidden[:, -self.chunk_size:].float(),
                                       batch_shape)
