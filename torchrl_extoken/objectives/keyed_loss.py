"""The in-keys bookkeeping shared by the project's losses."""

from __future__ import annotations

from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

__all__ = ["KeyedLoss"]


class KeyedLoss(LossModule):
    """A :class:`~torchrl.objectives.LossModule` whose ``in_keys`` follow its tensor keys.

    A subclass lists the entries it reads in :meth:`_in_key_list` (from ``tensor_keys``
    and its actor); ``in_keys`` is that list without repeats, computed once and again
    after every :meth:`set_keys`. Losses without a value estimator need nothing else.

    Example:
        >>> from torchrl_extoken.objectives import TokenBCLoss
        >>> issubclass(TokenBCLoss, KeyedLoss)
        True
    """

    _in_keys: list[NestedKey] | None = None

    def _in_key_list(self) -> list[NestedKey]:
        raise NotImplementedError

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._in_keys = list(dict.fromkeys(self._in_key_list()))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values
