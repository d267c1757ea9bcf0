"""A ``transformers`` causal LM as the token-conditioned chunk policy: :class:`HFActor`.

:class:`HFActor` is :class:`~torchrl_extoken.modules.ExTokenActor` over an
:class:`~torchrl_extoken.modules.HFPolicyNet`: the same ``ProbabilisticActor``, the same
chunk distributions and settings (``set_distribution``, ``with_advantage_input``,
``with_mean_offset``, ``with_learned_noise``), the same
:class:`~torchrl_extoken.validation.TokenPolicy` attributes. So ``warmup``,
``train_grpo``, ``train_recap``, ``evaluate`` and the checkpoints take it as they take
the default actor.
"""

from __future__ import annotations

import os

from tensordict.utils import NestedKey

from .hf_policy_net import HFPolicyNet
from .policy import ACTOR_ARGUMENTS, ExTokenActor

__all__ = ["HFActor"]

#: the keyword arguments that go to the actor (the rest go to :class:`HFPolicyNet`)
ACTOR_KEYWORDS = (*ACTOR_ARGUMENTS, "action_key", "default_interaction_type")


def _split(kwargs: dict) -> tuple[dict, dict]:
    actor = {k: kwargs.pop(k) for k in list(kwargs) if k in ACTOR_KEYWORDS}
    return actor, kwargs


class HFActor(ExTokenActor):
    """The token-conditioned chunk policy over a ``transformers`` causal LM.

    The instruction is the prompt, the exploration token sits in the prompt, the state
    enters as an embedding and the project's action head reads the backbone's last
    hidden state at ``H`` action queries (see :class:`HFPolicyNet`). Everything else is
    :class:`~torchrl_extoken.modules.ExTokenActor`'s: the action chunk
    ``[*batch, H, action_dim]`` with one log-prob per decision (or per element), the
    sampling settings and :meth:`set_distribution`, and ``RANDOM`` as the default
    interaction type.

    Args:
        net (HFPolicyNet, optional): the network; built from ``net_kwargs`` if omitted
            (then ``backbone`` and ``tokenizer`` are required).

    Keyword Args:
        action_key, temperature, log_prob_level, decoding, sampling, noise_std,
            noise_correlation, default_interaction_type, return_dist_params: as
            :class:`~torchrl_extoken.modules.ExTokenActor`.
        **net_kwargs: forwarded to :class:`HFPolicyNet` when ``net`` is omitted.

    Examples:
        >>> from torchrl_extoken.validation import policy_interface
        >>> texts = ["pick up the red cube", "open the drawer"]
        >>> tok = word_tokenizer(texts)  # doctest: +SKIP
        >>> actor = HFActor.from_config(transformers.LlamaConfig(  # doctest: +SKIP
        ...     vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
        ...     num_attention_heads=2, num_key_value_heads=2), tok, num_tokens=3,
        ...     instructions=texts, chunk_size=4, seed=0)
        >>> iface = policy_interface(actor)  # doctest: +SKIP
        >>> iface.chunk_size, iface.num_tokens, iface.task_table_size  # doctest: +SKIP
        (4, 3, 2)
    """

    def __init__(self, net: HFPolicyNet | None = None, **kwargs) -> None:
        actor_kwargs, net_kwargs = _split(dict(kwargs))
        if net is None:
            net = HFPolicyNet(**net_kwargs)
        elif net_kwargs:
            raise TypeError(f"Pass either a net or network keyword arguments, not both (got "
                            f"{sorted(net_kwargs)}).")
        if not isinstance(net, HFPolicyNet):
            raise TypeError(f"net must be an HFPolicyNet, got {type(net).__name__}.")
        super().__init__(net, **actor_kwargs)

    @classmethod
    def from_config(cls, config, tokenizer, **kwargs) -> HFActor:
        """An actor over a randomly initialised causal LM built from ``config``.

        Args:
            config: a ``transformers`` causal-LM config (see :meth:`HFPolicyNet.from_config`).
            tokenizer: the tokenizer.

        Keyword Args:
            **kwargs: actor settings (``temperature``, ``decoding``, ...) and
                :class:`HFPolicyNet` arguments, told apart by name.

        Example:
            >>> actor = HFActor.from_config(config, tok, instructions=texts)  # doctest: +SKIP
        """
        actor_kwargs, net_kwargs = _split(dict(kwargs))
        return cls(HFPolicyNet.from_config(config, tokenizer, **net_kwargs), **actor_kwargs)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, tokenizer=None, **kwargs) -> HFActor:
        """An actor over the causal LM saved in the local directory ``path`` (no download).

        Args:
            path (path): a ``save_pretrained`` directory.
            tokenizer (optional): default: the one saved in ``path``.

        Keyword Args:
            **kwargs: as :meth:`from_config`.

        Example:
            >>> actor = HFActor.from_pretrained("models/tiny", instructions=texts)  # doctest: +SKIP
        """
        actor_kwargs, net_kwargs = _split(dict(kwargs))
        return cls(HFPolicyNet.from_pretrained(path, tokenizer, **net_kwargs), **actor_kwargs)

    @property
    def instruction_key(self) -> NestedKey | None:
        """Where the policy reads the instruction string, or ``None`` (it reads the task id)."""
        return self.net.tensor_keys.instruction if self.net.instruction == "text" else None
