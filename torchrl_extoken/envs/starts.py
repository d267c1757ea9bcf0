"""Which (task, init state, group) each sub-env starts from: the reset plumbing of the GRPO envs.

The batched envs that meet the GRPO env contract (docs/CONTRACTS.md, "The GRPO env
contract"), :class:`~torchrl_extoken.envs.LiberoLikeEnv`,
:class:`~torchrl_extoken.envs.GymGRPOEnv` and :class:`~torchrl_extoken.envs.RealLiberoEnv`,
choose their starts the same way, and share this module for it:

* :class:`StartDrawer` holds the start of every sub-env (``task``, ``init``, ``group``),
  draws the next ones at a (partial) reset in ``"random"`` or ``"cycle"`` mode, with GRPO
  groups of ``G`` consecutive sub-envs sharing a start and a ``group_id``, and applies the
  forced ids of ``set_reset_targets`` and of ``"reset_task_id"`` / ``"reset_init_id"``
  reset entries (``-1``: choose as usual), checked when they are given;
* :class:`InstructionCache` builds the instruction entry and rebuilds it only when the
  task mix changes;
* :func:`check_grouping` and :func:`reset_env_ids` check ``group_repeats`` and read the
  sub-envs a reset concerns.

The env keeps everything else (simulation, observations, rewards); it hands the drawer's
``task`` / ``init`` to its simulations and puts :meth:`StartDrawer.entries` in its outputs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase

from ..validation import check_int, check_integer, check_one_of

__all__ = ["StartDrawer", "InstructionCache", "check_grouping", "reset_env_ids",
           "INIT_STATE_MODES"]

#: the ways a reset chooses (task, init state) when it is not forced
INIT_STATE_MODES = ("random", "cycle")


def check_grouping(num_envs: int, group_repeats: int | None) -> int | None:
    """``group_repeats`` as an ``int`` (or ``None``) once it is checked against ``num_envs``.

    Args:
        num_envs (int): N, the sub-envs of the env.
        group_repeats (int, optional): G, rollouts per GRPO group; it must divide N.

    Raises:
        ValueError: G is not an integer ``>= 1`` or does not divide N.

    Example:
        >>> check_grouping(8, 4), check_grouping(8, None)
        (4, None)
        >>> check_grouping(6, 4)
        Traceback (most recent call last):
        ...
        ValueError: num_envs=6 must be a multiple of group_repeats=4.
    """
    if group_repeats is None:
        return None
    group_repeats = check_int("group_repeats", group_repeats)
    if int(num_envs) % group_repeats:
        raise ValueError(f"num_envs={num_envs} must be a multiple of group_repeats="
                         f"{group_repeats}.")
    return group_repeats


def reset_env_ids(tensordict: TensorDictBase | None, num_envs: int) -> np.ndarray:
    """The sub-envs a reset concerns: those of the ``"_reset"`` mask, or all of them.

    Args:
        tensordict (TensorDictBase, optional): the tensordict given to ``_reset``.
        num_envs (int): N.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"_reset": torch.tensor([[True], [False], [True]])}, [3])
        >>> reset_env_ids(td, 3).tolist(), reset_env_ids(None, 3).tolist()
        ([0, 2], [0, 1, 2])
    """
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return np.arange(num_envs)
    return np.flatnonzero(mask.reshape(num_envs, -1).any(-1).cpu().numpy())


class StartDrawer:
    """The (task, init state, group) of every sub-env of a batched env, drawn at each reset.

    At a reset of sub-envs ``env_ids`` (:meth:`draw`), each one's next start is:

    * forced, where :meth:`set_targets` (one-shot, for the next reset) or a
      ``"reset_task_id"`` / ``"reset_init_id"`` entry of the reset tensordict gives an id
      other than ``-1`` (the entries take precedence over the targets, per key);
    * otherwise drawn: ``"random"`` is uniform over the tasks and then over the task's init
      states; ``"cycle"`` walks through every (task, init) pair in order.

    The ``k``-th episode of a sub-env has a *slot*: with ``group_repeats=G``, ``k * (N /
    G) + i // G``, so the ``G`` members of a block share it (and, in ``"random"`` mode,
    draw their pair from one generator seeded by ``(seed, block, k)``, hence the same
    start even when they reset at different times); without groups, the count of episodes
    started so far (and the draws come from one generator seeded by ``seed``). The slot
    gives the ``"cycle"`` position and ``group_id = group_id_offset + slot + ((seed &
    0x7FFF) << 40)``.

    Attributes:
        task, init, group (np.ndarray): int64 ``[N]``, the current start of each sub-env
            (updated in place at every reset: copy before keeping them).
        episodes (np.ndarray): int64 ``[N]``, episodes started per sub-env since the seed.

    Args:
        num_envs (int): N, the sub-envs.
        task_ids (sequence of int): the tasks drawn from (``"random"`` picks a position
            of this sequence, ``"cycle"`` walks it in order).
        n_init_states (int or mapping): init states per task: one count for every task,
            or ``{task: count}``.

    Keyword Args:
        init_state_mode (str): ``"random"`` (default) or ``"cycle"``.
        group_repeats (int, optional): G, sub-envs per GRPO group (must divide N).
        group_id_offset (int): added to every group id. Defaults to ``0``.
        task_text (str, optional): how an error message describes a valid task id.
            Defaults to "one of this env's tasks [...]".
        init_text (str, optional): how it describes a valid init-state id. Defaults to
            "an init-state id in [0, n)" (with the counts, when they differ per task).

    Example:
        >>> starts = StartDrawer(4, [0, 3], 5, group_repeats=2)
        >>> starts.draw(np.arange(4))
        >>> starts.init.tolist(), starts.group.tolist()  # blocks {0, 1} and {2, 3}
        ([3, 3, 4, 4], [0, 0, 1, 1])
        >>> starts.set_targets([3, -1, 3, -1], [2, -1, 4, -1])
        >>> starts.draw(np.arange(4))
        >>> starts.init.tolist()[0::2], starts.task.tolist()[0::2]
        ([2, 4], [3, 3])
    """

    def __init__(
        self,
        num_envs: int,
        task_ids: Sequence[int],
        n_init_states: int | Mapping[int, int],
        *,
        init_state_mode: str = "random",
        group_repeats: int | None = None,
        group_id_offset: int = 0,
        task_text: str | None = None,
        init_text: str | None = None,
    ):
        check_one_of("init_state_mode", init_state_mode, INIT_STATE_MODES)
        n = self.num_envs = check_int("num_envs", num_envs)
        self.group_repeats = check_grouping(n, group_repeats)
        self.init_state_mode = init_state_mode
        self.group_id_offset = int(group_id_offset)
        self.task_ids = np.asarray(task_ids, dtype=np.int64).reshape(-1)
        if len(self.task_ids) == 0:
            raise ValueError("task_ids is empty: give at least one task id.")
        if isinstance(n_init_states, Mapping):
            self._counts = {int(t): int(c) for t, c in n_init_states.items()}
            missing = sorted(set(self.task_ids.tolist()) - set(self._counts))
            if missing:
                raise ValueError(f"n_init_states has no count for task(s) {missing}.")
            self._uniform = None
            counts = sorted(set(self._counts.values()))
            default_init = f"an init-state id in [0, n) (n = {counts} init states per task)"
        else:
            self._uniform = int(n_init_states)
            self._counts = {int(t): self._uniform for t in self.task_ids.tolist()}
            default_init = f"an init-state id in [0, {self._uniform})"
        if min(self._counts.values()) < 1:
            raise ValueError(f"every task needs at least one init state, got {self._counts}.")
        # the "cycle" order: positions of task_ids, each followed by its init states
        self._ends = np.cumsum([self._counts[int(t)] for t in self.task_ids])
        self._task_text = task_text or f"one of this env's tasks {self.task_ids.tolist()}"
        self._init_text = init_text or default_init
        self.task = np.zeros(n, dtype=np.int64)
        self.init = np.zeros(n, dtype=np.int64)
        self.group = np.zeros(n, dtype=np.int64)
        self.episodes = np.zeros(n, dtype=np.int64)
        self._next_group = 0
        self._targets = None
        self.set_seed(0)

    def set_seed(self, seed: int) -> None:
        """Restarts the draws from ``seed``: a new generator, slots and episodes from 0.

        Args:
            seed (int): the seed of the draws (and of the group ids' high bits).

        Example:
            >>> starts = StartDrawer(2, [0, 1], 50)
            >>> starts.set_seed(7); starts.draw(np.arange(2)); first = starts.init.copy()
            >>> starts.set_seed(7); starts.draw(np.arange(2))
            >>> bool((starts.init == first).all())
            True
        """
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._next_group = 0
        self.episodes[:] = 0

    def n_init_states_of(self, task: int) -> int:
        """The number of init states of ``task``.

        Args:
            task (int): one of :attr:`task_ids`.

        Example:
            >>> StartDrawer(1, [0, 2], {0: 50, 2: 30}).n_init_states_of(2)
            30
        """
        return self._counts[int(task)]

    # ------------------------------------------------------------------ forced ids
    def check_ids(self, value, name: str, kind: str,
                  tasks: np.ndarray | None = None) -> np.ndarray:
        """One forced id per sub-env, checked: ``-1`` (choose as usual) or a valid id.

        Checked when it is given, not at the reset: any other negative value would
        otherwise also mean "choose as usual" and silently start another task.

        Args:
            value: ``[N]`` ids (any integer array-like or tensor; ``[N, 1]`` works too),
                or ``None`` (all ``-1``).
            name (str): the argument's name, for the message.
            kind (str): ``"task"`` (task ids) or ``"init"`` (init-state ids).
            tasks (np.ndarray, optional): for init-state ids, the forced task of each
                sub-env (``-1``: not forced); an init id must be below its forced task's
                count, or below every task's where the task is not forced.

        Raises:
            ValueError: a wrong shape, or an id that is neither ``-1`` nor valid (the
                message names the values and the sub-envs).
            TypeError: non-integer ids.

        Example:
            >>> starts = StartDrawer(2, [0, 3], 5)
            >>> starts.check_ids([3, -1], "task_ids", "task").tolist()
            [3, -1]
            >>> starts.check_ids([0, 5], "init_ids", "init")
            Traceback (most recent call last):
            ...
            ValueError: init_ids must hold -1 (choose as usual) or an init-state id in [0, 5) \
for every sub-env; got [5] at sub-env(s) [1].
        """
        check_one_of("kind", kind, ("task", "init"))
        if value is None:
            return np.full(self.num_envs, -1)
        t = check_integer(value, what=name)
        ids = t.reshape(-1).cpu().numpy()
        if ids.shape != (self.num_envs,):
            raise ValueError(f"{name} must hold one id per sub-env ({self.num_envs}), got "
                             f"shape {tuple(t.shape)}.")
        limits = None
        if kind == "task":
            ok = np.isin(ids, self.task_ids)
            expected = self._task_text
        else:
            # the bound of each sub-env: its forced task's, or the smallest over the tasks
            fewest = min(self._counts.values())
            limits = (np.full(self.num_envs, fewest) if tasks is None else
                      np.array([self._counts[int(k)] if k >= 0 else fewest for k in tasks]))
            ok = (ids >= 0) & (ids < limits)
            expected = self._init_text
        ok |= ids == -1
        if not ok.all():
            bad = np.flatnonzero(~ok)
            extra = ""
            if limits is not None and self._uniform is None:
                extra = f"; the bound there is {sorted(set(limits[bad].tolist()))}"
            raise ValueError(
                f"{name} must hold -1 (choose as usual) or {expected} for every sub-env; got "
                f"{np.unique(ids[bad]).tolist()} at sub-env(s) {bad[:10].tolist()}{extra}."
            )
        return ids

    def set_targets(self, task_ids=None, init_ids=None) -> None:
        """Forces the (task, init state) of every sub-env at the next :meth:`draw` only.

        Args:
            task_ids: ``[N]`` task ids (``-1``: choose as usual), or ``None``.
            init_ids: ``[N]`` init-state ids (``-1``: choose as usual), or ``None``.

        Raises:
            ValueError / TypeError: as :meth:`check_ids`, before anything is stored.

        Example:
            >>> starts = StartDrawer(2, [0, 1], 50)
            >>> starts.set_targets([1, -1], [7, 8]); starts.draw(np.arange(2))
            >>> int(starts.task[0]), starts.init.tolist()
            (1, [7, 8])
        """
        tasks = self.check_ids(task_ids, "task_ids", "task")
        self._targets = (tasks, self.check_ids(init_ids, "init_ids", "init", tasks=tasks))

    def _forced(self, tensordict: TensorDictBase | None):
        """The forced ``[N]`` ids of this reset (or ``None``): entries first, then targets."""
        forced_task = forced_init = None
        if tensordict is not None:
            value = tensordict.get("reset_task_id", None)
            if value is not None:
                forced_task = self.check_ids(value, "reset_task_id", "task")
            value = tensordict.get("reset_init_id", None)
            if value is not None:
                forced_init = self.check_ids(value, "reset_init_id", "init", tasks=forced_task)
        if self._targets is not None:
            task_t, init_t = self._targets
            self._targets = None
            forced_task = task_t if forced_task is None else forced_task
            forced_init = init_t if forced_init is None else forced_init
        return forced_task, forced_init

    # ------------------------------------------------------------------ draws
    def draw(self, env_ids: np.ndarray, tensordict: TensorDictBase | None = None) -> None:
        """Chooses the next start of sub-envs ``env_ids`` (in order) and updates the arrays.

        Consumes the targets of :meth:`set_targets`, if any.

        Args:
            env_ids (np.ndarray): the sub-envs reset, ascending (see :func:`reset_env_ids`).
            tensordict (TensorDictBase, optional): the reset tensordict; its
                ``"reset_task_id"`` / ``"reset_init_id"`` entries (``[N, 1]``, ``-1``: as
                usual) force ids, and take precedence over the targets.

        Raises:
            ValueError: a forced id is invalid, or a drawn init id is out of range for a
                forced task with fewer init states.

        Example:
            >>> starts = StartDrawer(3, [0, 1], 2, init_state_mode="cycle")
            >>> starts.draw(np.arange(3)); starts.draw(np.array([1]))
            >>> starts.task.tolist(), starts.init.tolist(), starts.group.tolist()
            ([0, 1, 1], [0, 1, 0], [0, 3, 2])
        """
        forced_task, forced_init = self._forced(tensordict)
        if forced_task is not None:
            forced_task = forced_task[env_ids]
        if forced_init is not None:
            forced_init = forced_init[env_ids]
        n_tasks, total = len(self.task_ids), int(self._ends[-1])
        seed_bits = (self.seed & 0x7FFF) << 40
        for j, i in enumerate(env_ids):
            if self.group_repeats is not None:
                block = i // self.group_repeats
                k = int(self.episodes[i])
                slot = k * (self.num_envs // self.group_repeats) + block
            else:
                slot = self._next_group
                self._next_group += 1
            if self.init_state_mode == "cycle":
                p = slot % total
                if self._uniform is not None:
                    task, init = self.task_ids[p // self._uniform], slot % self._uniform
                else:
                    at = int(np.searchsorted(self._ends, p, side="right"))
                    task = self.task_ids[at]
                    init = p - (int(self._ends[at - 1]) if at else 0)
            else:
                # grouped: every member of the block draws the same pair for its k-th episode
                rng = (np.random.default_rng([self.seed, block, k])
                       if self.group_repeats is not None else self._rng)
                task = self.task_ids[rng.integers(n_tasks)]
                init = rng.integers(self._counts[int(task)])
            # forced ids were checked by check_ids: -1 or a valid id
            if forced_task is not None and forced_task[j] >= 0:
                task = int(forced_task[j])
            if forced_init is not None and forced_init[j] >= 0:
                init = int(forced_init[j])
            if init >= self._counts[int(task)]:
                raise ValueError(
                    f"init id {init} is out of range for task {task}, which has "
                    f"{self._counts[int(task)]} init states ([0, {self._counts[int(task)]}))."
                )
            self.task[i], self.init[i] = task, init
            self.group[i] = self.group_id_offset + slot + seed_bits
            self.episodes[i] += 1

    def entries(self, device=None) -> dict[str, torch.Tensor]:
        """The ``"task_id"``, ``"init_id"`` and ``"group_id"`` entries: int64 ``[N, 1]`` copies.

        Copies, because the arrays are updated in place at the next reset and tensors
        sharing their memory would rewrite already-collected steps.

        Args:
            device: the tensors' device.

        Example:
            >>> starts = StartDrawer(2, [4], 3, init_state_mode="cycle")
            >>> starts.draw(np.arange(2))
            >>> {k: v.squeeze(-1).tolist() for k, v in starts.entries().items()}
            {'task_id': [4, 4], 'init_id': [0, 1], 'group_id': [0, 1]}
        """
        return {
            "task_id": torch.tensor(self.task, device=device).unsqueeze(-1),
            "init_id": torch.tensor(self.init, device=device).unsqueeze(-1),
            "group_id": torch.tensor(self.group, device=device).unsqueeze(-1),
        }


class InstructionCache:
    """The instruction entry of a batch of task ids, rebuilt only when the task mix changes.

    Per-element string stacks cost about as much as the physics in a mixed batch of 64,
    so the entry is kept until the task ids change, and a batch with a single task carries
    one shared ``NonTensorData`` instead of a ``NonTensorStack``.

    Args:
        texts: the instruction of each task id (``texts[t]``: a sequence or a mapping).
        num_envs (int): N, the batch size of the entry.
        device: the entry's device.

    Example:
        >>> cache = InstructionCache(["open the drawer", "close it"], 2)
        >>> cache(np.array([1, 1])).data
        'close it'
        >>> cache(np.array([0, 1])).tolist()
        ['open the drawer', 'close it']
    """

    def __init__(self, texts, num_envs: int, device=None):
        self.texts = texts
        self.num_envs = int(num_envs)
        self.device = device
        self._cache = None

    def __call__(self, task: np.ndarray):
        """The entry for the int64 ``[N]`` task ids ``task``."""
        key = task.tobytes()
        if self._cache is None or self._cache[0] != key:
            if (task == task[0]).all():
                value = NonTensorData(self.texts[int(task[0])], batch_size=[self.num_envs],
                                      device=self.device)
            else:
                value = NonTensorStack(*(self.texts[int(t)] for t in task),
                                       batch_size=[self.num_envs])
            self._cache = (key, value)
        return self._cache[1]
