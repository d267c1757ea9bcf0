"""Trajectory encoders: demo trajectories (TensorDicts) to embeddings ``[N, D]``.

An encoder is *fitted* on a demo set before it embeds: its per-task normalisation (and
optional PCA) are statistics of the demos. The fitted state travels inside the
:class:`~torchrl_extoken.tokens.book.TokenBook`, so new trajectories (e.g. RL rollouts)
can be embedded in the very space the tokens were fitted in.

This module holds what every encoder is (:class:`TrajectoryEncoder`, its check, the
fitted-normaliser base) and :class:`PrecomputedEncoder`; the default encoder is
:class:`~torchrl_extoken.tokens.state_path.StatePathEncoder`, the video one
:class:`~torchrl_extoken.tokens.video.VideoEncoder`.
"""

from __future__ import annotations

from typing import Protocol

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ..validation import require_entry
from .normalize import TaskNormalizer

__all__ = [
    "TrajectoryEncoder",
    "PrecomputedEncoder",
    "NotFittedError",
    "check_encoder_type",
    "trajectory_entry",
    "NormalizedEncoder",
]

class NotFittedError(RuntimeError, AttributeError):
    """An encoder was used before :meth:`fit` (or ``load_fit_state``).

    It is also an ``AttributeError``, as sklearn's is, so ``hasattr`` and ``getattr``
    with a default treat a not-yet-known attribute as absent.
    """


#: methods and properties every encoder has (checked on the class by fit_tokens)
ENCODER_MEMBERS = ("config", "embedding_dim", "fit", "__call__", "fit_state", "load_fit_state")


def check_encoder_type(encoder) -> None:
    """Raises ``TypeError`` unless ``encoder``'s class has every :class:`TrajectoryEncoder` member.

    The check is on the class, so properties that need a fitted encoder are not run.

    Example:
        >>> check_encoder_type(PrecomputedEncoder())
    """
    missing = [m for m in ENCODER_MEMBERS if not hasattr(type(encoder), m)]
    if missing:
        raise TypeError(
            f"{type(encoder).__name__} does not implement the TrajectoryEncoder protocol: "
            f"missing {missing} (expected {list(ENCODER_MEMBERS)})."
        )


class TrajectoryEncoder(Protocol):
    """What :func:`~torchrl_extoken.tokens.fit_tokens` needs from an encoder.

    An encoder maps a batch of trajectories, a TensorDict with batch ``[N]`` (nested
    per-step data under ``"steps"``, batch ``[N, T]``, as in docs/CONTRACTS.md), to
    float32 embeddings ``[N, D]``.

    * ``config`` is a JSON-serialisable dict that identifies the embedding space (the
      encoder's class and every setting that changes embeddings, not its key names).
      A saved TokenBook refuses to load for an encoder whose config differs.
    * ``embedding_dim`` is ``D``.
    * ``fit(td)`` learns data-dependent statistics (normalisation, PCA) and returns
      the encoder; ``encoder(td)`` embeds; ``fit_state()`` / ``load_fit_state(state)``
      export and restore the fitted statistics as plain tensors.

    An encoder may also offer ``fit_transform(td)`` (fit, then embed the same
    trajectories in one pass), which :func:`~torchrl_extoken.tokens.fit_tokens` uses.

    Example:
        >>> check_encoder_type(PrecomputedEncoder())  # structural check, no error
    """

    @property
    def config(self) -> dict: ...

    @property
    def embedding_dim(self) -> int: ...

    def fit(self, td: TensorDictBase) -> TrajectoryEncoder: ...

    def __call__(self, td: TensorDictBase) -> torch.Tensor: ...

    def fit_state(self) -> dict: ...

    def load_fit_state(self, state: dict) -> TrajectoryEncoder: ...


def trajectory_entry(td: TensorDictBase, key: NestedKey, what: str, *,
                     owner: str = "The trajectory encoder") -> torch.Tensor:
    """``td[key]`` of a batch of trajectories, or a :class:`MissingKeyError` naming it.

    Args:
        td (TensorDictBase): the trajectories.
        key (NestedKey): the entry.
        what (str): what the entry holds, for the message ("end-effector").

    Keyword Args:
        owner (str): who reads it, for the message.

    Example:
        >>> from tensordict import TensorDict
        >>> trajectory_entry(TensorDict({"task_id": torch.zeros(2)}, [2]), "task_id", "task id")
        tensor([0., 0.])
    """
    return require_entry(td, key, f"the {what} entry", owner=owner, source="the trajectory batch",
                         hint="Pass the right key.")


class NormalizedEncoder:
    """Base of the encoders whose output goes through a fitted :class:`TaskNormalizer`.

    A subclass sets ``self._normalizer`` when it is fitted; until then
    :attr:`embedding_dim` raises :class:`NotFittedError`.

    Example:
        >>> from torchrl_extoken.tokens import StatePathEncoder
        >>> NormalizedEncoder in StatePathEncoder.__mro__
        True
    """

    _normalizer: TaskNormalizer | None = None

    @property
    def embedding_dim(self) -> int:
        """``D``; known once the encoder is fitted (it depends on the data's features)."""
        if self._normalizer is None:
            raise NotFittedError(
                "embedding_dim is known once the encoder is fitted: call fit() first."
            )
        return self._normalizer.out_dim


class PrecomputedEncoder:
    """Reads embeddings computed elsewhere from an entry of the trajectories.

    Use it to cluster embeddings from an external model run offline, or to plug any
    ``[N, D]`` features into :func:`~torchrl_extoken.tokens.fit_tokens`. It has nothing
    to fit beyond remembering ``D``.

    Args:
        key: the ``[N, D]`` entry holding the embeddings.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"embedding": torch.randn(4, 3)}, batch_size=[4])
        >>> PrecomputedEncoder().fit(td)(td).shape
        torch.Size([4, 3])
    """

    def __init__(self, key: NestedKey = "embedding"):
        self.key = key
        self._dim: int | None = None

    @property
    def config(self) -> dict:
        """The encoder name and its source entry."""
        key = list(self.key) if isinstance(self.key, tuple) else self.key
        return {"name": type(self).__name__, "key": key}

    @property
    def embedding_dim(self) -> int:
        """``D``, known once fitted."""
        if self._dim is None:
            raise NotFittedError("embedding_dim is known once the encoder is fitted: call fit() first.")
        return self._dim

    def _read(self, td: TensorDictBase) -> torch.Tensor:
        x = trajectory_entry(td, self.key, "embedding")
        if x.ndim != 2:
            raise ValueError(f"Expected embeddings of shape [N, D] at {self.key!r}, got {tuple(x.shape)}.")
        return x.float()

    def fit(self, td: TensorDictBase) -> PrecomputedEncoder:
        """Remembers the embedding size. Returns ``self``."""
        self._dim = int(self._read(td).shape[1])
        return self

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        """The stored embeddings, float32 ``[N, D]``."""
        x = self._read(td)
        if self._dim is not None and x.shape[1] != self._dim:
            raise ValueError(f"Embeddings have dimension {x.shape[1]}; fitted with {self._dim}.")
        return x

    def fit_state(self) -> dict:
        """``{"dim": D}``."""
        return {"dim": self.embedding_dim}

    def load_fit_state(self, state: dict) -> PrecomputedEncoder:
        """Restores ``D``. Returns ``self``."""
        self._dim = int(state["dim"])
        return self
