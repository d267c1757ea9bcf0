"""Argument checks, errors and the policy interface that several layers share.

Every layer of the package (envs, tokens, modules, transforms, objectives, training,
evaluation) validates its inputs with these helpers, so a bad value gets the same clear
message wherever it enters: what the value is, what was given, what was expected.

* :class:`MissingKeyError`: a tensordict lacks an entry a module reads.
* :func:`check_index`: the one check that integer ids (exploration tokens, task ids) lie
  in ``[0, n)``.
* :func:`check_integer`, :func:`check_int`, :func:`check_real`, :func:`check_fraction`,
  :func:`check_bool`, :func:`check_one_of`, :func:`check_finite`, :func:`num_tokens_of`:
  dtype, integer, number, flag, choice and finiteness checks, and the reader of ``K``.
* :func:`check_action_bounds`: warns when an env's actions reach past a policy's range.
* :func:`check_token_mask`, :func:`allowed_tokens`: the per-task token mask (which of the
  ``K`` tokens exist for each task, ``TokenBook.token_mask()``) and its rows for a batch
  of task ids, shared by every component that draws or scores tokens.
* :class:`ChunkPolicy`, :class:`TokenPolicy` and :func:`policy_interface`: what code that
  runs a policy (the rollout, the warm-up) may read from it.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from tensordict.utils import NestedKey
from torchrl.data.vla.schema import INSTRUCTION_KEY

__all__ = [
    "MissingKeyError",
    "check_index",
    "check_integer",
    "check_int",
    "check_real",
    "check_fraction",
    "check_bool",
    "check_action_bounds",
    "check_one_of",
    "check_finite",
    "num_tokens_of",
    "check_token_mask",
    "allowed_tokens",
    "ChunkPolicy",
    "TokenPolicy",
    "PolicyInterface",
    "policy_interface",
]


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (``KeyError`` quotes its message).

    Example:
        >>> str(MissingKeyError("no 'action' entry"))
        "no 'action' entry"
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def present_keys(td) -> list[str]:
    """The entries of a tensordict, nested and non-tensor ones included, as sorted strings.

    Example:
        >>> from tensordict import TensorDict
        >>> present_keys(TensorDict({("a", "b"): torch.zeros(1), "c": torch.zeros(1)}, [1]))
        ["('a', 'b')", 'c']
    """
    from tensordict import TensorDictBase
    from tensordict.utils import is_non_tensor

    # non-tensor entries (an instruction string) are not leaves for keys(leaves_only=True)
    return sorted(str(k) for k in td.keys(True) if not isinstance(td.get(k), TensorDictBase)
                  or is_non_tensor(td.get(k)))


def require_entry(td, key, what: str, *, owner: str, source: str = "the input tensordict",
                  hint: str = ""):
    """``td[key]``, or a :class:`MissingKeyError` naming the owner, the key and what is there.

    Args:
        td (TensorDictBase): where to read.
        key (NestedKey): the entry.
        what (str): what the entry holds, for the message ("the task id").

    Keyword Args:
        owner (str): who needs it ("ExTokenPolicyNet").
        source (str): what ``td`` is, for the message. Defaults to "the input tensordict".
        hint (str): appended to the message (how to fix it).

    Example:
        >>> from tensordict import TensorDict
        >>> require_entry(TensorDict({}, []), "task_id", "the task id", owner="me")
        Traceback (most recent call last):
        ...
        torchrl_extoken.validation.MissingKeyError: me expected the task id at key 'task_id', but the input tensordict has no such entry. Present keys: [].
    """
    value = td.get(key, None)
    if value is None:
        raise MissingKeyError(
            f"{owner} expected {what} at key {key!r}, but {source} has no such entry. "
            f"Present keys: {present_keys(td)}.{(' ' + hint) if hint else ''}"
        )
    return value


def check_integer(values, *, what: str) -> torch.Tensor:
    """Returns ``values`` as an int64 tensor, or raises a ``TypeError`` for non-integer dtypes.

    Args:
        values: an int, a sequence of ints or a tensor.

    Keyword Args:
        what (str): what the values are, for the message.

    Example:
        >>> check_integer([0.5], what="task ids")
        Traceback (most recent call last):
        ...
        TypeError: task ids must be an integer tensor, got dtype torch.float32.
    """
    t = torch.as_tensor(values)
    if t.dtype.is_floating_point or t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"{what} must be an integer tensor, got dtype {t.dtype}.")
    return t.long()


def check_index(values, size: int | None, *, what: str, hint: str = "") -> torch.Tensor:
    """Checks that ``values`` are integer ids in ``[0, size)`` and returns them as int64.

    This is the single "token in ``[0, K)``" check of the package; it serves task ids and
    other table indices as well.

    Args:
        values: an int, a sequence of ints or an integer tensor.
        size (int, optional): the exclusive upper bound (``K`` for exploration tokens);
            ``None`` checks ``values >= 0`` only.

    Keyword Args:
        what (str): what the values are, for the message (e.g. ``"The exploration token
            at key 'exploration_token'"``).
        hint (str): appended to the bound in the message, e.g. ``" (the policy's K)"``.

    Returns:
        an int64 tensor of the same shape.

    Raises:
        TypeError: for a floating-point, complex or bool dtype.
        ValueError: naming the values outside the range.

    Examples:
        >>> check_index([0, 2], 3, what="tokens").tolist()
        [0, 2]
        >>> check_index([3, -1], 3, what="tokens")
        Traceback (most recent call last):
        ...
        ValueError: tokens must lie in [0, 3), got the value(s) [-1, 3].
    """
    t = check_integer(values, what=what)
    bad = (t < 0) if size is None else (t < 0) | (t >= size)
    if bad.any():
        bound = "be >= 0" if size is None else f"lie in [0, {size})"
        raise ValueError(f"{what} must {bound}{hint}, got the value(s) {t[bad].unique().tolist()}.")
    return t


def check_int(name: str, value, low: int | None = 1, *, strict: bool = False) -> int:
    """Returns ``value`` as an ``int`` if it is an integer ``>= low``, else raises.

    Args:
        name (str): the argument's name, for the message.
        value: the value given (``bool`` is refused; integral floats such as ``3.0`` pass
            unless ``strict``).
        low (int, optional): the smallest accepted value; ``None``: any integer. Defaults
            to ``1``.

    Keyword Args:
        strict (bool): refuse every float, integral ones too (a count that the code
            passes to ``range`` or a tensor shape as given). Defaults to ``False``.

    Example:
        >>> check_int("num_envs", 0)
        Traceback (most recent call last):
        ...
        ValueError: num_envs must be an integer >= 1, got 0.
        >>> check_int("steps", 2.0, strict=True)
        Traceback (most recent call last):
        ...
        ValueError: steps must be an integer >= 1, got 2.0 (a float).
    """
    kind = numbers.Integral if strict else numbers.Real
    allowed = "an integer" if low is None else f"an integer >= {low}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be {allowed}, got {value!r}.")
    if not isinstance(value, kind):
        raise ValueError(f"{name} must be {allowed}, got {value!r} (a float).")
    if not math.isfinite(value) or int(value) != value or (low is not None and value < low):
        raise ValueError(f"{name} must be {allowed}, got {value!r}.")
    return int(value)


def check_real(name: str, value, low: float | None = None, high: float | None = None, *,
               low_open: bool = False, high_open: bool = False) -> float:
    """Returns ``value`` as a ``float`` if it is a finite number inside the bounds, else raises.

    Args:
        name (str): the argument's name, for the message.
        value: the value given (``bool``, strings, NaN and inf are refused).
        low (float, optional): the lower bound (``None``: none).
        high (float, optional): the upper bound (``None``: none).

    Keyword Args:
        low_open (bool): exclude ``low`` itself. Defaults to ``False``.
        high_open (bool): exclude ``high`` itself. Defaults to ``False``.

    Example:
        >>> check_real("temperature", float("nan"), 0, low_open=True)
        Traceback (most recent call last):
        ...
        ValueError: temperature must be > 0, got nan (not finite).
        >>> check_real("gamma", 1.5, 0, 1, low_open=True)
        Traceback (most recent call last):
        ...
        ValueError: gamma must be in (0, 1], got 1.5.
    """
    if low is not None and high is not None:
        allowed = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    elif low is not None:
        allowed = f"{'>' if low_open else '>='} {low:g}"
    elif high is not None:
        allowed = f"{'<' if high_open else '<='} {high:g}"
    else:
        allowed = "a finite number"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be {allowed}, got {value!r} (not a number).")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be {allowed}, got {value!r} (not finite).")
    below = low is not None and (v <= low if low_open else v < low)
    above = high is not None and (v >= high if high_open else v > high)
    if below or above:
        raise ValueError(f"{name} must be {allowed}, got {value!r}.")
    return v


def check_bool(name: str, value) -> bool:
    """Returns ``value`` if it is a ``bool``, else raises (``"no"`` or ``0`` is not a flag).

    Args:
        name (str): the argument's name, for the message.
        value: the value given.

    Example:
        >>> check_bool("resume", "no")
        Traceback (most recent call last):
        ...
        ValueError: resume must be True or False, got 'no'.
    """
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}.")
    return value


def check_fraction(name: str, value) -> float:
    """A fraction in ``[0, 1)`` as a ``float``: :func:`check_real` with those bounds (``name``
    and ``value`` as there).

    Example:
        >>> check_fraction("epsilon", 0.25), check_fraction("epsilon", 0)
        (0.25, 0.0)
    """
    return check_real(name, value, 0.0, 1.0, high_open=True)


def check_action_bounds(action_range, action_spec, *, what: str = "The policy") -> None:
    """Warns when the env's action bounds reach outside the actions a policy can emit.

    A bin head spans a fixed box (``[-1, 1]`` by default); on an env whose actions are
    bounded wider, the rest of each axis is unreachable, and the policy still runs.

    Args:
        action_range (tuple of float or None): the policy's ``(low, high)``
            (``ExTokenActor.action_range``); ``None``: nothing to compare.
        action_spec: the env's action spec; one without a box (``Unbounded``) is not
            compared.

    Keyword Args:
        what (str): the policy, for the message.

    Example:
        >>> from torchrl.data import Bounded
        >>> check_action_bounds((-1.0, 1.0), Bounded(-2.0, 2.0, shape=(4,)))  # doctest: +SKIP
        UserWarning: The policy emits actions in [-1, 1] (its bins' range), but the env's action bounds are [-2, 2] ...
    """
    space = getattr(action_spec, "space", None)
    if action_range is None or not hasattr(space, "low") or not hasattr(space, "high"):
        return
    low, high = (float(v) for v in action_range)
    env_low, env_high = float(space.low.min()), float(space.high.max())
    if env_low < low - 1e-6 or env_high > high + 1e-6:
        warnings.warn(
            f"{what} emits actions in [{low:g}, {high:g}] (its bins' range), but the env's "
            f"action bounds are [{env_low:g}, {env_high:g}]: the actions outside [{low:g}, "
            f"{high:g}] are unreachable. Build the policy with low={env_low:g}, high="
            f"{env_high:g} (ExTokenActor(low=..., high=...)), or rescale the env's actions.",
            UserWarning, stacklevel=3)


def check_one_of(what: str, value, choices) -> None:
    """Raises a ``ValueError`` naming ``value`` unless it is one of ``choices``.

    Args:
        what (str): what the value is, for the message (e.g. ``"split"``).
        value: the value given.
        choices: the accepted values.

    Example:
        >>> check_one_of("split", "test", ("train", "eval"))
        Traceback (most recent call last):
        ...
        ValueError: Unknown split 'test'; expected one of ('train', 'eval').
    """
    if value not in choices:
        raise ValueError(f"Unknown {what} {value!r}; expected one of {tuple(choices)}.")


def check_finite(value: torch.Tensor, what: str, *, event_dims: int = 1) -> torch.Tensor:
    """Raises a ``ValueError`` naming the batch rows where ``value`` holds NaN or inf.

    Integer tensors pass unchecked (they cannot hold either).

    Args:
        value (torch.Tensor): ``[*batch, *event]``.
        what (str): what the value is, for the message (e.g. ``"The state at key
            ('observation', 'state')"``).

    Keyword Args:
        event_dims (int): trailing dims of one element (``1`` for a state vector, ``3``
            for an image). Defaults to ``1``.

    Example:
        >>> check_finite(torch.tensor([[0.0, float("nan")]]), "The state")
        Traceback (most recent call last):
        ...
        ValueError: The state holds NaN or infinite values at batch row(s) [0] (of 1); expected finite values.
    """
    if not (value.is_floating_point() or value.is_complex()):
        return value
    finite = torch.isfinite(value)
    if not bool(finite.all()):
        n_batch = value.shape[: max(value.ndim - event_dims, 0)].numel()
        rows = torch.nonzero(~finite.reshape(n_batch, -1).all(1)).flatten()
        raise ValueError(
            f"{what} holds NaN or infinite values at batch row(s) {rows[:10].tolist()} (of "
            f"{n_batch}); expected finite values."
        )
    return value


def num_tokens_of(source) -> int:
    """The number of exploration tokens ``K`` that ``source`` declares.

    Accepts an ``int``, or any object with an integer ``K`` or ``num_tokens`` attribute
    (a :class:`~torchrl_extoken.tokens.TokenBook`, an
    :class:`~torchrl_extoken.modules.ExTokenPolicyNet`, an
    :class:`~torchrl_extoken.modules.ExTokenActor`, an exploration-token transform, ...).

    Args:
        source: an ``int`` or an object exposing ``num_tokens`` / ``K``.

    Example:
        >>> num_tokens_of(4)
        4
    """
    if isinstance(source, bool):
        raise TypeError(f"Expected a number of tokens, got the bool {source!r}.")
    if isinstance(source, int):
        return source
    # a TokenBook's K is an attribute (its num_tokens(task) is a per-task method)
    for attr in ("K", "num_tokens"):
        value = getattr(source, attr, None)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    raise TypeError(
        f"Cannot read a number of exploration tokens from {type(source).__name__}: expected "
        "an int or an object with an integer 'K' or 'num_tokens' attribute."
    )


def check_token_mask(mask, num_tokens: int, *, what: str = "token_mask") -> torch.Tensor:
    """Checks a per-task token mask and returns it as a CPU bool tensor ``[num_tasks, K]``.

    Row ``t`` says which of the ``K`` tokens exist for task id ``t`` (``True``: the
    token may be drawn). :meth:`~torchrl_extoken.tokens.TokenBook.token_mask` makes one;
    a book fitted with ``K="auto"`` gives each task its own number of tokens. A row may
    be all ``False`` (a task id the book does not have): drawing for that task is an
    error, raised by :func:`allowed_tokens`.

    Args:
        mask: a bool tensor (or nested sequence) ``[num_tasks, K]``.
        num_tokens (int): ``K``, the width the mask must have.

    Keyword Args:
        what (str): the argument's name, for the message.

    Raises:
        TypeError: for a mask that is not boolean.
        ValueError: for a mask that is ragged, not 2-D, of another width than ``K``, or empty.

    Example:
        >>> check_token_mask([[True, True, False], [True, True, True]], 3).sum(-1).tolist()
        [2, 3]
        >>> check_token_mask([[True, False]], 3)
        Traceback (most recent call last):
        ...
        ValueError: token_mask must have shape [num_tasks, 3] (one column per token), got [1, 2].
    """
    try:
        mask = torch.as_tensor(mask)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{what} must have shape [num_tasks, {int(num_tokens)}] (one row of bools "
                         f"per task, all of one length), got {mask!r}.") from None
    if mask.dtype != torch.bool:
        raise TypeError(f"{what} must be a bool tensor [num_tasks, K] (True: the token exists for "
                        f"that task), got dtype {mask.dtype}.")
    if mask.ndim != 2 or mask.shape[1] != int(num_tokens) or mask.shape[0] == 0:
        raise ValueError(f"{what} must have shape [num_tasks, {int(num_tokens)}] (one column per "
                         f"token), got {list(mask.shape)}.")
    return mask.detach().cpu()


def allowed_tokens(mask: torch.Tensor, task, *, what: str = "The task ids") -> torch.Tensor:
    """The mask rows of a batch of task ids: bool ``[*task.shape, K]``.

    Args:
        mask (torch.Tensor): a mask checked by :func:`check_token_mask`.
        task: integer task ids, any shape.

    Keyword Args:
        what (str): what the task ids are, for the message.

    Raises:
        ValueError: for a task id outside the mask's rows, or a task without any token.

    Example:
        >>> mask = check_token_mask([[True, False], [True, True]], 2)
        >>> allowed_tokens(mask, torch.tensor([1, 0])).tolist()
        [[True, True], [True, False]]
    """
    task = check_index(task, mask.shape[0], what=what, hint=" (the token mask's rows)")
    rows = mask.to(task.device)[task]
    empty = ~rows.any(-1)
    if empty.any():
        raise ValueError(f"{what} {task[empty].unique().tolist()} have no token in the token "
                         "mask (an all-False row: a task the TokenBook was not fitted on).")
    return rows



# ----------------------------------------------------------------------------- policies
@runtime_checkable
class ChunkPolicy(Protocol):
    """A TensorDict policy that writes an action chunk of ``chunk_size`` env steps.

    The least a policy needs to be rolled out by
    :func:`~torchrl_extoken.evaluation.evaluate`: it reads ``in_keys`` and writes the chunk
    ``[*batch, chunk_size, action_dim]``. A policy that reads
    ``"language_instruction"`` lists it in ``in_keys``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> isinstance(ExTokenActor(num_tokens=2, chunk_size=4), ChunkPolicy)
        True
    """

    chunk_size: int
    in_keys: Sequence[NestedKey]


@runtime_checkable
class TokenPolicy(ChunkPolicy, Protocol):
    """A :class:`ChunkPolicy` that declares how it is conditioned.

    :class:`~torchrl_extoken.modules.ExTokenActor` implements it. Code that runs a policy
    reads these attributes instead of reaching into the policy's network.

    Attributes:
        use_token (bool): whether it reads an exploration token (``False``: the baseline).
        num_tokens (int): ``K``, tokens it accepts, ``[0, K)`` (``0`` for the baseline).
        token_key (NestedKey): where it reads the token.
        instruction_key (NestedKey or None): where it reads the instruction string, or
            ``None`` when it reads none.
        task_table_size (int or None): rows of the table it looks ``"task_id"`` up in, or
            ``None`` when it reads no task id.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> isinstance(ExTokenActor(num_tokens=2, chunk_size=4), TokenPolicy)
        True
    """

    use_token: bool
    num_tokens: int
    token_key: NestedKey
    instruction_key: NestedKey | None
    task_table_size: int | None


@dataclass(frozen=True)
class PolicyInterface:
    """What :func:`policy_interface` read from a policy, validated.

    Attributes:
        chunk_size (int): env steps per decision.
        use_token (bool): whether it reads an exploration token.
        num_tokens (int): ``K`` (``0`` when ``use_token`` is ``False``).
        token_key (NestedKey): where it reads the token.
        instruction_key (NestedKey or None): where it reads the instruction, or ``None``.
        task_table_size (int or None): task ids it can look up, or ``None``.
        action_range (tuple of float or None): the ``(low, high)`` its actions span, or
            ``None`` when it declares none.

    Example:
        >>> PolicyInterface(8, False, 0, "exploration_token", None, None).use_token
        False
    """

    chunk_size: int
    use_token: bool
    num_tokens: int
    token_key: NestedKey
    instruction_key: NestedKey | None
    task_table_size: int | None
    action_range: tuple[float, float] | None = None


def policy_interface(actor) -> PolicyInterface:
    """Reads the declared interface of a policy: a :class:`TokenPolicy` or a :class:`ChunkPolicy`.

    A plain :class:`ChunkPolicy` is read as an unconditioned policy (no token, no task
    table) that reads the instruction when ``"language_instruction"`` is in its
    ``in_keys``.

    Args:
        actor: the policy.

    Raises:
        TypeError: when ``actor`` declares no ``chunk_size`` or ``in_keys``.
        ValueError: for a ``chunk_size`` that is not a positive integer, or a
            token-conditioned policy with ``num_tokens < 1``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> policy_interface(ExTokenActor(num_tokens=3, instruction="none", chunk_size=4))
        PolicyInterface(chunk_size=4, use_token=True, num_tokens=3, token_key='exploration_token', instruction_key=None, task_table_size=None, action_range=(-1.0, 1.0))
    """
    if not isinstance(actor, ChunkPolicy):
        raise TypeError(
            f"{type(actor).__name__} is not a chunk policy: it must declare chunk_size (the env "
            "steps one decision executes) and in_keys (see torchrl_extoken.validation.ChunkPolicy)."
        )
    chunk = check_int("chunk_size", actor.chunk_size)
    if isinstance(actor, TokenPolicy):
        use_token = bool(actor.use_token)
        k = check_int("num_tokens", actor.num_tokens) if use_token else 0
        return PolicyInterface(chunk, use_token, k, actor.token_key, actor.instruction_key,
                               actor.task_table_size, getattr(actor, "action_range", None))
    reads_text = INSTRUCTION_KEY in list(actor.in_keys or [])
    return PolicyInterface(chunk, False, 0, "exploration_token",
                           INSTRUCTION_KEY if reads_text else None, None,
                           getattr(actor, "action_range", None))
