"""Rollout filters: keep ``G`` of the ``C > G`` candidate rollouts of each GRPO group.

With :attr:`~torchrl_extoken.training.GRPOConfig.candidates_per_group` set, every init
state of a step is rolled out ``C`` times and a filter keeps ``G`` *whole* trajectories
per group before the group advantages are computed ("diversity beats quantity": does a
diverse ``G`` out of ``2G`` help more than ``G`` or ``2G`` plain rollouts?). A filter is
any callable ``filter(batch, keep) -> batch`` on a ``traj_format="cat"`` batch of
decisions; two ship here:

* :class:`DiverseRolloutFilter`: greedy farthest-point selection
  (:func:`~torchrl_extoken.analysis.farthest_point_subset`, cosine distance) on the
  trajectory embeddings of each group, in the token book's embedding space;
* :class:`RandomRolloutFilter`: ``keep`` trajectories per group uniformly at random
  (:func:`~torchrl_extoken.analysis.random_subset`), the control that isolates the
  effect of choosing *diverse* rollouts from that of dropping some.

Both draw their per-call seed from torch's global generator, which
:func:`~torchrl_extoken.training.train_grpo` reseeds from ``(seed, step)`` every step:
a filtered run stays reproducible and resumes exactly.

Trajectories are embedded from what the collected batch holds: the state at every
decision (``("observation", "state")``) and the final ``("next", "observation",
"state")``, in the demo layout (docs/CONTRACTS.md) with the task frame of each (task,
init state) of the train split (:func:`collected_trajectories`). These paths are
sampled every ``chunk_size`` env steps rather than every step; the default
:class:`~torchrl_extoken.tokens.StatePathEncoder` resamples each path to a fixed number
of points, so both give nearly the same descriptor.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from ..analysis.diversity import farthest_point_subset, random_subset
from ..envs.spec import N_INIT_STATES
from ..envs.suite.demos import demo_steps
from ..envs.suite.layout import STATE_DIM
from ..envs.suite.suites import get_suite, init_states
from ..tokens.book import TokenBook, book_encoder
from ..validation import check_int

__all__ = ["DiverseRolloutFilter", "RandomRolloutFilter", "ROLLOUT_FILTERS",
           "collected_trajectories", "trajectory_rows", "select_trajectories", "book_encoder"]

#: the ``GRPOConfig.rollout_filter`` names: a shipped filter's ``name``, or ``"custom"``
ROLLOUT_FILTERS = ("random", "diverse", "custom")


def trajectory_rows(batch: TensorDictBase, group_key="group_id") -> dict:
    """Where each trajectory of a ``traj_format="cat"`` batch lies, and its group.

    Args:
        batch: decisions of whole trajectories, batch ``[N]``, delimited by
            ``("next", "done")``.

    Keyword Args:
        group_key (NestedKey): the group id entry. Defaults to ``"group_id"``.

    Returns:
        a dict of int64 ``[n]`` tensors: ``start``, ``end`` (inclusive row indices) and
        ``group``.

    Raises:
        ValueError: if the batch does not end with a finished trajectory.

    Example:
        >>> b = TensorDict({"group_id": torch.tensor([[4], [4], [5]]),
        ...                 "next": {"done": torch.tensor([[False], [True], [True]])}}, [3])
        >>> {k: v.tolist() for k, v in trajectory_rows(b).items()}
        {'start': [0, 2], 'end': [1, 2], 'group': [4, 5]}
    """
    if batch.ndim != 1:
        raise ValueError(f"Expected a flat [N] batch of decisions, got batch {list(batch.batch_size)}.")
    done = batch.get(("next", "done")).reshape(-1)
    if done.numel() == 0 or not bool(done[-1]):
        raise ValueError("The batch must hold whole trajectories: its last decision is not done "
                         "(collect with traj_format='cat').")
    end = torch.nonzero(done).squeeze(-1)
    start = torch.cat([end.new_zeros(1), end[:-1] + 1])
    group = batch.get(group_key).reshape(-1)[start]
    return {"start": start, "end": end, "group": group}


def select_trajectories(batch: TensorDictBase, trajectories, rows: dict | None = None) -> TensorDictBase:
    """The decisions of the given whole trajectories, in batch order.

    Args:
        batch: a ``traj_format="cat"`` batch, ``[N]``.
        trajectories: indices of trajectories (0 = the batch's first one), any order.
        rows (dict, optional): :func:`trajectory_rows` of ``batch``, if already computed.

    Returns:
        a ``[M]`` batch of the kept trajectories, each whole, in their original order.

    Example:
        >>> b = TensorDict({"group_id": torch.tensor([[4], [4], [5]]),
        ...                 "next": {"done": torch.tensor([[False], [True], [True]])}}, [3])
        >>> select_trajectories(b, [1])["group_id"].view(-1).tolist()
        [5]
    """
    rows = trajectory_rows(batch) if rows is None else rows
    idx = torch.as_tensor(trajectories, dtype=torch.int64).reshape(-1).sort().values
    n = rows["start"].numel()
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= n):
        raise ValueError(f"Trajectory indices must be in [0, {n}), got {idx.tolist()[:10]}.")
    if idx.unique().numel() != idx.numel():
        raise ValueError(f"Trajectory indices must be distinct, got {idx.tolist()[:10]}.")
    keep = torch.cat([torch.arange(int(rows["start"][i]), int(rows["end"][i]) + 1) for i in idx])
    return batch[keep]


def _frames(suite: str, task, init) -> tuple[torch.Tensor, torch.Tensor]:
    """The task frame (origin, yaw) of each (task, train init state) pair."""
    s = get_suite(suite)
    origin = torch.zeros(len(task), 3)
    yaw = torch.zeros(len(task))
    layouts = {}
    for j, (t, i) in enumerate(zip(task.tolist(), init.tolist())):
        if t not in layouts:
            # the first n of a split's fixed sequence: any prefix indexes the same states
            layouts[t] = init_states(s.name, t, "train", N_INIT_STATES)[0]
        o, y = s.tasks[t].frame(layouts[t][i])
        origin[j] = torch.as_tensor(np.asarray(o), dtype=torch.float32)
        yaw[j] = float(y)
    return origin, yaw


def collected_trajectories(batch: TensorDictBase, suite: str, rows: dict | None = None,
                           *, state_key=("observation", "state")) -> TensorDict:
    """The trajectories of a collected GRPO batch in the demo layout, for trajectory encoders.

    Trajectory ``j``'s path holds its state at every decision and its final next state
    (``length`` = its number of decisions; ``mask`` marks the valid points, the rest
    repeats the last state). Its task frame is that of its (task, init state) on the
    *train* split, the split GRPO collects on.

    Args:
        batch: a ``traj_format="cat"`` batch with ``task_id``, ``init_id``, the group id
            and ``state_key`` (and ``("next", state_key)``).
        suite (str): the suite the batch was collected on.
        rows (dict, optional): :func:`trajectory_rows` of ``batch``.

    Keyword Args:
        state_key (NestedKey): the state entry. Defaults to ``("observation", "state")``.

    Returns:
        a TensorDict, batch ``[n]``: ``task_id``, ``init_id``, ``group_id``, ``length``,
        ``frame_origin``, ``frame_yaw`` and ``steps`` (:func:`~torchrl_extoken.envs.suite.demos.demo_steps`).

    Example:
        >>> td = collected_trajectories(batch, "spatial")  # doctest: +SKIP
        >>> embeddings = book_encoder(book)(td)  # doctest: +SKIP
    """
    rows = trajectory_rows(batch) if rows is None else rows
    start, end = rows["start"], rows["end"]
    states = batch.get(state_key).reshape(batch.shape[0], -1)
    last = batch.get(("next", *((state_key,) if isinstance(state_key, str) else state_key)))
    last = last.reshape(batch.shape[0], -1)
    if states.shape[-1] != STATE_DIM:
        raise ValueError(f"Expected {STATE_DIM}-dim states under {state_key!r}, got {states.shape[-1]}.")
    length = end - start + 1
    horizon = int(length.max()) + 1
    paths = torch.empty(len(start), horizon, STATE_DIM)
    for j, (s, e) in enumerate(zip(start.tolist(), end.tolist())):
        p = torch.cat([states[s:e + 1], last[e:e + 1]])
        paths[j, : p.shape[0]] = p
        paths[j, p.shape[0]:] = p[-1]
    task = batch.get("task_id").reshape(-1)[start]
    init = batch.get("init_id").reshape(-1)[start]
    origin, yaw = _frames(suite, task, init)
    return TensorDict(
        {"task_id": task, "init_id": init, "group_id": rows["group"], "length": length,
         "frame_origin": origin, "frame_yaw": yaw, "steps": demo_steps(paths, length)},
        batch_size=[len(start)],
    )


def _draw_seed() -> int:
    # from torch's global generator, which train_grpo reseeds every step
    return int(torch.randint(0, 2**31 - 1, ()))


def _check_groups(rows: dict, keep: int, what: str) -> None:
    _, counts = rows["group"].unique(return_counts=True)
    if int(counts.min()) < keep:
        raise ValueError(f"{what} keeps {keep} trajectories per group, but a group holds only "
                         f"{int(counts.min())} (set candidates_per_group > group_size).")


class RandomRolloutFilter:
    """Keeps ``keep`` whole trajectories per group, uniformly at random: the control filter.

    Args:
        group_key (NestedKey): the group id entry. Defaults to ``"group_id"``.

    Example:
        >>> b = TensorDict({"group_id": torch.tensor([[0], [0], [0], [1], [1], [1]]),
        ...                 "next": {"done": torch.ones(6, 1, dtype=torch.bool)}}, [6])
        >>> RandomRolloutFilter()(b, 2)["group_id"].view(-1).tolist()
        [0, 0, 1, 1]
    """

    name = "random"

    def __init__(self, group_key="group_id"):
        self.group_key = group_key

    def indices(self, batch: TensorDictBase, keep: int, rows: dict | None = None) -> torch.Tensor:
        """The kept trajectories' indices (into :func:`trajectory_rows`), group by group."""
        keep = check_int("keep", keep)
        rows = trajectory_rows(batch, self.group_key) if rows is None else rows
        _check_groups(rows, keep, type(self).__name__)
        return random_subset(rows["group"].numel(), keep, groups=rows["group"], seed=_draw_seed())

    def __call__(self, batch: TensorDictBase, keep: int) -> TensorDictBase:
        """The ``[M]`` batch of the kept trajectories (``keep`` per group), in batch order."""
        rows = trajectory_rows(batch, self.group_key)
        return select_trajectories(batch, self.indices(batch, keep, rows), rows)


class DiverseRolloutFilter:
    """Keeps the ``keep`` most mutually distant trajectories of each group.

    **The rule.** Each trajectory is embedded with the token book's encoder (the space
    its tokens were fitted in: task-frame end-effector, gripper and object paths,
    :func:`collected_trajectories`). Within each group (one init state), the first kept
    trajectory is drawn at random; each next one is the trajectory whose smallest cosine
    distance to those already kept is the largest (greedy farthest point,
    :func:`~torchrl_extoken.analysis.farthest_point_subset`), until ``keep`` are kept.
    The kept set is thus spread over the behaviours the group explored, instead of
    repeating its most common one; its mean pairwise similarity is lower than a random
    subset's (the quantity :func:`~torchrl_extoken.analysis.mean_pairwise_similarity`
    measures). Success plays no part in the choice.

    Args:
        book_or_encoder: a :class:`~torchrl_extoken.tokens.TokenBook` (its encoder is
            rebuilt, :func:`book_encoder`) or a fitted trajectory encoder (a callable from
            a demo-layout TensorDict to ``[n, D]`` embeddings).

    Keyword Args:
        suite (str, optional): the suite the batches are collected on (for the task
            frames); default: the book's.
        group_key (NestedKey): the group id entry. Defaults to ``"group_id"``.

    Example:
        >>> rollout_filter = DiverseRolloutFilter(book)  # doctest: +SKIP
        >>> kept = rollout_filter(batch, 8)  # 8 whole trajectories per group  # doctest: +SKIP
    """

    name = "diverse"

    def __init__(self, book_or_encoder, *, suite: str | None = None, group_key="group_id"):
        if isinstance(book_or_encoder, TokenBook):
            self.encoder = book_encoder(book_or_encoder)
            suite = book_or_encoder.suite if suite is None else suite
        elif callable(book_or_encoder):
            self.encoder = book_or_encoder
        else:
            raise TypeError(f"book_or_encoder must be a TokenBook or a fitted trajectory encoder, "
                            f"got {type(book_or_encoder).__name__}.")
        if suite is None:
            raise ValueError("DiverseRolloutFilter needs the suite (for the task frames): pass "
                             "suite=, or a TokenBook that knows its suite.")
        self.suite = get_suite(suite).name
        self.group_key = group_key

    def embed(self, batch: TensorDictBase, rows: dict | None = None) -> torch.Tensor:
        """Float ``[n, D]`` embeddings of the batch's trajectories, in batch order."""
        rows = trajectory_rows(batch, self.group_key) if rows is None else rows
        return torch.as_tensor(self.encoder(collected_trajectories(batch, self.suite, rows)))

    def indices(self, batch: TensorDictBase, keep: int, rows: dict | None = None) -> torch.Tensor:
        """The kept trajectories' indices (into :func:`trajectory_rows`), group by group."""
        keep = check_int("keep", keep)
        rows = trajectory_rows(batch, self.group_key) if rows is None else rows
        _check_groups(rows, keep, type(self).__name__)
        emb = self.embed(batch, rows).double()
        # cosine distance is undefined at 0: a trajectory exactly at the task's mean
        # descriptor gets a tiny offset (it is then "close" to nothing in particular)
        zero = emb.norm(dim=1) == 0
        emb[zero] = 1e-12
        return farthest_point_subset(emb, keep, groups=rows["group"], seed=_draw_seed())

    def __call__(self, batch: TensorDictBase, keep: int) -> TensorDictBase:
        """The ``[M]`` batch of the kept trajectories (``keep`` per group), in batch order."""
        rows = trajectory_rows(batch, self.group_key)
        return select_trajectories(batch, self.indices(batch, keep, rows), rows)
