"""Where a carry episode of the embedded suite got to: reach, grasp, lift, over the target, placed.

A failed episode says little by its success bit alone. For a task that carries one
object onto a target (:class:`~torchrl_extoken.envs.suite.tasks.RouteTask`: the plate, the
zone, or another cube for stacking), :func:`carry_stages` reads the recorded state path
and says which stage the episode reached, from the sim state only:

==========  ===============================================================================
stage       first step at which ...
==========  ===============================================================================
reach       the fingertip is within ``reach_dist`` of the object's centre
grasp       the object is off its rest height by ``lift_min`` with the fingertip near it
            and the fingers closed on it (opening below ``grip_open_max``)
lift        the object is ``lift_high`` above its rest height
over        the object's xy is within ``over_dist`` of the target's xy (while it is lifted)
placed      the task's success predicate holds
==========  ===============================================================================

An episode's *failure stage* is the first stage it never reached; ``timeout`` is a
separate flag (the episode ran to the horizon). Contacts are not in the state vector,
so "grasp" is read from the fingertip, the finger opening and the object's height.

Example:
    >>> import torch
    >>> from torchrl_extoken.envs import get_suite
    >>> from torchrl_extoken.evaluation import evaluate
    >>> from torchrl_extoken.modules import ExTokenActor
    >>> actor = ExTokenActor(instruction="none", seed=0)
    >>> r = evaluate(actor, "spatial", tokens=None, tasks=[5], n_init_states=2, max_steps=16,
    ...              record_paths=True, progress=False)
    >>> st = carry_stages(get_suite("spatial").tasks[5], r.state_paths[0], r.lengths[0])
    >>> st.failure_stage.tolist()
    ['reach', 'reach']
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..envs.suite.layout import state_fixture, state_object
from ..envs.suite.tasks import RouteTask, object_half_height

__all__ = ["CARRY_STAGES", "CarryStages", "carry_stages", "stage_table"]

#: the stages of a carry episode, in order
CARRY_STAGES = ("reach", "grasp", "lift", "over", "placed")


@dataclass
class CarryStages:
    """What :func:`carry_stages` read off ``n`` episodes.

    Attributes:
        first_step (np.ndarray): int ``[n, 5]``, the first step each stage of
            :data:`CARRY_STAGES` held (``-1``: never).
        failure_stage (np.ndarray): str ``[n]``, the first stage never reached, or
            ``"success"``.
        timeout (np.ndarray): bool ``[n]``, the episode ran to the horizon unsolved.
        base_moved (np.ndarray): bool ``[n]``, the target (a cube, when stacking) moved
            more than 1 cm from its start.
        lengths (np.ndarray): int ``[n]``, env steps executed.
    """

    first_step: np.ndarray
    failure_stage: np.ndarray
    timeout: np.ndarray
    base_moved: np.ndarray
    lengths: np.ndarray

    def fractions(self) -> dict:
        """``{"reached": {stage: fraction}, "failed_at": {stage: fraction}, ...}``.

        Example:
            >>> st = CarryStages(np.array([[0, 3, 5, 9, 12]]), np.array(["success"]),
            ...                  np.array([False]), np.array([False]), np.array([12]))
            >>> st.fractions()["failed_at"]["success"]
            1.0
        """
        n = max(len(self.lengths), 1)
        reached = {s: float((self.first_step[:, i] >= 0).sum() / n)
                   for i, s in enumerate(CARRY_STAGES)}
        failed = {s: float((self.failure_stage == s).sum() / n)
                  for s in (*CARRY_STAGES, "success")}
        median = {}
        for i, s in enumerate(CARRY_STAGES):
            hit = self.first_step[:, i][self.first_step[:, i] >= 0]
            median[s] = float(np.median(hit)) if hit.size else None
        return {"n": int(len(self.lengths)), "reached": reached, "failed_at": failed,
                "timeout": float(self.timeout.sum() / n),
                "base_moved": float(self.base_moved.sum() / n),
                "median_first_step": median}


def carry_stages(task: RouteTask, state_paths, lengths, *, max_steps: int | None = None,
                 reach_dist: float = 0.03, lift_min: float = 0.01, lift_high: float = 0.04,
                 over_dist: float = 0.02, grip_open_max: float = 0.9) -> CarryStages:
    """Classifies carry episodes by the furthest stage they reached.

    Args:
        task (RouteTask): the task (its ``obj`` is carried onto its ``onto``).
        state_paths: float ``[n, T + 1, 31]``, the recorded states (rows past an
            episode's length repeat its last state), e.g. ``EvalResult.state_paths[row]``
            or ``rollout_experts(...)["states"]``.
        lengths: int ``[n]``, env steps executed per episode.

    Keyword Args:
        max_steps (int, optional): the horizon (default: ``T``), for the timeout flag.
        reach_dist, lift_min, lift_high, over_dist (float): the thresholds of the table
            above, in metres.
        grip_open_max (float): the finger opening (state column 3, normalised to
            ``[0, 1]``) below which the fingers count as closed on the object.

    Returns:
        a :class:`CarryStages`.

    Example:
        >>> from torchrl_extoken.envs import get_suite
        >>> task = get_suite("spatial").tasks[5]
        >>> st = carry_stages(task, np.zeros((1, 3, 31)), np.array([2]))
        >>> st.first_step.shape
        (1, 5)
    """
    if not isinstance(task, RouteTask):
        raise TypeError(f"carry_stages reads carry tasks (RouteTask), got {type(task).__name__} "
                        f"{getattr(task, 'name', '')!r}.")
    paths = torch.as_tensor(state_paths).double().numpy() if not isinstance(
        state_paths, np.ndarray) else state_paths.astype(np.float64)
    lengths = np.asarray(torch.as_tensor(lengths)).astype(np.int64).reshape(-1)
    if paths.ndim != 3 or paths.shape[0] != lengths.shape[0]:
        raise ValueError(f"state_paths must be [n, T + 1, S] with n = len(lengths) = "
                         f"{lengths.shape[0]}, got shape {list(paths.shape)}.")
    n, t1, s = paths.shape
    horizon = t1 - 1 if max_steps is None else int(max_steps)
    flat = paths.reshape(n * t1, s)
    obj = state_object(flat, task.obj).reshape(n, t1, 3)
    tip = flat[:, :3].reshape(n, t1, 3)
    opening = flat[:, 3].reshape(n, t1)
    if task.onto in ("plate", "zone"):
        target = state_fixture(flat, task.onto).reshape(n, t1, 3)
    else:
        target = state_object(flat, task.onto).reshape(n, t1, 3)
    rest = object_half_height(task.obj)
    valid = np.arange(t1)[None, :] <= lengths[:, None]
    near = np.linalg.norm(tip - obj, axis=-1) < reach_dist
    height = obj[..., 2] - rest
    grasp = near & (height > lift_min) & (opening < grip_open_max)
    lift = grasp & (height > lift_high)
    over = (np.linalg.norm(obj[..., :2] - target[..., :2], axis=-1) < over_dist) & \
        (height > lift_min)
    placed = task.success(flat).reshape(n, t1)
    stages = [near, grasp, lift, over, placed]
    first = np.full((n, len(stages)), -1, dtype=np.int64)
    for i, hit in enumerate(stages):
        hit = hit & valid
        any_hit = hit.any(1)
        first[any_hit, i] = hit[any_hit].argmax(1)
    failure = np.full(n, "success", dtype=object)
    for row in range(n):
        for i, name in enumerate(CARRY_STAGES):
            if first[row, i] < 0:
                failure[row] = name
                break
    success = first[:, -1] >= 0
    base_moved = np.linalg.norm(target[np.arange(n), lengths, :2] - target[:, 0, :2], axis=-1) > 0.01
    return CarryStages(first, failure.astype(str), (~success) & (lengths >= horizon),
                       base_moved, lengths)


def stage_table(rows: dict) -> str:
    """A Markdown table of :meth:`CarryStages.fractions` rows, one per label.

    Args:
        rows (dict): ``{label: CarryStages.fractions()}``.

    Example:
        >>> st = CarryStages(np.array([[0, 3, 5, 9, 12]]), np.array(["success"]),
        ...                  np.array([False]), np.array([False]), np.array([12]))
        >>> print(stage_table({"expert": st.fractions()}).splitlines()[0])
        | episodes | n | reach | grasp | lift | over | placed | failed at reach | failed at grasp | failed at lift | failed at over | failed at placed | timeout | target moved |
    """
    head = (["episodes", "n"] + list(CARRY_STAGES) + [f"failed at {s}" for s in CARRY_STAGES]
            + ["timeout", "target moved"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, f in rows.items():
        cells = [label, str(f["n"])] + [f"{f['reached'][s]:.2f}" for s in CARRY_STAGES]
        cells += [f"{f['failed_at'][s]:.2f}" for s in CARRY_STAGES]
        cells += [f"{f['timeout']:.2f}", f"{f['base_moved']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
