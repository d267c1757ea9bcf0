"""Where a run's learner lives: the ``device`` setting, and the collecting copy of the policy.

The trainers follow TorchRL's collector conventions: the envs step on the CPU
(``env_device``), the collector stores its batches there (``storing_device``) and runs a
CPU copy of the policy (``policy_device``), while the learner (the policy, its loss and
its optimiser) lives on ``device``. After each update the learner's weights reach the
collecting copy and every worker through ``collector.update_policy_weights_()``. On the
CPU the collecting copy is the learner itself, so nothing is copied.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict

__all__ = ["DEVICES", "resolve_device", "place_learner", "collecting_policy", "sync_policy_weights",
           "to_learner"]

#: the spellings ``device=`` takes (``"cuda:N"`` names a GPU by its index)
DEVICES = ("cpu", "cuda", "cuda:N", "auto")


def resolve_device(device, *, argument: str = "device") -> torch.device:
    """The :class:`torch.device` that ``device`` stands for, checked to be there.

    Args:
        device (str or torch.device): ``"cpu"``, ``"cuda"``, ``"cuda:N"``, or ``"auto"``
            (CUDA when a GPU is there, else the CPU). An int (torch's CUDA index) is
            refused: write ``"cuda:N"``.

    Keyword Args:
        argument (str): the argument's name in the error. Defaults to ``"device"``.

    Raises:
        ValueError: for a spelling that is none of these, or a GPU that is not there.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("tpu")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: device='tpu' is not a device: expected one of 'cpu', 'cuda', 'cuda:N', ...
    """
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = None
    # a name or a torch.device: torch would also read an int as a CUDA index, and a bool
    # as an int, which a config typo should not turn into a GPU
    if isinstance(device, str | torch.device):
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError, ValueError):
            dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"{argument}={device!r} is not a device: expected one of "
                         + ", ".join(repr(d) for d in DEVICES) + " (or a torch.device).")
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"{argument}={device!r} but no CUDA GPU is available here: use "
                             "device='cpu' (or 'auto', which picks CUDA only when it is there).")
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"{argument}={device!r} but this machine has {count} CUDA "
                             f"GPU(s) (cuda:0..cuda:{count - 1}).")
    return dev


def place_learner(device, *modules) -> torch.device:
    """Resolves ``device`` (:func:`resolve_device`) and moves each module there.

    Args:
        device (str or torch.device): the learner's device.
        *modules (nn.Module or None): the learner's modules (``None`` ones are skipped).

    Returns:
        the resolved :class:`torch.device`.

    Example:
        >>> place_learner("cpu", torch.nn.Linear(2, 2), None)
        device(type='cpu')
    """
    dev = resolve_device(device)
    for module in modules:
        if module is not None:
            module.to(dev)
    return dev


def collecting_policy(learner: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """The policy the collector runs on the CPU: ``learner`` itself when it lives on the
    CPU, else a CPU copy of it (weights, distribution settings and all).

    Args:
        learner (nn.Module): the trained policy, already on ``device``.
        device (torch.device): where the learner lives.

    Example:
        >>> net = torch.nn.Linear(2, 2)
        >>> collecting_policy(net, torch.device("cpu")) is net
        True
    """
    if device.type == "cpu":
        return learner
    cpu = copy.deepcopy(learner).to("cpu")
    for p in cpu.parameters():
        p.requires_grad_(False)
    return cpu


def sync_policy_weights(collector, learner: torch.nn.Module,
                        collecting: torch.nn.Module) -> None:
    """Gives the collecting copy, and every collector worker, the learner's weights.

    The collecting copy is updated in place (its buffers are the ones the workers read
    in shared memory), then ``collector.update_policy_weights_()`` pushes them, which is
    what TorchRL's weight-sync schemes need to see a change (``SharedMemWeightSyncScheme``
    with ``atomic=True``, the remote collectors).

    Args:
        collector: a TorchRL collector (or the Ray collector of
            :mod:`~torchrl_extoken.training.ray_collection`).
        learner (nn.Module): the trained policy.
        collecting (nn.Module): the policy the collector was built with.

    Example:
        >>> sync_policy_weights(collector, actor, collecting)  # doctest: +SKIP
    """
    if collecting is not learner:
        weights = TensorDict.from_module(learner).data
        TensorDict.from_module(collecting).data.update_(weights.to("cpu"))
    collector.update_policy_weights_()


def to_learner(batch, device: torch.device):
    """``batch`` on the learner's ``device`` (itself when that is the CPU, where it was
    collected).

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"a": torch.zeros(2)}, [2])
        >>> to_learner(td, torch.device("cpu")) is td
        True
    """
    return batch if device.type == "cpu" else batch.to(device, non_blocking=True)
