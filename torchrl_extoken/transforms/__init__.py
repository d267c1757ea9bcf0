"""TorchRL transforms: exploration tokens per episode, and action chunks per decision.

Both work on any TorchRL env (the embedded suite, ``LiberoEnv``, ...):

* :class:`ExplorationTokenTransform` draws a token at reset and holds it for the episode;
* :class:`ChunkedAction` / :func:`make_chunked_env` make one policy decision execute an
  ``H``-step action chunk;
* :class:`ResetPlan` / :class:`PlannedResets` start sub-envs (in worker processes too)
  from (task, init state, token) targets decided in the main process;
* :class:`TokenInState` appends the token, one-hot, to a state vector: the token input of
  a policy that has none (e.g. TorchRL's ``TinyVLA``).
"""

from .chunking import ChunkedAction, make_chunked_env
from .exploration_token import TOKEN_ASSIGNMENTS, TOKEN_SOURCES, ExplorationTokenTransform
from .reset_plan import PlannedResets, ResetPlan
from .token_state import TokenInState

__all__ = [
    "ExplorationTokenTransform",
    "TOKEN_SOURCES",
    "TOKEN_ASSIGNMENTS",
    "ChunkedAction",
    "make_chunked_env",
    "TokenInState",
    "ResetPlan",
    "PlannedResets",
]
