"""Read-only actor attributes that read through to the wrapped network."""

from __future__ import annotations

__all__ = ["NetAttribute"]


class NetAttribute:
    """A read-only attribute of an actor: an attribute of its network, ``actor.net``.

    Args:
        path (str): the attribute of the network, dotted for a nested one
            (``"tensor_keys.logits"``).
        doc (str): the attribute's docstring.

    Example:
        >>> class Net:
        ...     num_tokens = 4
        >>> class Actor:
        ...     net = Net()
        ...     num_tokens = NetAttribute("num_tokens", "``K``.")
        >>> Actor().num_tokens
        4
    """

    def __init__(self, path: str, doc: str) -> None:
        self.path = tuple(path.split("."))
        self.__doc__ = doc

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        value = obj.net
        for name in self.path:
            value = getattr(value, name)
        return value
