"""The token-conditioned VLA-like policy, its input encoders, chunk distributions, the
token selector, HF hooks.

``hf`` (the ``transformers`` hook) and ``hf_vision`` (a vision tower for the selector) are
not imported here: import ``torchrl_extoken.modules.hf`` / ``.hf_vision`` explicitly;
they need ``transformers`` only for the objects passed to them (or, for
``HFVisionEncoder.from_pretrained``, when called). The chunking transform lives in
:mod:`torchrl_extoken.transforms` with the other TorchRL transforms.
"""

from .distributions import BinnedChunkDistribution, ChunkTanhNormal, TemperedCategorical
from .observation import ObservationEncoder
from .policy import ExTokenActor
from .policy_inputs import HashedInstructionEmbedding, ImageEncoder, instruction_strings
from .policy_net import ExTokenPolicyNet
from .selector import DEFAULT_SELECTOR_TEMPERATURE, TokenSelector, TokenSelectorNet

__all__ = [
    "BinnedChunkDistribution",
    "ChunkTanhNormal",
    "ExTokenActor",
    "ExTokenPolicyNet",
    "HashedInstructionEmbedding",
    "ImageEncoder",
    "instruction_strings",
    "ObservationEncoder",
    "TemperedCategorical",
    "TokenSelector",
    "TokenSelectorNet",
    "DEFAULT_SELECTOR_TEMPERATURE",
]
