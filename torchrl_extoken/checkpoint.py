"""Checkpoints: atomic, versioned save and load of a training run's state.

One file holds what a run needs to continue where it stopped: the state dicts of named
modules (the policy, a token selector, ...), of named optimisers, the RNG states
(torch, numpy, Python's ``random``), optionally the :class:`~torchrl_extoken.tokens.TokenBook`,
and a dict of extra metadata (the step's history, the run's arguments). The warm-up SFT
writes it; GRPO and the selector's training use the same format.

Files are written with :func:`~torchrl_extoken.utils.atomic_write` (temporary file, fsync,
rename): a crash mid-write leaves the previous checkpoint intact. They are read with
``torch.load(weights_only=True)``, so loading a file runs no pickled code.

Example:
    >>> import tempfile
    >>> from torch import nn
    >>> net = nn.Linear(2, 2)
    >>> opt = torch.optim.Adam(net.parameters())
    >>> path = save_checkpoint(tempfile.mkdtemp() + "/run.pt", step=10, modules={"policy": net},
    ...                        optimizers={"optimizer": opt}, extra={"seed": 0})
    >>> ckpt = load_checkpoint(path, modules={"policy": nn.Linear(2, 2)})
    >>> ckpt.step, ckpt.extra
    (10, {'seed': 0})
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .tokens.book import TokenBook
from .utils import atomic_write, load_torch_file
from .validation import check_int

__all__ = ["CHECKPOINT_VERSION", "Checkpoint", "save_checkpoint", "load_checkpoint",
           "rng_state", "set_rng_state", "state_on_cpu"]

#: version of the file layout written by :func:`save_checkpoint`
CHECKPOINT_VERSION = 1
_KIND = "torchrl_extoken.checkpoint"


def rng_state() -> dict:
    """The global RNG states: torch (CPU, and CUDA when available), numpy and ``random``.

    Numpy's state is stored as tensors and plain numbers, so that the checkpoint loads
    with ``torch.load(weights_only=True)``.

    Example:
        >>> state = rng_state()
        >>> sorted(state)
        ['numpy', 'python', 'torch', 'torch_cuda']
    """
    # the legacy global generator is the state third-party code draws from unseeded
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    return {
        "torch": torch.get_rng_state(),
        "torch_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restores the global RNG states saved by :func:`rng_state`.

    CUDA states are restored only on a machine with as many CUDA devices.

    Args:
        state (dict): what :func:`rng_state` returned.

    Example:
        >>> state = rng_state()
        >>> a = torch.rand(1)
        >>> set_rng_state(state)
        >>> bool(torch.rand(1) == a)
        True
    """
    torch.set_rng_state(state["torch"])
    cuda = state.get("torch_cuda") or []
    if cuda and torch.cuda.is_available() and torch.cuda.device_count() == len(cuda):
        torch.cuda.set_rng_state_all(cuda)
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],  # noqa: NPY002
                         n["has_gauss"], n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(
    path: str | os.PathLike,
    *,
    step: int,
    modules: dict | None = None,
    optimizers: dict | None = None,
    token_book: TokenBook | None = None,
    extra: dict | None = None,
) -> Path:
    """Writes a checkpoint atomically (temporary file, fsync, rename).

    Args:
        path: the destination file.

    Keyword Args:
        step (int): the training step the state belongs to (steps done so far).
        modules (dict, optional): name to ``nn.Module`` (anything with ``state_dict``).
        optimizers (dict, optional): name to ``torch.optim.Optimizer``.
        token_book (TokenBook, optional): saved with the run, so that a policy and the
            tokens it was trained on travel together.
        extra (dict, optional): metadata, restricted to what ``torch.load(weights_only=True)``
            reads back (tensors, numbers, strings, lists, dicts, ``None``).

    Returns:
        the path written.

    Example:
        >>> import tempfile
        >>> save_checkpoint(tempfile.mkdtemp() + "/c.pt", step=0).name
        'c.pt'
    """
    state = {
        "kind": _KIND,
        "version": CHECKPOINT_VERSION,
        "step": check_int("step", step, low=0),
        # device-free: a run trained on a GPU resumes on any device (load_state_dict moves
        # each tensor to its parameter's device)
        "modules": {name: state_on_cpu(m.state_dict()) for name, m in (modules or {}).items()},
        "optimizers": {name: state_on_cpu(o.state_dict()) for name, o in (optimizers or {}).items()},
        "rng": rng_state(),
        "token_book": None if token_book is None else token_book.state_dict(),
        "extra": dict(extra or {}),
    }
    return atomic_write(path, lambda tmp: torch.save(state, tmp))


