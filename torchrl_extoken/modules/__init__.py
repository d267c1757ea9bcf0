"""The token-conditioned VLA-like policy, its chunk distributions, and the HF hook.

``hf`` (the ``transformers`` hook) is not imported here: import
``torchrl_extoken.modules.hf`` explicitly; it needs ``transformers`` only for the objects
passed to it.
"""

from .chunking import ChunkedAction, make_chunked_env
from .distributions import BinnedChunkDistribution, ChunkTanhNormal
from .encoders import HashedInstructionEmbedding, ImageEncoder, instruction_strings
from .policy import ExTokenActor, ExTokenPolicyNet, MissingKeyError, num_tokens_of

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
