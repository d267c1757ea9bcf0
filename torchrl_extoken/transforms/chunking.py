"""One policy decision executes an H-step action chunk in the env.

This is TorchRL's :class:`~torchrl.envs.transforms.MultiAction` with the chunk length
fixed: the action spec becomes ``[*batch, H, action_dim]`` instead of a dynamic
``[*batch, -1, action_dim]``, so that ``env.rand_action()`` draws a whole chunk (a random
policy then executes as many env steps per decision as the real one), and a policy whose
chunk has another length fails loudly at the first step.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase, MultiAction, TransformedEnv

__all__ = ["ChunkedAction", "make_chunked_env"]


class ChunkedAction(MultiAction):
    """:class:`~torchrl.envs.transforms.MultiAction` for chunks of exactly ``chunk_size`` actions.

    The env receives the chunk at ``chunk_key`` ``[*batch, H, action_dim]`` and steps the
    parent env ``H`` times with ``action_key``. An episode that ends inside a chunk skips
    the rest of that chunk (MultiAction's ``"_step"`` mask: a natively batched env must
    honour it in its ``_step``).

    Args:
        chunk_size (int): ``H``.

    Keyword Args:
        action_key (NestedKey): the one-step action key of the parent env. Defaults to
            ``"action"``.
        chunk_key (NestedKey, optional): the key the policy writes the chunk to. Defaults
            to ``action_key``.
        reward_reduction (str): how the ``H`` rewards of a chunk become the decision's
            reward: ``"sum"`` (default, MultiAction's ``reward_aggregation="sum"``;
            ``[*batch, 1]``: a sparse success reward earned inside the chunk is kept, and
            an episode's return equals its per-step one), ``"last"`` (MultiAction's
            ``stack_rewards=False``: the chunk's final step's reward only, which is 0 for
            an episode that ended earlier in the chunk, so a success earned mid-chunk is
            dropped) or ``"stack"`` (``[*batch, H, 1]``;
            ragged when an episode ends mid-chunk).
        stack_observations (bool): see ``MultiAction``. Defaults to ``False``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = TransformedEnv(ToyVLAEnv(batch_size=[2]), ChunkedAction(3))
        >>> env.rand_action()["action"].shape
        torch.Size([2, 3, 4])
    """

    def __init__(
        self,
        chunk_size: int,
        *,
        action_key: NestedKey = "action",
        chunk_key: NestedKey | None = None,
        reward_reduction: str = "sum",
        stack_observations: bool = False,
    ) -> None:
        if int(chunk_size) < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
        if reward_reduction not in ("sum", "last", "stack"):
            raise ValueError(
                f"reward_reduction must be 'sum', 'last' or 'stack', got {reward_reduction!r}."
            )
        self.reward_reduction = reward_reduction
        super().__init__(
            dim=1,
            # "last" stays MultiAction's plain stack_rewards=False, as documented above;
            # its reward_aggregation="last" would keep the last *executed* step instead
            stack_rewards=reward_reduction == "stack",
            reward_aggregation="sum" if reward_reduction == "sum" else None,
            stack_observations=stack_observations,
            action_key=action_key,
            chunk_key=action_key if chunk_key is None else chunk_key,
        )
        self.chunk_size = int(chunk_size)

    def transform_input_spec(self, input_spec: TensorSpec) -> TensorSpec:
        # MultiAction makes the chunk dim dynamic (-1); fix it to H instead
        action_spec = input_spec["full_action_spec"]
        ndim = input_spec.ndim
        for action_key, chunk_key in zip(self.in_keys_inv, self.out_keys_inv):
            leaf = action_spec[action_key].unsqueeze(ndim)
            shape = list(leaf.shape)
            shape[ndim] = self.chunk_size
            if chunk_key != action_key:
                del action_spec[action_key]
            action_spec[chunk_key] = leaf.expand(shape)
        input_spec["full_action_spec"] = action_spec
        return input_spec

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.out_keys_inv:
            chunk = tensordict.get(key, None)
            if chunk is not None:
                n = chunk.shape[tensordict.ndim] if chunk.ndim > tensordict.ndim else None
                if n != self.chunk_size:
                    raise ValueError(
                        f"The env executes chunks of {self.chunk_size} actions, but the entry "
                        f"at {key!r} has shape {list(chunk.shape)} for a batch of "
                        f"{list(tensordict.batch_size)}: expected "
                        f"{list(tensordict.batch_size) + [self.chunk_size]} + action shape."
                    )
        return super()._inv_call(tensordict)


def make_chunked_env(
    env: EnvBase,
    chunk_size: int,
    *,
    action_key: NestedKey = "action",
    chunk_key: NestedKey | None = None,
    reward_reduction: str = "sum",
) -> TransformedEnv:
    """Wraps ``env`` so that one step executes an ``H``-step action chunk.

    Transforms already on ``env`` stay before the chunking, so they run once per env step;
    transforms appended to the result run once per decision (e.g. a ``StepCounter``
    counting decisions). An exploration-token transform works in either place, since it
    writes the token at reset and copies it forward.

    Args:
        env (EnvBase): the env (its action ``[*batch, action_dim]``).
        chunk_size (int): ``H``, the chunk length of the policy.

    Keyword Args:
        action_key (NestedKey): the env's one-step action key. Defaults to ``"action"``.
        chunk_key (NestedKey, optional): where the policy writes the chunk. Defaults to
            ``action_key``.
        reward_reduction (str): ``"sum"``, ``"last"`` or ``"stack"``, see
            :class:`ChunkedAction`. Defaults to ``"sum"``.

    Returns:
        a :class:`~torchrl.envs.TransformedEnv` whose action spec is
        ``[*batch, H, action_dim]``.

    Examples:
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = make_chunked_env(ToyVLAEnv(batch_size=[2]), 3)
        >>> env.rollout(2)["action"].shape
        torch.Size([2, 2, 3, 4])
    """
    transform = ChunkedAction(
        chunk_size, action_key=action_key, chunk_key=chunk_key,
        reward_reduction=reward_reduction,
    )
    if isinstance(env, TransformedEnv):
        env.append_transform(transform)
        return env
    return TransformedEnv(env, transform)