@dataclass
class Checkpoint:
    """A checkpoint read by :func:`load_checkpoint`.

    Attributes:
        path (Path): the file it was read from.
        step (int): the step it was saved at.
        extra (dict): the metadata saved with it.
        state (dict): the raw file contents (module and optimiser state dicts, RNG states).

    Example:
        >>> ckpt = load_checkpoint("run.pt")  # doctest: +SKIP
        >>> ckpt.restore(modules={"policy": actor}, optimizers={"optimizer": optim})  # doctest: +SKIP
    """

    path: Path
    step: int
    extra: dict = field(default_factory=dict)
    state: dict = field(default_factory=dict, repr=False)

    @property
    def module_names(self) -> list[str]:
        """Names of the saved modules."""
        return sorted(self.state["modules"])

    @property
    def token_book(self) -> TokenBook | None:
        """The saved :class:`~torchrl_extoken.tokens.TokenBook`, or ``None``."""
        book = self.state.get("token_book")
        return None if book is None else TokenBook.from_state_dict(book, source=str(self.path))

    def restore(self, *, modules: dict | None = None, optimizers: dict | None = None,
                rng: bool = True) -> Checkpoint:
        """Loads the saved states into ``modules`` and ``optimizers`` (by name), and the RNGs.

        Keyword Args:
            modules (dict, optional): name to module; every name must be in the file.
            optimizers (dict, optional): name to optimiser; every name must be in the file.
            rng (bool): restore the global RNG states too. Defaults to ``True``.

        Returns:
            ``self``.

        Raises:
            ValueError: for a name the file does not hold, or a state dict that does not fit.

        Example:
            >>> ckpt.restore(modules={"policy": actor}, rng=False)  # doctest: +SKIP
        """
        for group, targets in (("modules", modules), ("optimizers", optimizers)):
            saved = self.state[group]
            for name, target in (targets or {}).items():
                if name not in saved:
                    raise ValueError(
                        f"The checkpoint {str(self.path)!r} has no {group[:-1]} {name!r}; it holds "
                        f"{group} {sorted(saved)}."
                    )
                try:
                    target.load_state_dict(saved[name])
                except (RuntimeError, ValueError, KeyError) as err:
                    raise ValueError(
                        f"The {group[:-1]} {name!r} of checkpoint {str(self.path)!r} does not fit "
                        f"the {type(target).__name__} given: {err}"
                    ) from err
        if rng:
            set_rng_state(self.state["rng"])
        return self


def state_on_cpu(state):
    """``state`` (nested dicts, lists and tensors) with every tensor on the CPU: what a
    checkpoint saves, so that it loads onto any device.

    Args:
        state: a state dict, or any nesting of dicts, lists, tuples and tensors.

    Example:
        >>> state_on_cpu({"w": [torch.zeros(1)]})["w"][0].device
        device(type='cpu')
    """
    if isinstance(state, torch.Tensor):
        return state.cpu()
    if isinstance(state, dict):
        out = type(state)((k, state_on_cpu(v)) for k, v in state.items())
        if hasattr(state, "_metadata"):  # a module's state dict: its versions load with it
            out._metadata = state._metadata
        return out
    if isinstance(state, list | tuple):
        return type(state)(state_on_cpu(v) for v in state)
    return state


def load_checkpoint(
    path: str | os.PathLike,
    *,
    modules: dict | None = None,
    optimizers: dict | None = None,
    restore_rng: bool = True,
) -> Checkpoint:
    """Reads a checkpoint written by :func:`save_checkpoint` and restores it.

    With no ``modules`` and ``optimizers`` and ``restore_rng=False`` nothing is
    restored: the returned :class:`Checkpoint` can be inspected (e.g. its ``extra``
    checked against the current run) before :meth:`Checkpoint.restore`.

    Args:
        path: the checkpoint file.

    Keyword Args:
        modules (dict, optional): name to module, loaded from the file's state dicts.
        optimizers (dict, optional): name to optimiser, likewise.
        restore_rng (bool): restore the global RNG states. Defaults to ``True``.

    Returns:
        a :class:`Checkpoint`.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: for a file that is not a checkpoint, another version, a missing name,
            or a state dict that does not fit.

    Example:
        >>> ckpt = load_checkpoint("warmup.pt", modules={"policy": actor})  # doctest: +SKIP
        >>> ckpt.step  # doctest: +SKIP
        2000
    """
    path = Path(path)
    state = load_torch_file(path, "checkpoint")
    if not isinstance(state, dict) or state.get("kind") != _KIND:
        # the warm-up wrote its own layout ({"format": 1, ...}) before this module existed
        old = isinstance(state, dict) and "format" in state
        raise ValueError(
            f"{str(path)!r} is not a checkpoint written by save_checkpoint (kind {_KIND!r})"
            + ("; it is an old warm-up checkpoint, which cannot be resumed: start over."
               if old else ".")
        )
    if state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{str(path)!r} is a checkpoint of version {state.get('version')!r}; this library "
            f"reads version {CHECKPOINT_VERSION}."
        )
    ckpt = Checkpoint(path=path, step=int(state["step"]), extra=state["extra"], state=state)
    return ckpt.restore(modules=modules, optimizers=optimizers, rng=restore_rng)
