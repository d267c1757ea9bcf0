"""The observation encoder shared by the policy and the token selector.

:class:`ObservationEncoder` reads a tensordict's state, camera image and instruction
(hashed text or task id), checks them, and embeds each into one feature row per batch
element. :class:`~torchrl_extoken.modules.ExTokenPolicyNet` and
:class:`~torchrl_extoken.modules.TokenSelectorNet` both inherit it; each owns the
submodules it reads through (``state_encoder``, ``image_encoder``, ``text_embedding``,
``task_embedding``), so their parameter names, and saved state dicts, are their own.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ..validation import check_finite, check_index, require_entry
from .policy_inputs import instruction_strings

__all__ = ["ObservationEncoder", "INSTRUCTION_MODES", "check_instruction_mode", "index_entry"]

#: how a network reads the instruction: hashed text, a task-id table, or not at all
InstructionMode = Literal["hash", "task_id", "none"]
INSTRUCTION_MODES = ("hash", "task_id", "none")


def check_instruction_mode(instruction: str, num_tasks: int | None) -> None:
    """Raises ``ValueError`` for an unknown instruction mode, or ``"task_id"`` without tasks.

    Args:
        instruction (str): one of :data:`INSTRUCTION_MODES`.
        num_tasks (int, optional): the size of the task table (``"task_id"`` needs it).

    Example:
        >>> check_instruction_mode("task_id", num_tasks=None)
        Traceback (most recent call last):
        ...
        ValueError: instruction='task_id' needs num_tasks >= 1 (the size of the task table), got num_tasks=None.
    """
    if instruction not in INSTRUCTION_MODES:
        raise ValueError(
            f"instruction must be 'hash', 'task_id' or 'none', got {instruction!r}."
        )
    if instruction == "task_id" and (num_tasks is None or num_tasks < 1):
        raise ValueError(
            f"instruction='task_id' needs num_tasks >= 1 (the size of the task table), got "
            f"num_tasks={num_tasks!r}."
        )


def index_entry(value: torch.Tensor, key: NestedKey, n: int, what: str, batch_shape) -> torch.Tensor:
    """An id entry ``[*batch, 1]`` (or ``[*batch]``) checked to lie in ``[0, n)``, as ``[*batch]``.

    Args:
        value (torch.Tensor): the entry read at ``key``.
        key (NestedKey): where it was read, for the message.
        n (int): the number of ids.
        what (str): what the entry holds ("The task id").
        batch_shape (torch.Size): the batch shape of the tensordict it came from.

    Example:
        >>> index_entry(torch.tensor([[0], [2]]), "task_id", 3, "The task id", torch.Size([2]))
        tensor([0, 2])
    """
    if value.shape == batch_shape + (1,):
        value = value.squeeze(-1)
    elif value.shape != batch_shape:
        raise ValueError(
            f"{what} at key {key!r} must have shape [*batch, 1] = {list(batch_shape) + [1]}, "
            f"got {list(value.shape)}."
        )
    return check_index(value, n, what=f"{what} at key {key!r}")


class ObservationEncoder:
    """Embeds the observation inputs of a network: the state, a camera image, the instruction.

    A mixin of :class:`~tensordict.nn.TensorDictModuleBase` subclasses. The host sets
    ``state_dim``, ``instruction`` (one of :data:`INSTRUCTION_MODES`), ``num_tasks``, a
    ``tensor_keys`` with ``state``, ``image``, ``instruction`` and ``task_id``, and the
    submodules ``state_encoder``, ``image_encoder`` (or ``None``), ``text_embedding``
    (``instruction="hash"``) and ``task_embedding`` (``instruction="task_id"``), built as
    it likes; :meth:`observation_features` reads and embeds, in that order.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_extoken.modules import TokenSelectorNet
        >>> net = TokenSelectorNet(3, instruction="task_id", num_tasks=2, seed=0)
        >>> td = TensorDict({("observation", "state"): torch.zeros(2, 31),
        ...                  "task_id": torch.tensor([[0], [1]])}, [2])
        >>> state = net.read_state(td, torch.Size([2]))
        >>> [f.shape for f in net.observation_features(td, torch.Size([2]), state)]
        [torch.Size([2, 64]), torch.Size([2, 64])]
    """

    #: who reads the inputs, for error messages ("policy", "selector")
    observation_role: str = "network"

    def _observation_entry(self, td: TensorDictBase, key: NestedKey, what: str,
                           hint: str = "") -> torch.Tensor:
        return require_entry(td, key, what, owner=type(self).__name__, hint=hint)

    def observation_in_keys(self, state: bool = True) -> list[NestedKey]:
        """The keys :meth:`observation_features` reads, in its order.

        Args:
            state (bool): whether the network reads the state.
        """
        k = self.tensor_keys
        keys = [k.state] if state else []
        if self.image_encoder is not None:
            keys.append(k.image)
        if self.instruction == "hash":
            keys.append(k.instruction)
        elif self.instruction == "task_id":
            keys.append(k.task_id)
        return keys

    def read_state(self, td: TensorDictBase, batch_shape: torch.Size | None = None) -> torch.Tensor:
        """The state ``[*batch, state_dim]``, checked to be finite.

        Args:
            td (TensorDictBase): the input.
            batch_shape (torch.Size, optional): the batch the state must have; ``None``
                takes it from the state itself (any leading shape).
        """
        k = self.tensor_keys
        state = self._observation_entry(td, k.state, "the state")
        if batch_shape is None:
            if state.shape[-1:] != (self.state_dim,):
                raise ValueError(
                    f"The state at key {k.state!r} must have shape [*batch, {self.state_dim}], "
                    f"got {list(state.shape)}."
                )
        elif tuple(state.shape) != (*batch_shape, self.state_dim):
            raise ValueError(
                f"The state at key {k.state!r} must have shape [*batch, {self.state_dim}] "
                f"= {[*batch_shape, self.state_dim]}, got {list(state.shape)}."
            )
        # a NaN would otherwise surface only in torch.multinomial, with no key to go by
        check_finite(state, f"The state at key {k.state!r}")
        return state

    def observation_features(self, td: TensorDictBase, batch_shape: torch.Size,
                             state: torch.Tensor | None, *, image_hint: str = ""
                             ) -> list[torch.Tensor]:
        """The input embeddings ``[B, F]`` each: state, image, instruction (those read).

        Args:
            td (TensorDictBase): the input.
            batch_shape (torch.Size): its batch shape (``B`` is its number of elements).
            state (torch.Tensor, optional): :meth:`read_state`'s state, or ``None`` for a
                network that does not read it.

        Keyword Args:
            image_hint (str): appended to the message of a missing image.
        """
        k = self.tensor_keys
        n = batch_shape.numel()
        feats = []
        if state is not None:
            feats.append(self.state_encoder(state.reshape(n, self.state_dim).float()))
        if self.image_encoder is not None:
            image = self._observation_entry(td, k.image, "the camera image", image_hint)
            check_finite(image, f"The camera image at key {k.image!r}", event_dims=3)
            feats.append(self.image_encoder(image.reshape(n, *image.shape[len(batch_shape):])))
        if self.instruction == "hash":
            value = self._observation_entry(
                td, k.instruction, "the language instruction",
                f"Or build the {self.observation_role} with instruction='task_id' or 'none'.")
            feats.append(self.text_embedding(instruction_strings(value, n)))
        elif self.instruction == "task_id":
            feats.append(self.task_embedding(self.read_task(td, batch_shape).reshape(n)))
        return feats

    def read_task(self, td: TensorDictBase, batch_shape: torch.Size, num_tasks: int | None = None,
                  what: str = "the task id") -> torch.Tensor:
        """The task id ``[*batch]``, checked to lie in ``[0, num_tasks)``.

        Args:
            td (TensorDictBase): the input.
            batch_shape (torch.Size): its batch shape.
            num_tasks (int, optional): the number of task ids (default: ``self.num_tasks``).
            what (str): what the entry is read for, for the message.
        """
        key = self.tensor_keys.task_id
        n = self.num_tasks if num_tasks is None else num_tasks
        return index_entry(self._observation_entry(td, key, what), key, n, "The task id",
                           batch_shape)
