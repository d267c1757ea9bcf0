"""The token-conditioned VLA-like policy, its input encoders, chunk distributions, the
token selector, HF hooks and the ``transformers`` policy.

``hf`` (the ``transformers`` hook) and ``hf_vision`` (a vision tower for the selector) are
not imported here: import ``torchrl_extoken.modules.hf`` / ``.hf_vision`` explicitly;
they need ``transformers`` only for the objects passed to them (or, for
``HFVisionEncoder.from_pretrained``, when called). :class:`HFActor` and
:class:`HFPolicyNet` are imported here: like the hooks they import ``transformers`` only
in ``from_config`` / ``from_pretrained`` and :func:`word_tokenizer`. The chunking transform lives in
:mod:`torchrl_extoken.transforms` with the other TorchRL transforms.
"""

from .chunk_head import ChunkHead, ChunkNetKeys
from .distributions import BinnedChunkDistribution, ChunkTanhNormal, TemperedCategorical
from .hf_actor import HFActor
from .hf_policy_net import HFPolicyNet, word_tokenizer
from .observation import ObservationEncoder
from .policy import ExTokenActor
from .policy_inputs import HashedInstructionEmbedding, ImageEncoder, instruction_strings
from .policy_net import ExTokenPolicyNet
from .selector import DEFAULT_SELECTOR_TEMPERATURE, TokenSelector, TokenSelectorNet

__all__ = [
    "BinnedChunkDistribution",
    "ChunkHead",
    "ChunkNetKeys",
    "ChunkTanhNormal",
    "ExTokenActor",
    "ExTokenPolicyNet",
    "HashedInstructionEmbedding",
    "HFActor",
    "HFPolicyNet",
    "ImageEncoder",
    "instruction_strings",
    "ObservationEncoder",
    "TemperedCategorical",
    "TokenSelector",
    "TokenSelectorNet",
    "word_tokenizer",
    "DEFAULT_SELECTOR_TEMPERATURE",
]
