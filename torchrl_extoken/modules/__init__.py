"""The token-conditioned VLA-like policy, its input encoders, chunk distributions, HF hook.

``hf`` (the ``transformers`` hook) is not imported here: import
``torchrl_extoken.modules.hf`` explicitly; it needs ``transformers`` only for the objects
passed to it. The chunking transform lives in :mod:`torchrl_extoken.transforms` with the
other TorchRL transforms; ``ChunkedAction`` and ``make_chunked_env`` stay importable from
here for existing code.
"""

from ..transforms.chunking import ChunkedAction, make_chunked_env
from ..validation import MissingKeyError, num_tokens_of
from .distributions import BinnedChunkDistribution, ChunkTanhNormal
from .policy import ExTokenActor, ExTokenPolicyNet
from .policy_inputs import HashedInstructionEmbedding, ImageEncoder, instruction_strings

__all__ = [
    "BinnedChunkDistribution",
    "ChunkTanhNormal",
    "ChunkedAction",
    "ExTokenActor",
    "ExTokenPolicyNet",
    "HashedInstructionEmbedding",
    "ImageEncoder",
    "instruction_strings",
    "make_chunked_env",
    "MissingKeyError",
    "num_tokens_of",
]
