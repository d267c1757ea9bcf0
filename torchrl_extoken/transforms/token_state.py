"""TokenInState: the exploration token, one-hot, appended to a state vector.

The least intrusive way to condition a policy that has no token input: most VLA
policies read a proprioceptive state through an MLP, and a one-hot token appended to
that state is, after the MLP's first linear layer, exactly a learned token embedding
added to the state features. The policy's code does not change; it reads the new entry
instead of the state (e.g. ``TinyVLA(...).set_keys(state=("observation",
"state_and_token"))``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from ..validation import MissingKeyError, check_index, check_int, num_tokens_of

__all__ = ["TokenInState"]


class TokenInState(Transform):
    """Writes ``cat(state, one_hot(token, K))`` under ``out_key``, at reset and every step.

    Put it after an :class:`~torchrl_extoken.transforms.ExplorationTokenTransform` (it
    reads the token that transform writes). The original state is kept.

    Args:
        num_tokens (int or TokenBook): ``K``.

    Keyword Args:
        state_key (NestedKey): the state ``[..., S]``. Defaults to ``("observation",
            "state")``.
        token_key (NestedKey): the token ``int64 [..., 1]``. Defaults to
            ``"exploration_token"``.
        out_key (NestedKey): where ``[..., S + K]`` goes. Defaults to
            ``("observation", "state_and_token")``.

    Examples:
        >>> from tensordict import TensorDict
        >>> t = TokenInState(3)
        >>> td = TensorDict({("observation", "state"): torch.zeros(2, 2),
        ...                  "exploration_token": torch.tensor([[0], [2]])}, [2])
        >>> t(td)["observation", "state_and_token"]
        tensor([[0., 0., 1., 0., 0.],
                [0., 0., 0., 0., 1.]])
    """

    def __init__(
        self,
        num_tokens,
        *,
        state_key: NestedKey = ("observation", "state"),
        token_key: NestedKey = "exploration_token",
        out_key: NestedKey = ("observation", "state_and_token"),
    ) -> None:
        super().__init__(in_keys=[state_key, token_key], out_keys=[out_key])
        self.num_tokens = check_int("num_tokens", num_tokens_of(num_tokens))
        self.state_key, self.token_key, self.out_key = state_key, token_key, out_key

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.state_key, None)
        token = tensordict.get(self.token_key, None)
        if state is None or token is None:
            missing = self.state_key if state is None else self.token_key
            raise MissingKeyError(
                f"TokenInState expected {missing!r}; present keys: "
                f"{sorted(str(k) for k in tensordict.keys(True, True))}. Put it after the "
                "ExplorationTokenTransform."
            )
        token = check_index(token, self.num_tokens, what=f"The token at {self.token_key!r}")
        one_hot = F.one_hot(token.reshape(state.shape[:-1]), self.num_tokens).to(state.dtype)
        tensordict.set(self.out_key, torch.cat([state, one_hot], -1))
        return tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        state = observation_spec[self.state_key]
        shape = (*state.shape[:-1], state.shape[-1] + self.num_tokens)
        observation_spec[self.out_key] = Unbounded(shape=shape, dtype=state.dtype,
                                                   device=state.device)
        return observation_spec
