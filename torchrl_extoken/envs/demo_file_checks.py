"""What the demo-file readers share: the error, the extras, the checks of rows and widths.

:class:`DemoFileError` names the file and the key of every refusal; the row checks turn a
file's arrays into float32 ``[T, d]`` rows by the readers' alignment rule
(:mod:`.demo_files`, :mod:`.lerobot_files`).
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence

import numpy as np

__all__ = ["DemoFileError", "StateKey", "check_width", "episode_rows", "numeric_rows",
           "require_extra", "state_key_list"]

#: an observation key, or ``(key, columns)`` to take a column range of it
StateKey = str | tuple[str, slice]


class DemoFileError(ValueError):
    """A demo file that cannot be read as demos; the message names the file and the key.

    Example:
        >>> str(DemoFileError("a.hdf5", "data/demo_0/actions", "is missing"))
        'a.hdf5: data/demo_0/actions: is missing'
    """

    def __init__(self, file, key: str, problem: str):
        super().__init__(f"{file}: {key}: {problem}")
        self.file, self.key = str(file), key


def require_extra(module: str, extra: str, reader: str):
    """Imports ``module``, or raises an ``ImportError`` naming the extra that installs it.

    Args:
        module (str): the module to import.
        extra (str): the package extra that brings it, e.g. ``"hdf5"``.
        reader (str): the function that needs it, for the message.

    Example:
        >>> require_extra("json", "none", "demos_from_hdf5").__name__
        'json'
    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{reader} needs {module}, which is not installed: "
                          f"pip install 'torchrl-extoken[{extra}]' (or -e \".[{extra}]\").") from err


def state_key_list(state_keys: Sequence[StateKey]) -> list[tuple[str, slice]]:
    """``state_keys`` as ``(key, columns)`` pairs, each entry checked.

    Example:
        >>> state_key_list(["ee_pos", ("gripper_states", slice(0, 1))])[1]
        ('gripper_states', slice(0, 1, None))
    """
    if isinstance(state_keys, str):
        state_keys = [state_keys]
    out = []
    for entry in state_keys:
        key, columns = (entry, slice(None)) if isinstance(entry, str) else entry
        if not isinstance(key, str) or not isinstance(columns, slice):
            raise TypeError(f"state_keys entries must be a key or (key, slice), got {entry!r}.")
        out.append((key, columns))
    if not out:
        raise ValueError("state_keys is empty: name the observation keys of the state.")
    return out


def numeric_rows(file, key: str, value) -> np.ndarray:
    """``value`` as finite float32 ``[T, d]`` rows (``[T]`` becomes ``[T, 1]``), or a refusal.

    Example:
        >>> numeric_rows("a.hdf5", "data/demo_0/actions", [1, 2]).shape
        (2, 1)
    """
    array = np.asarray(value)
    if array.dtype.kind not in "fiub":
        raise DemoFileError(file, key, f"holds {array.dtype}, expected numbers.")
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[0] == 0:
        raise DemoFileError(file, key, f"must be [T, d] with T >= 1, got {list(array.shape)}.")
    if not np.isfinite(array).all():
        row = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise DemoFileError(file, key, f"holds a non-finite value (NaN or inf) at step {row}.")
    return array.astype(np.float32)


def episode_rows(file, where: str, states: np.ndarray, actions: np.ndarray, *,
             next_state: np.ndarray | None, action_key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(states [T + 1, S], actions [T, A])`` of one episode's rows, by the alignment rule.

    Example:
        >>> s, a = episode_rows("f", "e/", np.zeros((3, 2)), np.zeros((3, 1)), next_state=None,
        ...                     action_key="actions")
        >>> s.shape, a.shape
        ((3, 2), (2, 1))
    """
    if states.shape[0] != actions.shape[0]:
        raise DemoFileError(file, f"{where}{action_key}",
                            f"has {actions.shape[0]} steps, the observations {states.shape[0]}: "
                            "an episode's entries must have one row per step.")
    if next_state is not None:
        return np.concatenate([states, next_state[-1:]]), actions
    if states.shape[0] < 2:
        raise DemoFileError(file, where.rstrip("/") or action_key,
                            "has 1 step: with no next observation it needs at least 2.")
    return states, actions[:-1]


def check_width(widths: dict, file, key: str, what: str, width: int) -> None:
    """Raises unless ``width`` is the first episode's ``what`` width (kept in ``widths``).

    Example:
        >>> widths = {}
        >>> check_width(widths, "a.hdf5", "obs", "state", 4); widths["state"][0]
        4
    """
    first = widths.setdefault(what, (width, file, key))
    if first[0] != width:
        raise DemoFileError(file, key, f"gives {what}s of width {width}, but {first[2]} in "
                            f"{first[1]} gives {first[0]}: every episode's {what}s must have "
                            "one width.")
